"""Plants and integrators (thesis Tables 2.1, 3.1, 3.2): thesis parameter tables, the printed
equations, model inverses, user plants, Euler/RK4 against plain NumPy loops and their convergence
orders, vmap and no recompilation.

References are independent: the numbers of thesis Tables 2.1, 3.1–3.2 typed in here, the
equations (2.13), (3.4), (3.6) written in plain NumPy, closed-form solutions of the linear plant.
"""

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import banach  # noqa: F401  (float64)
from banach.integrate import euler_step, get_integrator, rk4_step, simulate_open_loop
from banach.models import (
    DUFFING_APPROX,
    DUFFING_EXACT,
    DUFFING_GENERATOR,
    LTI_APPROX_OVER,
    LTI_APPROX_UNDER,
    LTI_EXACT,
    VDP_APPROX,
    VDP_EXACT,
    VDP_GENERATOR,
    Duffing,
    FirstOrderLTI,
    Plant,
    VanDerPol,
)
from banach.models.base import as_f64

RNG = np.random.default_rng(20240601)

# Batched, jitted evaluations (one compilation per plant class; eager op-by-op calls are slow).
batch_response = jax.jit(jax.vmap(lambda p, x, u: p.response(0.5, x, u), in_axes=(None, 0, 0)))
batch_dynamics = jax.jit(jax.vmap(lambda p, x, u: p.dynamics(0.5, x, u), in_axes=(None, 0, 0)))
batch_inverse = jax.jit(jax.vmap(lambda p, x, r: p.inverse(0.5, x, r), in_axes=(None, 0, 0)))
batch_generic_inverse = jax.jit(
    jax.vmap(lambda p, x, r: Plant.inverse(p, 0.5, x, r), in_axes=(None, 0, 0))
)


# ------------------------------------------------------------------------------------------------
# parameter tables (thesis Tables 2.1, 3.1, 3.2)
# ------------------------------------------------------------------------------------------------
TABLES = {
    "LTI_EXACT": (LTI_EXACT, {"c": 2.0, "d": 5.0}),
    "LTI_APPROX_UNDER": (LTI_APPROX_UNDER, {"c": 1.0, "d": 4.0}),
    "LTI_APPROX_OVER": (LTI_APPROX_OVER, {"c": 3.0, "d": 6.0}),
    # Table 3.1: m 1.0/2.0/3.0, k 100/130/140, b 1.2/1.5/2.0, d 1.0/1.3/3.0, c 0.5/0.8/0.6, e
    # 2.0/1.5/1.0
    "VDP_EXACT": (VDP_EXACT, {"m": 1.0, "k": 100.0, "b": 1.2, "d": 1.0, "c": 0.5, "e": 2.0}),
    "VDP_APPROX": (VDP_APPROX, {"m": 2.0, "k": 130.0, "b": 1.5, "d": 1.3, "c": 0.8, "e": 1.5}),
    "VDP_GENERATOR": (
        VDP_GENERATOR,
        {"m": 3.0, "k": 140.0, "b": 2.0, "d": 3.0, "c": 0.6, "e": 1.0},
    ),
    # Table 3.2: m 1.0/1.2/0.9, k 100/120/90, l 0.5/0.6/0.4, b 1.2/1.5/0.7
    "DUFFING_EXACT": (DUFFING_EXACT, {"m": 1.0, "k": 100.0, "l": 0.5, "b": 1.2}),
    "DUFFING_APPROX": (DUFFING_APPROX, {"m": 1.2, "k": 120.0, "l": 0.6, "b": 1.5}),
    "DUFFING_GENERATOR": (DUFFING_GENERATOR, {"m": 0.9, "k": 90.0, "l": 0.4, "b": 0.7}),
}


@pytest.mark.parametrize("name", sorted(TABLES))
def test_thesis_parameter_sets(name):
    plant, expected = TABLES[name]
    fields = {f.name for f in dataclasses.fields(plant)}
    assert fields == set(expected), f"{name}: fields {sorted(fields)}"
    for key, value in expected.items():
        got = getattr(plant, key)
        assert jnp.asarray(got).dtype == jnp.float64, (name, key)
        assert float(got) == value, (name, key, float(got), value)


def test_structure_of_the_plants():
    assert (LTI_EXACT.order, LTI_EXACT.n_dof, LTI_EXACT.n_u, LTI_EXACT.n_state) == (1, 1, 1, 1)
    assert (VDP_EXACT.order, VDP_EXACT.n_dof, VDP_EXACT.n_u, VDP_EXACT.n_state) == (2, 1, 1, 2)
    assert (DUFFING_EXACT.order, DUFFING_EXACT.n_dof, DUFFING_EXACT.n_u, DUFFING_EXACT.n_state) == (
        2,
        1,
        1,
        2,
    )
    x = jnp.array([0.3, -0.7])
    np.testing.assert_array_equal(VDP_EXACT.position(x), [0.3])
    np.testing.assert_array_equal(VDP_EXACT.output(x), [0.3])


# ------------------------------------------------------------------------------------------------
# responses against the printed equations (plain NumPy, Python floats)
# ------------------------------------------------------------------------------------------------
def lti_np(p, x, u):  # (2.13) ẋ = −c x + d u
    return -p["c"] * x + p["d"] * u


def vdp_np(p, x, xd, u):  # (3.4) ẍ = (−kx − b(x²−d)ẋ − cx³ + eu)/m
    return (-p["k"] * x - p["b"] * (x**2 - p["d"]) * xd - p["c"] * x**3 + p["e"] * u) / p["m"]


def duffing_np(p, q, qd, u):  # (3.6) m q̈ = −kq − l q³ − b q̇ + u
    return (-p["k"] * q - p["l"] * q**3 - p["b"] * qd + u) / p["m"]


SECOND_ORDER = [
    "VDP_EXACT",
    "VDP_APPROX",
    "VDP_GENERATOR",
    "DUFFING_EXACT",
    "DUFFING_APPROX",
    "DUFFING_GENERATOR",
]


def _samples(n=20):
    """Columns (position, velocity, input or desired response) on the scales the loops see."""
    return RNG.uniform(-3, 3, size=(n, 3)) * np.array([1.0, 5.0, 50.0])


def assert_close_scaled(got, ref, tol):
    """|got − ref| ≤ tol·(1 + |ref|) elementwise (absolute near 0, relative for large values)."""
    got, ref = np.asarray(got), np.asarray(ref)
    err = np.abs(got - ref) / (1 + np.abs(ref))
    assert np.all(err <= tol), f"max scaled error {err.max():.3e} > {tol:.1e}"


def _states(plant, s):
    return jnp.asarray(s[:, :1] if plant.order == 1 else s[:, :2])


@pytest.mark.parametrize("name", ["LTI_EXACT", "LTI_APPROX_UNDER", "LTI_APPROX_OVER"])
def test_lti_response_matches_equation(name):
    plant, p = TABLES[name]
    s = _samples()
    got = batch_response(plant, _states(plant, s), jnp.asarray(s[:, 2:]))
    assert got.shape == (len(s), 1)
    expected = [lti_np(p, x, u) for x, _, u in s]
    np.testing.assert_allclose(got[:, 0], expected, rtol=1e-14, atol=1e-12)
    np.testing.assert_array_equal(
        batch_dynamics(plant, _states(plant, s), jnp.asarray(s[:, 2:])), got
    )


@pytest.mark.parametrize("name", SECOND_ORDER)
def test_second_order_response_matches_equation(name):
    plant, p = TABLES[name]
    ref = vdp_np if name.startswith("VDP") else duffing_np
    s = _samples()
    got = batch_response(plant, _states(plant, s), jnp.asarray(s[:, 2:]))
    assert got.shape == (len(s), 1)
    expected = np.array([ref(p, q, qd, u) for q, qd, u in s])
    np.testing.assert_allclose(got[:, 0], expected, rtol=1e-13, atol=1e-11)
    # dynamics = (q̇, q̈)
    dyn = batch_dynamics(plant, _states(plant, s), jnp.asarray(s[:, 2:]))
    np.testing.assert_allclose(dyn, np.stack([s[:, 1], expected], axis=1), rtol=1e-13, atol=1e-11)


# ------------------------------------------------------------------------------------------------
# inverses
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(TABLES))
def test_model_inverse_inverts_response(name):
    plant, _ = TABLES[name]
    s = _samples()
    x, u = _states(plant, s), jnp.asarray(s[:, 2:])
    u_back = batch_inverse(plant, x, batch_response(plant, x, u))
    assert u_back.shape == u.shape
    assert_close_scaled(u_back, u, 1e-12)
    # and the other way round: response(inverse(r)) == r
    r_des = jnp.asarray(10.0 * s[:, 1:2])
    np.testing.assert_allclose(
        batch_response(plant, x, batch_inverse(plant, x, r_des)), r_des, rtol=1e-12, atol=1e-10
    )


@pytest.mark.parametrize("name", sorted(TABLES))
def test_generic_inverse_agrees_with_closed_form(name):
    plant, _ = TABLES[name]
    s = _samples()
    x, r = _states(plant, s), jnp.asarray(s[:, 2:])
    generic = batch_generic_inverse(plant, x, r)  # the autodiff-based default of the interface
    closed = batch_inverse(plant, x, r)
    assert_close_scaled(generic, closed, 1e-12)


# ------------------------------------------------------------------------------------------------
# user plants written in a few lines
# ------------------------------------------------------------------------------------------------
class Pendulum(Plant):
    """θ̈ = −(g/L) sin θ − β θ̇ + u/(m L²)."""

    order = 2
    g: float = eqx.field(converter=as_f64, default=9.81)
    L: float = eqx.field(converter=as_f64, default=0.7)
    m: float = eqx.field(converter=as_f64, default=1.3)
    beta: float = eqx.field(converter=as_f64, default=0.2)

    def response(self, t, x, u):
        th, thd = x[:1], x[1:]
        return -(self.g / self.L) * jnp.sin(th) - self.beta * thd + u / (self.m * self.L**2)


class TwoLink(Plant):
    """A 2-DoF toy with coupled inputs: q̈ = −K q − sin(q̇) + B(q) u, B(q) = [[2, cos q1], [0.5,
    3]]."""

    order = 2
    n_dof = 2
    n_u = 2

    def response(self, t, x, u):
        q, qd = x[:2], x[2:]
        B = jnp.array([[2.0, jnp.cos(q[0])], [0.5, 3.0]])
        return -jnp.array([4.0, 9.0]) * q - jnp.sin(qd) + B @ u


def test_user_pendulum_gets_dynamics_and_inverse():
    p = Pendulum()
    assert p.n_state == 2
    g, L, m, beta = 9.81, 0.7, 1.3, 0.2
    smp = _samples(10)
    x, u = jnp.asarray(smp[:, :2]), jnp.asarray(smp[:, 2:])
    acc = -(g / L) * np.sin(smp[:, 0]) - beta * smp[:, 1] + smp[:, 2] / (m * L**2)
    np.testing.assert_allclose(
        batch_dynamics(p, x, u), np.stack([smp[:, 1], acc], 1), rtol=1e-13, atol=1e-12
    )
    # default inverse (affine in u): u = mL²(r + (g/L) sin θ + β θ̇)
    r = 3.0 * smp[:, 1:2]
    u_ref = m * L**2 * (r[:, 0] + (g / L) * np.sin(smp[:, 0]) + beta * smp[:, 1])
    np.testing.assert_allclose(
        batch_inverse(p, x, jnp.asarray(r))[:, 0], u_ref, rtol=1e-12, atol=1e-12
    )


def test_user_two_dof_plant_inverse():
    p = TwoLink()
    assert (p.n_state, p.n_dof, p.n_u) == (4, 2, 2)
    x = jnp.array([[0.4, -0.2, 1.1, 0.3]])
    r = jnp.array([[0.7, -2.0]])
    u = batch_inverse(p, x, r)
    np.testing.assert_allclose(batch_response(p, x, u), r, rtol=1e-12, atol=1e-12)
    B = np.array([[2.0, math.cos(0.4)], [0.5, 3.0]])
    f0 = -np.array([4.0, 9.0]) * np.array([0.4, -0.2]) - np.sin([1.1, 0.3])
    np.testing.assert_allclose(
        u[0], np.linalg.solve(B, np.asarray(r[0]) - f0), rtol=1e-12, atol=1e-12
    )
    dx = batch_dynamics(p, x, u)
    np.testing.assert_array_equal(dx[0, :2], x[0, 2:])


# ------------------------------------------------------------------------------------------------
# integrators
# ------------------------------------------------------------------------------------------------
def np_vdp_dynamics(p, x, u):
    return np.array([x[1], vdp_np(p, x[0], x[1], u)])


def np_euler_loop(f, x0, us, dt):
    xs = [np.array(x0, dtype=float)]
    for n, u in enumerate(us):
        xs.append(xs[-1] + dt * f(n * dt, xs[-1], u))
    return np.array(xs)


def np_rk4_loop(f, x0, us, dt):
    xs = [np.array(x0, dtype=float)]
    for n, u in enumerate(us):
        t, x = n * dt, xs[-1]
        k1 = f(t, x, u)
        k2 = f(t + dt / 2, x + dt / 2 * k1, u)
        k3 = f(t + dt / 2, x + dt / 2 * k2, u)
        k4 = f(t + dt, x + dt * k3, u)
        xs.append(x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4))
    return np.array(xs)


@pytest.fixture(scope="module")
def vdp_inputs():
    dt = 1e-3
    us = 40.0 * np.sin(3.0 * np.arange(300) * dt)
    return dt, us


@pytest.mark.parametrize("method", ["euler", "rk4"])
def test_integrators_match_numpy_loops(method, vdp_inputs):
    dt, us = vdp_inputs
    _, p = TABLES["VDP_EXACT"]
    x0 = np.array([0.2, -1.0])
    step = get_integrator(method)
    xs = simulate_open_loop(VDP_EXACT, jnp.asarray(x0), jnp.asarray(us)[:, None], dt, step=step)
    loop = np_euler_loop if method == "euler" else np_rk4_loop
    ref = loop(lambda t, x, u: np_vdp_dynamics(p, x, u), x0, us, dt)
    assert xs.shape == (len(us) + 1, 2)
    np.testing.assert_allclose(xs, ref, rtol=1e-12, atol=1e-12)
    # one step alone, too
    one = (euler_step if method == "euler" else rk4_step)(
        VDP_EXACT, 0.0, jnp.asarray(x0), jnp.array([us[0]]), dt
    )
    np.testing.assert_allclose(one, ref[1], rtol=1e-14, atol=1e-15)


def test_get_integrator_bad_name():
    with pytest.raises(ValueError, match="integrator='midpoint'"):
        get_integrator("midpoint")


def _linear_errors(step, dts, c=2.0, d=5.0, u=0.8, x0=1.5, T=1.0):
    """|x_num(T) − x(T)| for ẋ = −c x + d u, constant u; x(T) in closed form."""
    plant = FirstOrderLTI(c=c, d=d)
    exact = x0 * math.exp(-c * T) + d * u / c * (1 - math.exp(-c * T))
    one_step = jax.jit(lambda t, x, dt: step(plant, t, x, jnp.array([u]), dt))  # one compilation
    errs = []
    for dt in dts:
        x = jnp.array([x0])
        for n in range(round(T / dt)):
            x = one_step(n * dt, x, dt)
        errs.append(abs(float(x[0]) - exact))
    return np.array(errs)


@pytest.mark.parametrize("method,order", [("euler", 1.0), ("rk4", 4.0)])
def test_convergence_order(method, order):
    dts = np.array([0.1, 0.05, 0.025, 0.0125])
    errs = _linear_errors(get_integrator(method), dts)
    slope = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    assert abs(slope - order) < 0.1, (method, slope, errs)
    # each halving divides the error by ≈ 2^order
    ratios = errs[:-1] / errs[1:]
    np.testing.assert_allclose(ratios, 2**order, rtol=0.12)


# ------------------------------------------------------------------------------------------------
# JAX behaviour: vmap over parameters, no recompilation
# ------------------------------------------------------------------------------------------------
def test_vmap_over_parameters():
    cs = jnp.array([0.5, 1.0, 2.0, 3.0])
    ds = jnp.array([4.0, 5.0, 6.0, 1.0])
    dt, n, u = 1e-2, 50, 0.3
    us = jnp.full((n, 1), u)

    def final_state(c, d):
        plant = FirstOrderLTI(c=c, d=d)  # built inside vmap: fields are tracers
        return simulate_open_loop(plant, jnp.array([1.0]), us, dt)[-1, 0]

    batch = jax.vmap(final_state)(cs, ds)
    # Euler on the linear plant has the closed form x_n = a^n x0 + (1 − a^n)/(1 − a)·dt·d·u, a = 1 −
    # c dt
    for c, d, got in zip(np.asarray(cs), np.asarray(ds), np.asarray(batch)):
        a = 1 - c * dt
        ref = a**n * 1.0 + (1 - a**n) / (1 - a) * dt * d * u
        np.testing.assert_allclose(got, ref, rtol=1e-12)
    # vmap over pytrees of plants as well
    plants = jax.vmap(lambda c, d: FirstOrderLTI(c=c, d=d))(cs, ds)
    r = jax.vmap(lambda p: p.response(0.0, jnp.array([1.0]), jnp.array([1.0])))(plants)
    np.testing.assert_allclose(r[:, 0], -cs + ds, rtol=1e-15)


def test_jitted_simulation_does_not_recompile():
    traces = []

    @jax.jit
    def sim(plant, x0, us):
        traces.append(1)  # Python side effect: runs only when tracing
        return simulate_open_loop(plant, x0, us, 1e-3, step=rk4_step)

    us = jnp.asarray(RNG.normal(size=(40, 1)))
    a = sim(VDP_EXACT, jnp.array([0.1, 0.0]), us)
    b = sim(VDP_APPROX, jnp.array([-0.3, 2.0]), us * 3.0)  # new values, same shapes and dtypes
    c = sim(VanDerPol(m=1.5, k=90.0, b=1.0, d=1.0, c=0.1, e=2.5), jnp.array([0.0, 0.0]), us)
    assert len(traces) == 1
    assert sim._cache_size() == 1
    assert not np.allclose(a, b) and not np.allclose(b, c)
    # the answers are the un-jitted ones
    np.testing.assert_allclose(
        b,
        simulate_open_loop(VDP_APPROX, jnp.array([-0.3, 2.0]), us * 3.0, 1e-3, step=rk4_step),
        rtol=1e-13,
        atol=1e-13,
    )
    # Duffing is another structure: one more trace, and only one
    sim(DUFFING_EXACT, jnp.array([0.1, 0.0]), us)
    sim(Duffing(m=2.0, k=1.0, l=0.0, b=0.0), jnp.array([0.1, 0.0]), us)
    assert len(traces) == 2
