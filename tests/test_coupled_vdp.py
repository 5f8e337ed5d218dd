"""Two coupled van der Pol oscillators (banach.models.coupled_vdp): the dynamics against a plain
NumPy transcription of the equations and against scipy's solve_ivp, the coupling's symmetry
(Newton's third law, its potential, the exchange of the oscillators), the uncoupled limit
against two copies of (3.4), and the inverse model."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import banach  # noqa: F401  (x64)
from banach.integrate import get_integrator, simulate_open_loop
from banach.models.coupled_vdp import (
    COUPLED_VDP_APPROX,
    COUPLED_VDP_EXACT,
    COUPLED_VDP_GENERATOR,
    CoupledVanDerPol,
)
from banach.models.vanderpol import VDP_APPROX, VDP_EXACT, VDP_GENERATOR

SETS = {
    "exact": (COUPLED_VDP_EXACT, VDP_EXACT),
    "approx": (COUPLED_VDP_APPROX, VDP_APPROX),
    "generator": (COUPLED_VDP_GENERATOR, VDP_GENERATOR),
}
rng = np.random.default_rng(7)
STATES = rng.uniform(-2.5, 2.5, size=(20, 4))
INPUTS = rng.uniform(-300, 300, size=(20, 2))


def _numpy_rhs(p, x, u):
    """The model's equations written out by hand, oscillator by oscillator."""
    x1, x2, v1, v2 = x
    m, k, b, d, c, e = (np.broadcast_to(np.asarray(getattr(p, n)), (2,)) for n in "mkbdce")
    kap, gam = float(p.kappa), float(p.gamma)
    a1 = (
        -k[0] * x1
        - b[0] * (x1**2 - d[0]) * v1
        - c[0] * x1**3
        + kap * (x2 - x1)
        + gam * (x2 - x1) ** 3
        + e[0] * u[0]
    ) / m[0]
    a2 = (
        -k[1] * x2
        - b[1] * (x2**2 - d[1]) * v2
        - c[1] * x2**3
        + kap * (x1 - x2)
        + gam * (x1 - x2) ** 3
        + e[1] * u[1]
    ) / m[1]
    return np.array([a1, a2])


@pytest.mark.parametrize("name", SETS)
def test_response_matches_the_equations(name):
    plant, _ = SETS[name]
    for x, u in zip(STATES, INPUTS):
        got = np.asarray(plant.response(0.0, jnp.asarray(x), jnp.asarray(u)))
        np.testing.assert_allclose(got, _numpy_rhs(plant, x, u), rtol=1e-13, atol=1e-10)
        dyn = np.asarray(plant.dynamics(0.0, jnp.asarray(x), jnp.asarray(u)))
        np.testing.assert_allclose(dyn[:2], x[2:], rtol=0, atol=0)


@pytest.mark.parametrize("name", SETS)
def test_uncoupled_limit_is_two_copies_of_3_4(name):
    coupled, single = SETS[name]
    free = CoupledVanDerPol(
        m=coupled.m,
        k=coupled.k,
        b=coupled.b,
        d=coupled.d,
        c=coupled.c,
        e=coupled.e,
        kappa=0.0,
        gamma=0.0,
    )
    for x, u in zip(STATES, INPUTS):
        got = np.asarray(free.response(0.0, jnp.asarray(x), jnp.asarray(u)))
        for i in range(2):
            ref = single.response(0.0, jnp.array([x[i], x[2 + i]]), jnp.array([u[i]]))
            np.testing.assert_allclose(got[i], float(ref[0]), rtol=1e-14, atol=1e-12)


def test_coupling_obeys_newtons_third_law_and_derives_from_its_potential():
    p = COUPLED_VDP_EXACT
    for x in STATES:
        q = jnp.asarray(x[:2])
        f = np.asarray(p.coupling_force(q))
        assert f[0] == pytest.approx(-f[1], abs=1e-12)
        # F_i = -dV/dx_i with V = kappa*D^2/2 + gamma*D^4/4, D = x_2 - x_1
        V = lambda q: p.kappa * (q[1] - q[0]) ** 2 / 2 + p.gamma * (q[1] - q[0]) ** 4 / 4
        np.testing.assert_allclose(f, -np.asarray(jax.grad(V)(q)), rtol=1e-13, atol=1e-11)
        # the momentum balance: the coupling cancels in m1*a1 + m2*a2 (u = 0)
        free = CoupledVanDerPol(m=p.m, k=p.k, b=p.b, d=p.d, c=p.c, e=p.e, kappa=0.0, gamma=0.0)
        a, a0 = (np.asarray(s.response(0.0, jnp.asarray(x), jnp.zeros(2))) for s in (p, free))
        assert float(np.sum(np.asarray(p.m) * (a - a0))) == pytest.approx(0.0, abs=1e-9)
    # nonlinear: the coupling force is not proportional to the stretch
    f1 = p.coupling_force(jnp.array([0.0, 0.1]))[0]
    f2 = p.coupling_force(jnp.array([0.0, 1.0]))[0]
    assert float(f2 / f1) == pytest.approx((50 * 1 + 20) / (50 * 0.1 + 20 * 1e-3), rel=1e-12)


def test_exchanging_identical_oscillators_exchanges_the_response():
    p = COUPLED_VDP_APPROX
    swap = np.array([1, 0])
    for x, u in zip(STATES, INPUTS):
        xs = np.concatenate([x[:2][swap], x[2:][swap]])
        a = np.asarray(p.response(0.0, jnp.asarray(x), jnp.asarray(u)))
        b = np.asarray(p.response(0.0, jnp.asarray(xs), jnp.asarray(u[swap])))
        np.testing.assert_allclose(b, a[swap], rtol=1e-14, atol=1e-11)


@pytest.mark.parametrize("name", SETS)
def test_inverse_model_round_trip(name):
    plant, _ = SETS[name]
    for x, u in zip(STATES, INPUTS):
        r = plant.response(0.0, jnp.asarray(x), jnp.asarray(u))
        np.testing.assert_allclose(
            np.asarray(plant.inverse(0.0, jnp.asarray(x), r)), u, rtol=1e-11, atol=1e-9
        )


def test_trajectory_against_solve_ivp():
    """RK4 at 1e-4 s against scipy's DOP853 at rtol 1e-11 over 2 s under constant forces."""
    plant = COUPLED_VDP_GENERATOR
    F = np.array([300.0, 150.0])
    dt, T = 1e-4, 20000
    xs = np.asarray(
        simulate_open_loop(
            plant, jnp.zeros(4), jnp.tile(jnp.asarray(F), (T, 1)), dt, step=get_integrator("rk4")
        )
    )
    sol = solve_ivp(
        lambda t, x: np.concatenate([x[2:], _numpy_rhs(plant, x, F)]),
        (0.0, T * dt),
        np.zeros(4),
        method="DOP853",
        rtol=1e-11,
        atol=1e-12,
        t_eval=dt * np.arange(0, T + 1, 1000),
    )
    np.testing.assert_allclose(xs[::1000], sol.y.T, rtol=0, atol=1e-7)
    # the generator under (300, 150) N: the oscillators move differently, so the coupling works
    assert np.max(np.abs(xs[:, 0] - xs[:, 1])) > 0.1


def test_bad_shapes_are_rejected():
    with pytest.raises(ValueError, match="kappa"):
        CoupledVanDerPol(m=1.0, k=1.0, b=1.0, d=1.0, c=1.0, e=1.0, kappa=[1.0, 2.0], gamma=0.0)
    with pytest.raises(ValueError, match="m must"):
        CoupledVanDerPol(m=[1.0, 2.0, 3.0], k=1.0, b=1.0, d=1.0, c=1.0, e=1.0, kappa=1.0, gamma=0.0)


def test_two_dof_horizon_problem_on_the_coupled_model():
    """The horizon problem (3.5) built from the 2-DoF plant: shot positions satisfy the constraint
    written out in NumPy with the hand-coded dynamics, and ∇∇Φ is symmetric of size 3·N·2."""
    from banach.control.horizon import HorizonContext, HorizonProblem
    from banach.costs import Power

    plant, dt, N = COUPLED_VDP_APPROX, 1e-3, 5
    P = HorizonProblem(
        model=plant, dt=dt, horizon=N, tracking=Power(0.5, 2.0), control=Power(100.0, 2.0)
    )
    x0 = np.array([0.3, -0.2, 1.0, 0.5])
    ctx = HorizonContext(jnp.asarray(0.0), jnp.asarray(x0), jnp.zeros((N + 2, 2)))
    v = jnp.asarray(rng.uniform(-200, 200, size=(N, 2)))
    q = np.concatenate(
        [[x0[:2], x0[:2] + dt * x0[2:]], np.asarray(eqx.filter_jit(type(P).shoot)(P, v, ctx))]
    )
    for j in range(N):
        state = np.concatenate([q[j], (q[j + 1] - q[j]) / dt])
        c = q[j + 2] - 2 * q[j + 1] + q[j] - dt**2 * _numpy_rhs(plant, state, np.asarray(v[j]))
        np.testing.assert_allclose(c, 0.0, atol=1e-12)
    z = P.join(jnp.asarray(q[2:]), v, jnp.ones((N, 2)))
    H = np.asarray(eqx.filter_jit(type(P).hessian)(P, z, ctx))
    assert H.shape == (6 * N, 6 * N)
    np.testing.assert_allclose(H, H.T, rtol=0, atol=1e-9 * np.abs(H).max())
