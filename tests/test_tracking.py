"""Kinematic tracking laws (thesis §2.3, §3.4; Kósi's FPTControl.jl ``KB``).

Values: the P/PI/PD/PID formulas against hand-written expressions and the binomial forms
(d/dt + Λ)^r e = 0 / (d/dt + Λ)^(r+1) ∫e = 0. Laws: a perfect-model loop driven by the law gives
the closed-form error dynamics, within the Euler error, which halves with Δt.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import banach  # noqa: F401  (float64)
from banach.control.adaptive import AdaptiveController, simulate_tracking
from banach.models import Plant
from banach.tracking import TrackingLaw

RNG = np.random.default_rng(7)
LAM = 3.7
DT = 1e-3


def _desired(law, nominal, x, integ, dt=DT):
    r, integ_next = law.desired(jnp.asarray(nominal), jnp.asarray(x), jnp.asarray(integ), dt)
    return np.asarray(r), np.asarray(integ_next)


@pytest.fixture(scope="module")
def data():
    """Random nominal derivatives (4, 2), states and integrals for n_dof = 2."""
    return {
        "nom": RNG.normal(size=(4, 2)),  # x_N, ẋ_N, ẍ_N, x_N^(3)
        "x": RNG.normal(size=(3, 2)),  # q, q̇, q̈ (use the first r rows)
        "integ": RNG.normal(size=2),
    }


def test_first_order_P(data):
    nom, x, I = data["nom"], data["x"], data["integ"]
    law = TrackingLaw(LAM, order=1)
    r, I_next = _desired(law, nom[:2], x[0], I)
    e = nom[0] - x[0]
    np.testing.assert_allclose(r, nom[1] + LAM * e, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(I_next, I + DT * e, rtol=1e-14, atol=1e-15)  # ∫e by Euler, after use


def test_first_order_PI(data):
    nom, x, I = data["nom"], data["x"], data["integ"]
    law = TrackingLaw(LAM, order=1, integral=True)
    r, I_next = _desired(law, nom[:2], x[0], I)
    e = nom[0] - x[0]
    np.testing.assert_allclose(r, nom[1] + 2 * LAM * e + LAM**2 * I, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(I_next, I + DT * e, rtol=1e-14, atol=1e-15)


def test_second_order_PD(data):
    nom, x, I = data["nom"], data["x"], data["integ"]
    law = TrackingLaw(LAM, order=2)
    state = np.concatenate([x[0], x[1]])  # [q, q̇] stacked, n_dof = 2
    r, I_next = _desired(law, nom[:3], state, I)
    e, ed = nom[0] - x[0], nom[1] - x[1]
    np.testing.assert_allclose(r, nom[2] + 2 * LAM * ed + LAM**2 * e, rtol=1e-14, atol=1e-13)
    np.testing.assert_allclose(I_next, I + DT * e, rtol=1e-14, atol=1e-15)


def test_second_order_PID(data):
    nom, x, I = data["nom"], data["x"], data["integ"]
    law = TrackingLaw(LAM, order=2, integral=True)
    state = np.concatenate([x[0], x[1]])
    r, _ = _desired(law, nom[:3], state, I)
    e, ed = nom[0] - x[0], nom[1] - x[1]
    # Kósi's FPTControl.jl ``KB``: ẍ_N + 3Λ ė + 3Λ² e + Λ³ ∫e
    np.testing.assert_allclose(
        r, nom[2] + 3 * LAM * ed + 3 * LAM**2 * e + LAM**3 * I, rtol=1e-14, atol=1e-12
    )


@pytest.mark.parametrize("order", [1, 2, 3])
@pytest.mark.parametrize("integral", [False, True])
def test_binomial_forms(order, integral, data):
    nom, x, I = data["nom"], data["x"], data["integ"]
    law = TrackingLaw(LAM, order=order, integral=integral)
    state = np.concatenate(list(x[:order]))
    r, _ = _desired(law, nom[: order + 1], state, I)
    errs = [nom[k] - x[k] for k in range(order)]  # e, ė, …
    if integral:
        errs = [I] + errs  # e^(-1) = ∫e
        n = order + 1
    else:
        n = order
    # (d/dt + Λ)^n applied: the top derivative's coefficient is 1, the others C(n, k) Λ^(n−k)
    expected = nom[order] + sum(math.comb(n, k) * LAM ** (n - k) * errs[k] for k in range(n))
    np.testing.assert_allclose(r, expected, rtol=1e-13, atol=1e-12)
    if order == 3 and not integral:  # spelled out: x⃛_N + 3Λ ë + 3Λ² ė + Λ³ e
        e, ed, edd = errs
        np.testing.assert_allclose(
            r, nom[3] + 3 * LAM * edd + 3 * LAM**2 * ed + LAM**3 * e, rtol=1e-13
        )


def test_zero_error_gives_nominal(data):
    nom = data["nom"]
    for integral in (False, True):
        law = TrackingLaw(LAM, order=2, integral=integral)
        r, I_next = _desired(law, nom[:3], np.concatenate([nom[0], nom[1]]), np.zeros(2))
        np.testing.assert_array_equal(r, nom[2])
        np.testing.assert_array_equal(I_next, np.zeros(2))


def test_init_and_bad_order():
    law = TrackingLaw(2.0, order=2, integral=True)
    I0 = law.init(3)
    assert I0.shape == (3,) and I0.dtype == jnp.float64 and not np.any(np.asarray(I0))
    assert jnp.asarray(law.Lambda).dtype == jnp.float64
    with pytest.raises(ValueError, match="order=0"):
        TrackingLaw(1.0, order=0)


def test_lambda_is_data_not_structure():
    """Two laws with different Λ share one compilation (Λ is an array leaf)."""
    traces = []

    @jax.jit
    def f(law, nom, x):
        traces.append(1)
        return law.desired(nom, x, jnp.zeros(1), DT)[0]

    nom, x = jnp.ones((3, 1)), jnp.zeros(2)
    a = f(TrackingLaw(1.0, order=2), nom, x)
    b = f(TrackingLaw(2.0, order=2), nom, x)
    assert len(traces) == 1
    np.testing.assert_allclose([a[0], b[0]], [1 + 2 + 1, 1 + 4 + 4], rtol=1e-15)


# ------------------------------------------------------------------------------------------------
# error dynamics of the closed loop with a perfect model
# ------------------------------------------------------------------------------------------------
class DoubleIntegrator(Plant):
    """q̈ = u."""

    order = 2

    def response(self, t, x, u):
        return u


class SingleIntegrator(Plant):
    """q̇ = u."""

    order = 1

    def response(self, t, x, u):
        return u


def _sin_nominal(order, dt, T):
    """x_N = sin(ωt) and its exact derivatives, shape (T, order + 1, 1)."""
    w = 1.3
    t = dt * np.arange(T)
    rows = [np.sin(w * t), w * np.cos(w * t), -(w**2) * np.sin(w * t)][: order + 1]
    return jnp.asarray(np.stack(rows, axis=1)[:, :, None]), t, w


@pytest.fixture(scope="module")
def run_loop():
    """Jitted perfect-model loop (one compilation per plant/law structure and length)."""

    @jax.jit
    def run(controller, plant, x0, nominal, dt):
        return simulate_tracking(controller, plant, x0, nominal, dt)[0]

    return run


@pytest.mark.parametrize("case", ["PD2", "PI1"])
def test_error_dynamics_closed_form(case, run_loop):
    """PD order 2: ë + 2Λė + Λ²e = 0 → e = e0(1 + Λt)e^{−Λt} (ė0 = 0);
    PI order 1: ė = −2Λe − Λ²∫e → e = e0(1 − Λt)e^{−Λt}."""
    lam, e0, t_end = 4.0, 0.5, 2.0
    errs = []
    for dt in (2e-3, 1e-3):
        T = round(t_end / dt)
        if case == "PD2":
            plant, law = DoubleIntegrator(), TrackingLaw(lam, order=2)
            nominal, t, w = _sin_nominal(2, dt, T)
            x0 = jnp.array([0.0 - e0, w])  # position error e0, no velocity error
            closed = e0 * (1 + lam * t) * np.exp(-lam * t)
        else:
            plant, law = SingleIntegrator(), TrackingLaw(lam, order=1, integral=True)
            nominal, t, w = _sin_nominal(1, dt, T)
            x0 = jnp.array([0.0 - e0])
            closed = e0 * (1 - lam * t) * np.exp(-lam * t)
        xs = run_loop(AdaptiveController(plant, law, None), plant, x0, nominal, dt)
        e = np.asarray(nominal[:, 0, 0]) - np.asarray(xs[:-1, 0])
        err = np.max(np.abs(e - closed))
        # Euler: O(Δt) global error, measured 0.28 (PD2) and 0.41 (PI1) × Λ·e0·Δt
        assert err < lam * e0 * dt, (case, dt, err)
        errs.append(err)
        assert np.abs(e[-1]) < 1e-2 * e0  # the error really decays
    # explicit Euler: halving Δt halves the discrepancy
    np.testing.assert_allclose(errs[0] / errs[1], 2.0, rtol=0.1)
