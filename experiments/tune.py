"""Gradient-based gain tuning on the tuning benchmark, validated on held-out cases.

    python experiments/tune.py [--cases 64] [--heldout 1024] [--steps N] [--out results/tune] [--num-processes N]

The benchmark (fixed so that runs compare): the design notes' plant and
uncertainty set with Stribeck friction in the true plant; d = d_n + a sin(w t +
phi) with a < 1.4 m/s^2 and w in [2, 20] rad/s per case; reference
0.05 sin(2 pi t) m; T = 2 s on the default engine (ej.DEFAULT_SOLVER at
ej.DEFAULT_RTOL); rms error over t in [1, 2] s;
|u| <= 30 mA (penalized in the loss against --u-margin x 30 mA, and checked
on the held-out cases; the loop is not clipped, so a held-out max |u| <=
u_max is the gains' own doing).  ARC's initialization filter (52) has its
pole at --filter-pole (20 rad/s; the library's default is 40): the filter's
catch-up from the resting plant onto the reference is the start-up
transient, and at pole 40 it asks the heavy-load, large-|d_n| corner of
Omega_theta for more force than A P_s (below).  --tune-filter-pole tunes it
too (off: the error after 1 s hardly depends on it, and Adam's normalized
steps then walk it by +-lr per step on the sign of a tiny gradient;
measured, 40 -> 95 rad/s in five steps).

The held-out max |u| is a maximum over 1024 plants, and the peaks occur in
the first 0.1 s, so every step also screens --screen-cases fresh cases over
--screen-horizon (ej.PeakScreen: a primal run, cheap at that horizon) and
puts the --screen-top-k worst peaks, with gradient, into the loss; a trial
may not diverge on more screened plants than the starting gains do.  The
screen also watches the actuator's force headroom, max |P_L| / P_s above
--pressure-limit: where |P_L| nears P_s the valve's flow gain vanishes,
the law's inversion of it asks for ever more current, and the loop
stiffens (measured with the earlier tuned gains on the fixed-step engine: filter
pole 40 diverges on 8 of 8192 plants, all heavy with d_n < -7.9 m/s^2,
pole 20 on none; docs/history.md).

ARC starts from the design notes' balanced gains and PID from ej.PIDGains();
both are tuned with the same loss, optimizer, training batches and number of
steps.  Every training step draws a fresh batch of --cases cases from the
training key stream; the held-out batch comes from a disjoint key.  The tuned
ARC gains are re-validated at a 100x tighter tolerance on a subset of the
held-out cases, so that tuning cannot exploit the integrator.

A finite training batch cannot reveal the rare case that the tuned gains make
too stiff, and the fresh-batch loss is noisy.  So the
gains are chosen on a validation batch from the training stream
(ej.select_validated): of the final point and the --n-best visited points of
lowest training loss, the one of lowest validation error with no divergence
and max |u| <= u_max; if none holds, the last step is backed off toward the
start (ej.back_off) until one does.  Writes OUT/tune.json, OUT/tune.png and
OUT/{arc,pid}_gains.json (loadable with ej.load_gains); a checkpoint per
controller lets --resume continue an interrupted run.

Across processes (``--num-processes N`` locally, or ``--coordinator``,
``--num-processes``, ``--process-id`` on a cluster; ehs_jax.distributed)
every batch is split over every process's devices, each step's gradient is
reduced across them, and every process holds the same gains after every
step.  Process 0 writes the checkpoints and the results; --resume reads the
checkpoint on every process (on a cluster, OUT must be a shared directory).
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import ehs_jax as ej

ej.use_host_devices()  # before JAX starts: shard the cases over every core (an XLA_FLAGS setting wins)
ej.enable_x64()
ej.use_compilation_cache()  # a re-run loads its compiled programs from disk

import jax  # noqa: E402
import matplotlib  # noqa: E402
import numpy as np  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from ehs_jax.io import save_figure_atomic, write_json_atomic  # noqa: E402

U_MAX = ej.VALVE_CURRENT_LIMIT  # the current the tuned gains must stay within [A]
ARC_PARAMS = ("kp", "kI", "k2", "k3", "k4", "w2", "w3", "w4", "eps2", "eps3", "eps4", "gamma")
# fractions of the tuned step (in log-gain space) tried by the safety back-off, largest first
FRACTIONS = (1.0, 0.85, 0.7, 0.55, 0.4, 0.25)


def _fmt(value, scale: float) -> str:
    return "-" if value is None else f"{value * scale:.3g}"


TIGHT = dict(rtol=ej.DEFAULT_RTOL / 100, atol=ej.DEFAULT_ATOL / 100)
"""The re-validation's numerics: the default solver at a 100x tighter tolerance."""


def _evaluate(cases, controller, gains, t_final, numerics=None, label=""):
    res = ej.run_batch(cases, controller, gains=gains, scenario=ej.TUNING, u_limit=U_MAX, t_final=t_final,
                       progress=True, **(numerics or {}))
    summary = ej.heldout_summary(res.metrics)
    summary["wall_s"] = res.wall_s
    print(f"  {label:<28} mean rms_e {_fmt(summary['mean_rms_e'], 1e6)} um  p95 {_fmt(summary['p95_rms_e'], 1e6)} um"
          f"  max|u| {_fmt(summary['max_u'], 1e3)} mA  max|P_L|/P_s {_fmt(summary['max_pressure'], 1)}"
          f"  diverged {summary['n_diverged']}/{summary['n']}")
    return summary, np.asarray(res.metrics.rms_e)


def _tune_one(controller, gains, args, key, out: Path):
    # The default PID diverges on ~8 % of the plants (measured), so a zero-tolerance
    # rule would reject nearly every PID step: PID may keep up to a quarter of a
    # batch diverged (they count as TuneLoss.diverged_rms); ARC tolerates none.
    max_diverged = args.cases // 4 if controller == "pid" else 0
    # --u-margin < 1 trains against a limit below u_max: the screened pool's
    # maximum is an estimate of the held-out one, not a bound.
    params = ARC_PARAMS + ("filter_pole",) if args.tune_filter_pole else ARC_PARAMS
    space = ej.gain_space(controller, params=None if controller == "pid" else params)
    # the held-out max |u| is a maximum over 1024 plants, reached in the first
    # 0.1 s: screen as many fresh cases per step over that start-up (ej.PeakScreen)
    screen = (ej.PeakScreen(cases=args.screen_cases, t_final=args.screen_horizon, top_k=args.screen_top_k,
                            weight=args.peak, pressure_limit=args.pressure_limit or None)
              if args.screen_cases else None)
    return ej.tune(key, controller, gains=gains, n_steps=args.steps, batch_size=args.cases, learning_rate=args.lr,
                   lr_decay=args.lr_decay, space=space, u_limit=args.u_margin * U_MAX,
                   t_final=args.t_final, max_diverged=max_diverged,
                   gradient=args.gradient, loss=ej.TuneLoss(reduction=args.reduction, alpha=args.alpha, peak=args.peak),
                   screen=screen,
                   checkpoint_path=out / f"{controller}_checkpoint.npz", checkpoint_every=args.checkpoint_every,
                   resume=args.resume, progress=True)


def _history(res: ej.TuneResult) -> dict:
    as_list = lambda a: [None if not np.isfinite(x) else float(x) for x in a]  # noqa: E731
    return {"loss_um": as_list(res.loss), "accepted": res.accepted.tolist(), "n_rejected": res.n_rejected,
            "grad_norm": as_list(res.grad_norm), "terms": {k: as_list(v) for k, v in res.terms.items()},
            "wall_s": res.wall_s, "s_per_step": res.wall_s / max(len(res.loss), 1)}


def _figure(runs: dict, rms: dict, path: Path) -> None:
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for name, res in runs.items():
        steps = np.arange(len(res.loss))
        ax[0].semilogy(steps, res.loss, "o-", ms=3, label=f"{name} (rejected {res.n_rejected})")
    ax[0].set_xlabel("training step (fresh batch each)")
    ax[0].set_ylabel("training loss [um]")
    ax[0].set_title("loss: mean rms e over [1, 2] s + current penalties")
    ax[0].legend()
    for (name, when), values in rms.items():
        v = np.sort(values[np.isfinite(values)]) * 1e6
        ax[1].semilogx(v, np.arange(1, v.size + 1) / v.size, "-" if when == "after" else "--",
                       label=f"{name} {when}")
    ax[1].set_xlabel("held-out rms e over [1, 2] s [um]")
    ax[1].set_ylabel("fraction of cases")
    ax[1].set_title("held-out cases, before and after tuning")
    ax[1].legend()
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=120)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=16, help="cases per training step")
    ap.add_argument("--heldout", type=int, default=1024, help="held-out validation cases")
    ap.add_argument("--steps", type=int, default=16, help="training steps per controller")
    ap.add_argument("--out", type=Path, default=Path("results/tune"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--t-final", type=float, default=2.0, help="horizon [s]; errors count after t_final / 2")
    ap.add_argument("--lr", type=float, default=0.3, help="Adam step in log-gain units")
    ap.add_argument("--lr-decay", type=float, default=0.1,
                    help="final learning rate as a fraction of --lr (cosine decay; 1 = constant)")
    # auto: forward mode at the default 16 cases (as the committed run), reverse mode from 64
    ap.add_argument("--gradient", choices=("auto", "forward", "reverse"), default="auto")
    ap.add_argument("--reduction", choices=("mean", "cvar", "max"), default="mean")
    ap.add_argument("--alpha", type=float, default=0.9, help="CVaR level")
    ap.add_argument("--peak", type=float, default=100.0, help="weight of the batch's worst peak |u| over u_max")
    ap.add_argument("--u-margin", type=float, default=0.9,
                    help="the training loss's current limit as a fraction of u_max (validation uses u_max)")
    ap.add_argument("--screen-cases", type=int, default=1024,
                    help="fresh cases screened per step for the worst start-up peaks of |u| (0: off)")
    ap.add_argument("--screen-horizon", type=float, default=0.1, help="screened horizon [s]")
    ap.add_argument("--screen-top-k", type=int, default=8, help="worst screened peaks in the loss (weight --peak)")
    ap.add_argument("--pressure-limit", type=float, default=0.9,
                    help="screened max |P_L| / P_s above which the loss grows (weight --peak; 0: off)")
    ap.add_argument("--filter-pole", type=float, default=20.0,
                    help="ARC's initialization filter pole [rad/s] (before and after tuning)")
    ap.add_argument("--tune-filter-pole", action="store_true", help="ARC also tunes the initialization filter pole")
    ap.add_argument("--validation", type=int, default=512, help="validation cases of the selection / back-off")
    ap.add_argument("--n-best", type=int, default=3, help="visited points of lowest training loss validated")
    ap.add_argument("--tight-cases", type=int, default=256, help="held-out cases re-run at a 100x tighter tolerance")
    ap.add_argument("--checkpoint-every", type=int, default=2)
    ap.add_argument("--resume", action="store_true", help="continue from OUT/*_checkpoint.npz")
    ej.distributed.add_arguments(ap)
    args = ap.parse_args()
    if not ej.distributed.from_arguments(args, [__file__, *sys.argv[1:]]):
        return  # the workers ran the job
    main_process = ej.distributed.is_main()
    start = time.perf_counter()
    k_train, k_heldout = jax.random.split(jax.random.key(args.seed))  # disjoint streams
    heldout = ej.tuning_cases(k_heldout, args.heldout)
    half = heldout.take(np.arange(min(args.tight_cases, args.heldout)))
    # from the training stream, past every step's batch: disjoint from the held-out key
    validation = ej.tuning_cases(jax.random.fold_in(k_train, 10 ** 6), args.validation)
    setup = ej.default_setup()
    initial = {"arc": ej.replace(setup.gains, filter_pole=args.filter_pole), "pid": setup.pid_gains}
    report, runs, rms = {}, {}, {}
    for controller in ("arc", "pid"):
        print(f"\n{controller.upper()}: held-out before")
        before, rms[(controller.upper(), "before")] = _evaluate(heldout, controller, initial[controller], args.t_final,
                                                             label="initial")
        res = _tune_one(controller, initial[controller], args, k_train, args.out)
        runs[controller.upper()] = res
        print(f"{controller.upper()}: selection on {validation.n} validation cases ({res.n_rejected} rejected steps, "
              f"{res.wall_s:.0f} s)")
        allowed = "start" if controller == "pid" else "none"
        kw = dict(u_limit=U_MAX, allow_diverged=allowed, scenario=ej.TUNING, t_final=args.t_final, progress=True)
        first = ej.select_validated(res, validation, n_best=args.n_best, **kw)
        # none of the visited points holds: step back from the last one toward the start
        bo = first if first.gains is not None else ej.back_off(res, validation, fractions=FRACTIONS, **kw)
        tried = first.tried + (bo.tried if bo is not first else [])
        for t in tried:
            where = f"step {t['step']}" if "step" in t else f"fraction {t['fraction']:.2f}"
            print(f"  {where}: diverged {t['n_diverged']}/{t['n']}, over stable cases "
                  f"max|u| {_fmt(t['max_u'], 1e3)} mA, max|P_L|/P_s {_fmt(t['max_pressure'], 1)}, "
                  f"mean rms_e {_fmt(t['mean_rms_e'], 1e6)} um")
        tuned = bo.gains
        print(f"{controller.upper()}: held-out after")
        after, rms[(controller.upper(), "after")] = _evaluate(heldout, controller, tuned, args.t_final, label="tuned")
        at_dt, _ = _evaluate(half, controller, tuned, args.t_final, label=f"tuned, {half.n} cases, default")
        at_half, _ = _evaluate(half, controller, tuned, args.t_final, numerics=TIGHT,
                               label=f"tuned, {half.n} cases, rtol/100")
        if main_process:
            ej.save_gains(args.out / f"{controller}_gains.json", tuned)
        ratio = before["mean_rms_e"] / after["mean_rms_e"] if after["mean_rms_e"] else None
        report[controller] = {
            "initial_gains": ej.gains_to_dict(initial[controller]), "tuned_gains": ej.gains_to_dict(tuned),
            "last_iterate_gains": ej.gains_to_dict(res.gains),
            "selection": {"step": bo.step, "fraction": bo.fraction, "validation_cases": validation.n,
                          "tried": tried},
            "history": _history(res), "heldout_before": before, "heldout_after": after,
            "tight_check": {"n": half.n, "numerics": TIGHT, "mean_rms_e": at_dt["mean_rms_e"],
                            "mean_rms_e_tight": at_half["mean_rms_e"],
                            "relative_change": abs(at_half["mean_rms_e"] / at_dt["mean_rms_e"] - 1)
                            if at_dt["mean_rms_e"] and at_half["mean_rms_e"] else None,
                            "n_diverged_tight": at_half["n_diverged"]},
            "improvement": ratio}
    arc, pid = report["arc"], report["pid"]
    data = {
        "config": {**{k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
                   "engine": {"solver": ej.DEFAULT_SOLVER, "rtol": ej.DEFAULT_RTOL, "atol": ej.DEFAULT_ATOL},
                   "t_settle": args.t_final / 2, "u_max": U_MAX,
                   "reference": "0.05 sin(2 pi t) m", "disturbance": "d_n + a sin(w t + phi), a < 1.4, w in [2, 20]",
                   "tuned": list(runs["ARC"].space.names), "devices": jax.device_count(), "processes": jax.process_count(), "machine": platform.processor()
                   or platform.machine(), "jax": jax.__version__},
        # the schema: the ARC run at the top level, PID beside it
        "initial_gains": arc["initial_gains"], "tuned_gains": arc["tuned_gains"],
        "loss_history": arc["history"]["loss_um"], "n_rejected": arc["history"]["n_rejected"],
        "heldout_before": arc["heldout_before"], "heldout_after": arc["heldout_after"],
        "tight_check": arc["tight_check"], "improvement": arc["improvement"],
        "targets": {"improvement_at_least_10x": bool(arc["improvement"] and arc["improvement"] >= 10),
                    "no_diverged_heldout": arc["heldout_after"]["n_diverged"] == 0,
                    "max_u_within_u_max": bool(arc["heldout_after"]["max_u"] is not None
                                              and arc["heldout_after"]["max_u"] <= U_MAX),
                    "tight_within_10pct": bool(arc["tight_check"]["relative_change"] is not None
                                               and arc["tight_check"]["relative_change"] <= 0.1)},
        "arc": arc, "pid": pid,
        "tuned_arc_vs_tuned_pid": (pid["heldout_after"]["mean_rms_e"] / arc["heldout_after"]["mean_rms_e"]
                                   if arc["heldout_after"]["mean_rms_e"] else None),
        "wall_s": time.perf_counter() - start,
    }
    if not main_process:
        return
    write_json_atomic(args.out / "tune.json", data)
    _figure(runs, rms, args.out / "tune.png")
    print(f"\nARC: {arc['improvement']:.1f}x lower held-out mean rms_e; tuned ARC vs tuned PID "
          f"{data['tuned_arc_vs_tuned_pid']:.1f}x; targets {data['targets']}")
    print(f"wrote {args.out / 'tune.json'} and tune.png in {data['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
