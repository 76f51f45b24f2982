"""Parameter pytrees: defaults, validation of concrete values, tracing never fails."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ehs_jax as ej


def test_defaults_are_the_design_notes_benchmark():
    p = ej.PlantParams()
    assert (p.m, p.A, p.b, p.Fc, p.v_s, p.Vt, p.beta_e) == (40.0, 2e-4, 80.0, 10.0, 0.01, 2e-4, 2e8)
    assert (p.Ctm, p.kq, p.Ps, p.tau, p.K) == (5e-12, 3.9e-4, 7e6, 0.00636, 0.0324)
    b = ej.Bounds()
    np.testing.assert_allclose(b.theta_min, [1 / 80, -10, 2e12])
    np.testing.assert_allclose(b.theta_max, [1 / 20, 10, 8e12])
    np.testing.assert_allclose(b.eps_theta, 0.05 * (b.theta_max - b.theta_min))
    assert b.delta_d == 2.0
    np.testing.assert_allclose(ej.theta_from_plant(p), [1 / 40, 0.0, 4e12])


@pytest.mark.parametrize("field", ["m", "A", "Vt", "beta_e", "Ps", "tau", "K", "kq"])
def test_nonpositive_plant_values_raise(field):
    with pytest.raises(ValueError, match=field):
        ej.PlantParams(**{field: 0.0})
    with pytest.raises(ValueError, match=field):
        ej.PlantParams(**{field: -1.0})


def test_non_finite_and_batched_bad_values_raise():
    with pytest.raises(ValueError, match="finite"):
        ej.PlantParams(m=float("nan"))
    with pytest.raises(ValueError, match="m"):
        ej.PlantParams(m=np.array([40.0, -1.0]))


def test_bounds_validation():
    with pytest.raises(ValueError, match="theta_min must be < theta_max"):
        ej.Bounds(theta_min=(0.05, -10, 2e12), theta_max=(0.0125, 10, 8e12))
    with pytest.raises(ValueError, match="eps_theta1 < theta1min"):
        ej.Bounds(eps_theta=(1 / 80, 1.0, 1e11))
    with pytest.raises(ValueError, match="eps_theta3"):
        ej.Bounds(eps_theta=(1e-3, 1.0, 3e12))
    with pytest.raises(ValueError, match="shape"):
        ej.Bounds(theta_min=(0.01, 1.0))
    with pytest.raises(ValueError, match="theta1min"):
        ej.Bounds(theta_min=(-0.01, -10, 2e12))


def test_gain_validation():
    with pytest.raises(ValueError, match="k2"):
        ej.ARCGains(k2=0.0)
    with pytest.raises(ValueError, match="gamma"):
        ej.ARCGains(gamma=(1.0, -1.0, 1.0))
    with pytest.raises(ValueError, match="gamma"):
        ej.ARCGains(gamma=(1.0, 1.0))
    with pytest.raises(ValueError, match="kp"):
        ej.PIDGains(kp=-1.0)


def test_construction_under_tracing_never_fails():
    def f(m, beta):
        p = ej.PlantParams(m=m, beta_e=beta)  # tracers: not validated
        g = ej.ARCGains(k2=m)
        return p.theta3 * g.k2 / p.m

    out = jax.jit(jax.vmap(f))(jnp.array([40.0, 50.0]), jnp.array([2e8, 3e8]))
    np.testing.assert_allclose(out, [4e12, 6e12])
    # grad reaches every field
    grads = jax.grad(lambda p: p.theta3 / p.m)(ej.PlantParams())
    assert grads.beta_e == pytest.approx(4 / 2e-4 / 40)


def test_replace_and_pytree_roundtrip():
    p = ej.replace(ej.PlantParams(), m=60.0)
    assert p.m == 60.0 and dataclasses.is_dataclass(p)
    leaves, tree = jax.tree_util.tree_flatten(p)
    assert jax.tree_util.tree_unflatten(tree, leaves) == p


def test_theorem_bound_closed_form():
    g = ej.ARCGains(k2=10.0, k3=20.0, k4=30.0, w2=1.0, w3=2.0, w4=3.0, eps2=1.0, eps3=1.0, eps4=1.0)
    assert float(g.lambda_V) == 20.0 and float(g.eps_V) == 6.0
    np.testing.assert_allclose(g.theorem_bound(np.array([0.0, 0.1])), [0.0, 6 / 20 * (1 - np.exp(-2.0))])
    # (48) from V4(0) = 5: the solution of the comparison equation V' = -lambda_V V + eps_V (SciPy)
    from scipy.integrate import solve_ivp
    ts = np.array([0.0, 0.01, 0.1, 0.5])
    ode = solve_ivp(lambda t, V: -20.0 * V + 6.0, (0.0, 0.5), [5.0], t_eval=ts, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(g.theorem_bound(ts, 5.0), ode.y[0], rtol=1e-10)


def test_gradients_and_updates_are_not_validated_as_parameters():
    # cotangents and optimizer updates are rebuilt as PlantParams/ARCGains with
    # arbitrary (e.g. negative) values; that must not raise
    g = jax.grad(lambda p: -p.m - p.kq)(ej.PlantParams())
    assert g.m == -1.0
    neg = jax.tree_util.tree_map(lambda x: -x, ej.ARCGains())
    assert float(neg.k2) == -50.0


def test_plant_with_theta_is_the_inverse_of_theta_from_plant():
    model = ej.PlantParams()
    theta = jnp.array([[1 / 55.0, 0.7, 4 * 2.5e8 / 2e-4], [1 / 30.0, -1.0, 4 * 1.5e8 / 2e-4]])
    batch = jax.tree_util.tree_map(lambda v: jnp.full(2, v), model)
    plant = ej.plant_with_theta(batch, theta)
    np.testing.assert_allclose(plant.m, [55.0, 30.0], rtol=1e-14)
    np.testing.assert_allclose(plant.beta_e, [2.5e8, 1.5e8], rtol=1e-14)
    np.testing.assert_allclose(ej.theta_from_plant(plant, theta[:, 1]), theta, rtol=1e-14)
    np.testing.assert_array_equal(plant.Ps, batch.Ps)  # the other fields stay the model's
    one = ej.plant_with_theta(model, ej.theta_from_plant(ej.replace(model, m=60.0, beta_e=3e8)))
    assert float(one.m) == pytest.approx(60.0, rel=1e-15) and float(one.beta_e) == pytest.approx(3e8, rel=1e-15)
