"""Every Status flag on every engine: each flag is raised where its event happens, and only there.

One PID loop (its law is the cheapest to compile) on the paper's plant, run by
each engine: fixed-step RK4 and the adaptive solver, under continuous and
sampled-data control, and the adaptive continuous loop on both of its engines
(``diffeqsolve`` in reverse mode, the fused engine in forward mode).  Three
starts share one program per engine:

* at rest on the reference: no flag (OK);
* at P_L = 7.5 MPa, beyond the 7 MPa supply: the valve model's end, PRESSURE_LIMIT;
* 1.5 m off the reference, beyond the 1 m divergence threshold: DIVERGED at the first step.

And a step budget of 20 on each adaptive engine: MAX_STEPS, not DIVERGED.  Catches an
engine that drops or misplaces a flag (the sampled adaptive engine's PRESSURE_LIMIT
included), or raises one where its event did not happen.  CHAMBER_EMPTY has its own
test on every engine (test_two_chamber_loop), RUNAWAY on the fused one (test_fused).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ehs_jax as ej

SETUP = ej.default_setup()
REF = ej.sinusoid(0.05, 1.0)
T = 0.02
ENGINES = {
    "rk4": dict(solver="rk4", dt=2e-5),
    "rk4-sampled": dict(solver="rk4", dt=2e-5, control_dt=2e-4),
    "adaptive": dict(solver="tsit5"),
    "fused": dict(solver="tsit5", adjoint="forward"),
    "adaptive-sampled": dict(solver="tsit5", control_dt=2e-4),
}
STARTS = jnp.array([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 7.5e6, 0.0], [1.5, 0.0, 0.0, 0.0]])
WANT = [int(ej.Status.OK), int(ej.Status.PRESSURE_LIMIT), int(ej.Status.DIVERGED)]


def _run(x0, **engine):
    return ej.simulate(SETUP.plant, SETUP.model, SETUP.pid_gains, None, REF, t_final=T, theta_hat0=SETUP.theta_hat0,
                       controller="pid", x0=x0, check_dt=False, **engine)


@pytest.mark.parametrize("engine", list(ENGINES))
def test_each_flag_where_its_event_happens(engine):
    kw = ENGINES[engine]
    m = jax.vmap(lambda x0: _run(x0, **kw).metrics)(STARTS)
    status = np.asarray(m.status)
    assert status.tolist() == WANT, f"{engine}: {status.tolist()}"
    # the clean and the force-limited runs reach t_final; the diverged one stops at once
    t_end = np.asarray(m.t_end)
    assert t_end[0] == pytest.approx(T) and t_end[1] == pytest.approx(T) and t_end[2] < T / 10
    assert float(m.max_pressure[1]) >= 1.0 > float(m.max_pressure[0])
    assert np.isfinite(np.asarray(m.rms_e)).all()
    if kw["solver"] != "rk4":
        short = _run(STARTS[0], **kw, max_steps=20).metrics
        assert int(short.status) == int(ej.Status.MAX_STEPS) and float(short.t_end) < T
        assert bool(short.failed) and not bool(short.diverged)
