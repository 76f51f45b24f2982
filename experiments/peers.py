"""The same closed loop integrated by other tools: diffrax and SciPy's solve_ivp.

Used by experiments/benchmark.py.  Every peer integrates ``ej.closed_loop_ode``
of the same cases -- the right-hand side ``ej.simulate`` and ``ej.run_batch``
integrate (ARC law with jvp partials, reduced valve in Q_L coordinates,
Coulomb friction in the true plant) -- so the comparison is of integrators
and batching, not of models.  The final position error of each peer is
checked against ehs_jax's ``final_e``.

A plain NumPy RK4 peer is left out: the law's backstepping partials come from
JAX autodiff, and a NumPy version would need them derived by hand, which is
a second implementation of the law, not the same closed loop.
"""

from __future__ import annotations

import time
from typing import Callable, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

import ehs_jax as ej


def case_ode(case: ej.Cases, setup: ej.Setup) -> ej.ClosedLoopODE:
    """ej.closed_loop_ode of one case (traceable: works under vmap and jit)."""
    return ej.closed_loop_ode(case.plant, setup.model, setup.gains, setup.bounds, setup.ref,
                              theta_hat0=case.theta_hat0, x0=case.x0, disturbance=case.disturbance)


def final_error(case: ej.Cases, setup: ej.Setup, y: jnp.ndarray, t_final: float) -> jnp.ndarray:
    """|x_L(T) - x_Ld(T)| [m] from a peer's final flat state."""
    return jnp.abs(case_ode(case, setup).physical(y)[0] - setup.ref(jnp.asarray(t_final))[0])


def diffrax_solver():
    """diffrax's explicit RK4 (classical tableau); diffrax ships no RK4, so it is defined here."""
    import diffrax

    classical = diffrax.ButcherTableau(
        c=np.array([0.5, 0.5, 1.0]),
        b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
        b_error=np.zeros(4),
        a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
    )

    class RK4(diffrax.AbstractERK):
        tableau: ClassVar[diffrax.ButcherTableau] = classical
        interpolation_cls: ClassVar[Callable] = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

        def order(self, terms):
            return 4

    return RK4()


def diffrax_batch(cases: ej.Cases, setup: ej.Setup, t_final: float):
    """A jitted function () -> (n,) final |e| of every case: vmap of diffeqsolve, fixed step setup.dt."""
    import diffrax

    solver = diffrax_solver()
    n_steps = int(round(t_final / setup.dt))

    def one(case):
        ode = case_ode(case, setup)
        sol = diffrax.diffeqsolve(diffrax.ODETerm(lambda t, y, args: ode.rhs(t, y)), solver, t0=0.0, t1=t_final,
                                  dt0=setup.dt, y0=ode.y0, saveat=diffrax.SaveAt(t1=True),
                                  stepsize_controller=diffrax.ConstantStepSize(), max_steps=n_steps + 1)
        return final_error(case, setup, sol.ys[-1], t_final)

    fn = jax.jit(jax.vmap(one))
    return lambda: fn(cases)


def scipy_cases(cases: ej.Cases, setup: ej.Setup, t_final: float, method: str, rtol=1e-8, atol=1e-12):
    """solve_ivp per case on a jitted right-hand side: (wall s per case, final |e| (n,), rhs calls (n,))."""
    from scipy.integrate import solve_ivp

    rhs = jax.jit(lambda t, y, case: case_ode(case, setup).rhs(t, y))
    err = jax.jit(lambda case, y: final_error(case, setup, y, t_final))
    times, errors, nfev = [], [], []
    for i in range(cases.n):
        case = cases.case(i)
        y0 = np.asarray(case_ode(case, setup).y0)
        fun = lambda t, y, case=case: np.asarray(rhs(t, y, case))  # noqa: E731
        fun(0.0, y0)  # compile outside the timing
        start = time.perf_counter()
        sol = solve_ivp(fun, (0.0, t_final), y0, method=method, rtol=rtol, atol=atol)
        times.append(time.perf_counter() - start)
        errors.append(float(err(case, sol.y[:, -1])) if sol.success else np.nan)
        nfev.append(int(sol.nfev))
    return np.asarray(times), np.asarray(errors), np.asarray(nfev)
