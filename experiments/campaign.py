"""The comparison a referee asks for: every controller tuned by the same machinery, in the matched and the realistic loop.

    python experiments/campaign.py [--out results/campaign] [--scenarios matched realistic] [sizes ...]

For each scenario (``ej.MATCHED``: the paper's assumptions; ``ej.REALISTIC``:
the two-chamber cylinder, full-order valve, 2 kHz ZOH, noise, 30 mA clip) and
each controller (ARC, DRC, AC, ARC-practical, PID):

1. **Tune** with ``ej.tune`` from the controller's starting gains, with the
   same loss, peak screen, budget (steps x cases x --t-final), training key
   stream, validation batch and selection rule for every controller:
   ``ej.select_validated`` (the start among its candidates), else
   ``ej.back_off``.  Gains hold when no validation case fails, none exceeds
   30 mA, and none sits at the 30 mA rail longer than the start's longest
   (for a start that never reaches it: never, for a positive time).  Where
   the start already fails on validation cases, a training batch may keep up
   to a quarter of its cases failed and validation tolerates as many
   failures as the start (``allow_diverged="start"``); otherwise none.
   Under the realistic loop's clip the loss counts the current the law
   demands beyond 30 mA (``u_excess``: the clipped current has no
   derivative past the rail), and a training trial is accepted only if it
   lowers the loss on its own batch against the point before it
   (``tune``'s ``monotone``): the sampled, clipped loop's loss is not smooth
   in the gains, and a batch's gradient need not point downhill even on
   that batch.  The time at the rail is judged on validation alone, against
   the start's on the same cases.  A realistic-loop start that reaches the
   rail on validation is tuned by ``ej.SmoothedGradient`` (its loop's own
   derivative is zero or noise there), any other by the loop's own
   derivative (--realistic-gradient smoothed-where-railing).  The space is
   the controller's default one (``ej.gain_space``): the gains a variant
   never reads stay out of it.  In the matched loop the ARC family starts
   from the design notes' gains with the initialization filter's pole at
   --filter-pole, PID from
   ``ej.PIDGains()``; in the realistic loop every controller starts from its
   gains tuned in the matched loop (--realistic-start tuned): at the default
   gains the 2 kHz sampled loop railed at the 30 mA clip, a limit cycle
   whose gradient is not finite over the horizon (docs/results/campaign.md).
2. **Held out**: the same held-out cases (a key disjoint from training) for
   every controller, at its default gains and at the gains tuned in either
   loop, simulated in both loops (the transfer of tuned gains), over
   --heldout-t-final (validation too).
3. **Statistics**: ARC against every other controller, and tuned against
   default gains, as paired bootstrap intervals of the held-out mean rms
   error over the same cases (``ej.paired_comparison``).
4. **Figures**: per scenario, each controller's CDF of held-out rms error at
   default (dashed) and tuned gains (solid), one colour per controller.

Writes OUT/<scenario>/<controller>_gains.json (``ej.load_gains``),
OUT/campaign.json (every number, with the wall time of each part),
OUT/heldout_cases.json (each held-out case's rms error and whether it
finished, per scenario, controller and gain set), OUT/cdf_<scenario>.png and
OUT/tables.md (the tables of docs/results/campaign.md; ``--report-only``
rebuilds it and the figures from the two JSON files).  The robustness study at default and tuned gains is
``experiments/robustness.py --gains both --tuned-dir OUT``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import ehs_jax as ej

ej.use_host_devices()  # before JAX starts: shard the cases over every core (an XLA_FLAGS setting wins)
ej.enable_x64()
ej.use_compilation_cache()  # a re-run loads its compiled programs from disk

import jax  # noqa: E402
import matplotlib  # noqa: E402
import numpy as np  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from ehs_jax.io import atomic_path, run_stamp, save_figure_atomic, write_json_atomic  # noqa: E402
from robustness import paired_comparisons  # noqa: E402  (one definition for both studies)

CONTROLLERS = ("arc", "drc", "ac", "arc-practical", "pid")
LABELS = ej.CONTROLLER_LABELS
SCENARIOS = {"matched": ej.MATCHED, "realistic": ej.REALISTIC}
FRACTIONS = (1.0, 0.85, 0.7, 0.55, 0.4, 0.25)
"""Fractions of the tuned step (in the tuning space) the back-off tries, largest first."""


def _fmt(value, scale: float) -> str:
    return "-" if value is None else f"{value * scale:.4g}"


def _starting_gains(controller: str, setup: ej.Setup, filter_pole: float):
    law, _ = ej.resolve_controller(controller)
    gains = law.default_gains(setup)
    return ej.replace(gains, filter_pole=filter_pole) if isinstance(gains, ej.ARCGains) else gains


def _load_matched(out: Path, controller: str):
    path = out / "matched" / f"{controller}_gains.json"
    if not path.exists():
        raise SystemExit(f"--realistic-start tuned needs the matched loop's gains: tune it in this run "
                         f"(--scenarios matched realistic) or keep {path}")
    return ej.load_gains(path)


def _evaluate(cases, controller, gains, scenario, t_final, chunk) -> tuple[dict, np.ndarray, np.ndarray]:
    """(held-out summary, rms_e per case, finished per case)."""
    res = ej.run_batch(cases, controller, gains=gains, scenario=scenario, t_final=t_final, chunk_size=chunk,
                       progress=True)
    summary = ej.heldout_summary(res.metrics)
    summary["wall_s"] = res.wall_s
    return summary, np.asarray(res.metrics.rms_e), ~np.asarray(res.metrics.failed)


def _tune(controller, start, scenario, validation, args, key):
    """(gains, record) of one controller tuned in one scenario."""
    t0 = time.perf_counter()
    # the one tolerance rule: what the start already fails on validation (failed cases, time at the
    # rail) the tuned gains may fail, no worse
    at_start, _, finished = _evaluate(validation, controller, start, scenario, args.heldout_t_final, args.chunk)
    fails_at_start = int((~finished).sum())
    allowed = "start" if fails_at_start else "none"
    rail_at_start = at_start["max_sat_frac"] or 0.0
    clipped = scenario.u_max is not None
    screen = (ej.PeakScreen(cases=args.screen_cases, t_final=args.screen_horizon, top_k=args.screen_top_k,
                            weight=args.peak, pressure_limit=args.pressure_limit)
              if args.screen_cases else None)
    # a loop's own derivative is of no use where the clip holds the current at its rail
    # (docs/results/campaign.md): there the smoothed gradient descends the loss averaged over gain
    # changes of --sigma; where the start never reaches the rail, the loop's own derivative is exact
    smoothed = clipped and (args.realistic_gradient == "smoothed"
                            or (args.realistic_gradient == "smoothed-where-railing" and rail_at_start > 0))
    gradient = ej.SmoothedGradient(sigma=args.sigma, directions=args.directions) if smoothed else "auto"
    res = ej.tune(key, controller, gains=start, scenario=scenario, n_steps=args.steps, batch_size=args.cases,
                  gradient=gradient,
                  learning_rate=args.lr, lr_decay=args.lr_decay, t_final=args.t_final,
                  # a clip holds the current at its rail: the loss counts the demand beyond the clip itself
                  # (None: ej.counted_current's scenario clip)
                  u_limit=None if clipped else args.u_margin * ej.VALVE_CURRENT_LIMIT,
                  max_diverged=args.cases // 4 if fails_at_start else 0, screen=screen,
                  # the sampled, clipped loop's loss is not smooth in the gains over the horizon: a step
                  # must lower the loss on its own batch (the time at the rail is judged on validation,
                  # against the start on the same cases)
                  monotone=clipped,
                  loss=ej.TuneLoss(peak=args.peak), progress=True)
    kw = dict(allow_diverged=allowed, max_saturation=rail_at_start, scenario=scenario,
              t_final=args.heldout_t_final, progress=True)
    chosen = ej.select_validated(res, validation, n_best=args.n_best, **kw)
    if chosen.gains is None:  # no visited point holds: step back from the last one toward the start
        chosen = ej.back_off(res, validation, fractions=FRACTIONS, **kw)
    record = {"space": list(res.space.names), "starting_gains": ej.gains_to_dict(start),
              "tuned_gains": ej.gains_to_dict(chosen.gains), "validation_at_start": at_start,
              "failed_at_start": fails_at_start, "allow_diverged": allowed,
              "selection": {"step": chosen.step, "fraction": chosen.fraction, "tried": chosen.tried},
              "loss_um": [float(x) if np.isfinite(x) else None for x in res.loss],
              "accepted": res.accepted.tolist(), "n_rejected": res.n_rejected, "gradient": res.gradient,
              "tune_s": res.wall_s,
              "wall_s": time.perf_counter() - t0}
    return chosen.gains, record


def _cdf_figure(per_case: dict, scenario: str, n: int, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for c in CONTROLLERS:
        for gain_set, style in (("default", "--"), ("tuned", "-")):
            if (gain_set, c) not in per_case:
                continue
            rms, ok = per_case[(gain_set, c)]
            v = np.sort(rms[ok]) * 1e6
            label = f"{LABELS[c]} {gain_set}" + (f" ({int((~ok).sum())} failed)" if (~ok).any() else "")
            ax.step(v, np.arange(1, v.size + 1) / n, style, where="post", color=ej.CONTROLLER_COLORS[c], label=label)
    ax.set_xscale("log")
    ax.set_xlabel("held-out rms e after t_final / 2 [um]")
    ax.set_ylabel("fraction of cases")
    ax.set_ylim(0, 1)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title(f"{scenario}: {n} held-out cases, default (dashed) and tuned (solid) gains", fontsize=10)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=110)
    plt.close(fig)


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.2g}"


def _ci(pc: dict, key: str, scale: float, digits: str) -> str:
    lo, hi = pc[f"{key}_ci"]
    return f"{pc[key] * scale:{digits}} [{lo * scale:{digits}}, {hi * scale:{digits}}]"


def _selected(record: dict):
    """The validation summary of the gains the selection kept (the start's if it kept none)."""
    sel = record["selection"]
    for t in sel["tried"]:
        if (sel["step"] is not None and t.get("step") == sel["step"]) or \
                (sel["fraction"] is not None and t.get("fraction") == sel["fraction"]):
            return t
    return record["validation_at_start"]


def tables(report: dict) -> str:
    """The campaign's tables in Markdown, from campaign.json (docs/results/campaign.md includes them)."""
    cfg, out = report["config"], []
    for s, rows in report["tuning"].items():
        out += [f"### {s}: tuning", "",
                f"{cfg['steps']} steps x {cfg['cases']} cases x {cfg['t_final']:g} s; validation on "
                f"{cfg['validation']} cases over {cfg['heldout_t_final']:g} s (mean rms e after "
                f"{cfg['heldout_t_final'] / 2:g} s).", "",
                "| controller | gains tuned | gradient | validation at start [µm] | kept | validation kept [µm] "
                "| rejected steps | wall [s] |", "|---|---:|---|---:|---|---:|---:|---:|"]
        for c, r in rows.items():
            sel = r["selection"]
            # step 0 is the start; neither a step nor a fraction: the back-off kept the start too
            kept = (f"step {sel['step']}" if sel["step"] else
                    f"back-off {sel['fraction']:g}" if sel["fraction"] is not None else "start")
            # '-': a record from before the gradient was recorded (the loop's own)
            out.append(f"| {LABELS[c]} | {len(r['space'])} | {r.get('gradient', '-')} "
                       f"| {_fmt(r['validation_at_start']['mean_rms_e'], 1e6)} "
                       f"| {kept} | {_fmt(_selected(r)['mean_rms_e'], 1e6)} | {r['n_rejected']} | {r['wall_s']:.0f} |")
        out.append("")
    for s, rows in report["heldout"].items():
        n = next(iter(next(iter(rows.values())).values()))["n"]
        out += [f"### {s}: held out", "",
                f"{n} held-out cases, the same for every row, over {cfg['heldout_t_final']:g} s; "
                "statistics over the cases that finished.", "",
                "| controller | gains | mean rms e [µm] | p95 [µm] | max [µm] | max \\|u\\| [mA] "
                "| max time at 30 mA [%] | failed |", "|---|---|---:|---:|---:|---:|---:|---:|"]
        for c, sets in rows.items():
            for g, h in sets.items():
                out.append(f"| {LABELS[c]} | {g.replace('_', ' ')} | {_fmt(h['mean_rms_e'], 1e6)} "
                           f"| {_fmt(h['p95_rms_e'], 1e6)} | {_fmt(h['max_rms_e'], 1e6)} | {_fmt(h['max_u'], 1e3)} "
                           f"| {_pct(h.get('max_sat_frac'))} | {h['n_failed']}/{h['n']} |")
        out.append("")
    names = {"arc_vs_default": "ARC vs {c}, both at default gains", "arc_vs_tuned": "ARC vs {c}, both tuned",
             "tuned_vs_default": "{c} tuned vs {c} default"}
    for s, groups in report["paired"].items():
        out += [f"### {s}: paired comparisons", "",
                "Mean held-out rms e over the cases both runs finished; 95 % paired BCa bootstrap intervals "
                "(ratio < 1: the first is better).", "",
                "| comparison | pairs | first [µm] | second [µm] | ratio [95 % CI] | difference [µm, 95 % CI] |",
                "|---|---:|---:|---:|---:|---:|"]
        for group, per in groups.items():
            for c, pc in per.items():
                label = (names[group] if group in names else
                         "{c} tuned here vs tuned in " + group.rsplit("_in_", 1)[1]).format(c=LABELS[c])
                out.append(f"| {label} | {pc['n']} | {pc['mean_a'] * 1e6:.4g} | {pc['mean_b'] * 1e6:.4g} "
                           f"| {_ci(pc, 'ratio', 1.0, '.3g')} | {_ci(pc, 'difference', 1e6, '.3g')} |")
        out.append("")
    wall = report["wall_s"]
    out += ["### Wall time", "", "| part | wall [s] |", "|---|---:|"]
    out += [f"| {k.replace('_', ' ')} | {v:.0f} |" for k, v in wall.items()]
    out.append("")
    return "\n".join(out)


def _write_report(report: dict, cases_out: dict, out: Path) -> None:
    """tables.md and the CDF figures, from the report and the per-case errors."""
    for s, per in cases_out.items():
        per_case = {(g, c): (np.asarray(v["rms_e"], float), np.asarray(v["finished"], bool))
                    for c, sets in per.items() for g, v in sets.items() if g in ("default", "tuned")}
        n = next(iter(per_case.values()))[0].size
        _cdf_figure(per_case, s, n, out / f"cdf_{s}.png")
    with atomic_path(out / "tables.md") as tmp:
        Path(tmp).write_text(tables(report))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("results/campaign"))
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=list(SCENARIOS))
    ap.add_argument("--controllers", nargs="+", default=list(CONTROLLERS), choices=CONTROLLERS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--t-final", type=float, default=1.0, help="training horizon [s]; errors count after t_final / 2")
    ap.add_argument("--heldout-t-final", type=float, default=2.0, help="validation and held-out horizon [s]")
    ap.add_argument("--steps", type=int, default=6, help="training steps per controller and scenario")
    ap.add_argument("--cases", type=int, default=8, help="cases per training step")
    ap.add_argument("--validation", type=int, default=64, help="validation cases of the selection")
    ap.add_argument("--heldout", type=int, default=128, help="held-out cases (the same for every controller)")
    ap.add_argument("--realistic-start", choices=("tuned", "default"), default="tuned",
                    help="the realistic tuning's start: the gains tuned in the matched loop, or the defaults")
    ap.add_argument("--realistic-gradient", choices=("smoothed-where-railing", "own", "smoothed"),
                    default="smoothed-where-railing",
                    help="the realistic loop's gradient: ej.SmoothedGradient's estimate for a controller whose "
                         "start reaches the 30 mA rail on validation, the loop's own otherwise (default); "
                         "the loop's own for every controller; or the estimate for every controller")
    ap.add_argument("--sigma", type=float, default=ej.SmoothedGradient().sigma,
                    help="SmoothedGradient's smoothing scale (tuning space)")
    ap.add_argument("--directions", type=int, default=ej.SmoothedGradient().directions,
                    help="SmoothedGradient's antithetic pairs per step")
    ap.add_argument("--n-best", type=int, default=3, help="visited points of lowest training loss validated")
    ap.add_argument("--lr", type=float, default=0.3, help="Adam step in the tuning space")
    ap.add_argument("--lr-decay", type=float, default=0.1, help="final learning rate as a fraction of --lr")
    ap.add_argument("--peak", type=float, default=100.0, help="weight of the peak-current terms")
    ap.add_argument("--u-margin", type=float, default=0.9,
                    help="the loss's current limit as a fraction of 30 mA, where no clip holds the current")
    ap.add_argument("--screen-cases", type=int, default=128, help="fresh cases screened per step for peaks (0: off)")
    ap.add_argument("--screen-horizon", type=float, default=0.1, help="screened horizon [s]")
    ap.add_argument("--screen-top-k", type=int, default=8)
    ap.add_argument("--pressure-limit", type=float, default=0.9)
    ap.add_argument("--filter-pole", type=float, default=20.0, help="the ARC family's starting filter pole [rad/s]")
    ap.add_argument("--chunk", type=int, default=256, help="cases per compiled call")
    ap.add_argument("--report-only", action="store_true",
                    help="rebuild OUT/tables.md and the figures from OUT/campaign.json and OUT/heldout_cases.json")
    args = ap.parse_args(argv)
    if args.report_only:
        report = json.loads((args.out / "campaign.json").read_text())
        _write_report(report, json.loads((args.out / "heldout_cases.json").read_text()), args.out)
        print(f"wrote {args.out / 'tables.md'}")
        return report
    start_all = time.perf_counter()
    setup = ej.default_setup()
    k_train, k_heldout = jax.random.split(jax.random.key(args.seed))  # disjoint streams
    heldout = ej.tuning_cases(k_heldout, args.heldout)
    validation = ej.tuning_cases(jax.random.fold_in(k_train, 10 ** 6), args.validation)
    controllers = [c for c in CONTROLLERS if c in args.controllers]
    report = {"config": {**{k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
                         "engine": {"solver": ej.DEFAULT_SOLVER, "rtol": ej.DEFAULT_RTOL, "atol": ej.DEFAULT_ATOL},
                         "u_limit": ej.VALVE_CURRENT_LIMIT, "scenarios": {s: SCENARIOS[s]._asdict()
                                                                          for s in args.scenarios},
                         **run_stamp()},
              "tuning": {}, "heldout": {}, "paired": {}, "wall_s": {}}
    tuned, cases_out = {}, {}
    for s in args.scenarios:  # part 1: tune every controller in every loop
        t0 = time.perf_counter()
        report["tuning"][s] = {}
        for c in controllers:
            print(f"\n{s}: tuning {LABELS[c]}")
            start = _starting_gains(c, setup, args.filter_pole)
            if s == "realistic" and args.realistic_start == "tuned":
                start = tuned[("matched", c)] if ("matched", c) in tuned else _load_matched(args.out, c)
            gains, record = _tune(c, start, SCENARIOS[s], validation, args, k_train)
            tuned[(s, c)] = gains
            report["tuning"][s][c] = record
            ej.save_gains(args.out / s / f"{c}_gains.json", gains)
            write_json_atomic(args.out / "campaign.json", report)
        report["wall_s"][f"tune_{s}"] = time.perf_counter() - t0
    for s in args.scenarios:  # part 2: held out, default and tuned gains, tuned in either loop
        t0 = time.perf_counter()
        scenario, per_case, rows = SCENARIOS[s], {}, {}
        for c in controllers:
            law, _ = ej.resolve_controller(c)
            sets = {"default": law.default_gains(setup), "tuned": tuned[(s, c)],
                    **{f"tuned_in_{o}": tuned[(o, c)] for o in args.scenarios if o != s}}
            rows[c] = {}
            for g, gains in sets.items():
                summary, rms, ok = _evaluate(heldout, c, gains, scenario, args.heldout_t_final, args.chunk)
                rows[c][g] = summary
                per_case[(g, c)] = (rms, ok)
                print(f"  {s:<9} {LABELS[c]:<13} {g:<18} mean rms_e {_fmt(summary['mean_rms_e'], 1e6)} um  "
                      f"failed {summary['n_failed']}/{summary['n']}  max|u| {_fmt(summary['max_u'], 1e3)} mA")
        report["heldout"][s] = rows
        report["wall_s"][f"heldout_{s}"] = time.perf_counter() - t0
        # part 3: paired intervals over the same cases
        report["paired"][s] = paired_comparisons(per_case, controllers, ("default", "tuned"))
        for o in args.scenarios:  # gains tuned in this loop against those tuned in the other, here
            if o != s:
                report["paired"][s][f"tuned_vs_tuned_in_{o}"] = {
                    c: ej.paired_comparison(t, x, valid=ok_t & ok_x).as_dict()
                    for c in controllers for (t, ok_t), (x, ok_x) in [(per_case[("tuned", c)],
                                                                       per_case[(f"tuned_in_{o}", c)])]}
        cases_out[s] = {c: {g: {"rms_e": per_case[(g, c)][0].tolist(), "finished": per_case[(g, c)][1].tolist()}
                            for g in rows[c]} for c in controllers}
        write_json_atomic(args.out / "heldout_cases.json", cases_out)
        write_json_atomic(args.out / "campaign.json", report)
    report["wall_s"]["total"] = time.perf_counter() - start_all
    write_json_atomic(args.out / "campaign.json", report)
    _write_report(report, cases_out, args.out)
    print(f"\nwrote {args.out / 'campaign.json'} in {report['wall_s']['total']:.0f} s: {report['wall_s']}")
    return report


if __name__ == "__main__":
    main()
