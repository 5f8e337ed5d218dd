"""Tests for banach.costs: the power (2.10)/(2.11) and tamed (3.14)/(3.15) cost terms.

References are independent of the module: NumPy closed forms of |e/A|^alpha, (3.14) and (3.15),
central finite differences in float64, and the analytic limits at e = 0.
"""

import dataclasses
import math

import numpy as np
import pytest

import banach  # noqa: F401  (float64)
import jax
import jax.numpy as jnp

from banach.costs import CostTerm, Power, Tamed, soft_sign

# alpha values of the thesis's experiment tables
POWER_ALPHAS = [1.0, 1.01, 1.8, 2.0, 3.0, 4.0, 6.0, 6.1, 8.0]
TAMED_ALPHAS = [1.01, 1.8, 2.0, 6.0]
# (alpha, eps): default smoothing for every alpha, exact (eps = 0) where allowed (alpha >= 2)
POWER_CASES = [(a, 1e-6) for a in POWER_ALPHAS] + [(a, 0.0) for a in POWER_ALPHAS if a >= 2]
A, M, W = 0.6, 0.6, 0.1  # thesis §3.7 (A_x = 0.6, M = 0.6, W = 0.1)


# ------------------------------------------------------------------------------------------------
# independent NumPy references
# ------------------------------------------------------------------------------------------------
def np_power(e, A, alpha):
    return np.abs(np.asarray(e, float) / A) ** alpha


def np_tamed(e, A, alpha, M, W):
    e = np.asarray(e, float)
    return np.log1p(M * (e * np.tanh(e / W) / A) ** alpha)


def np_slope_315(e, A, alpha, M, W):
    """(3.15): tanh(e/W) · M·alpha·xi^(alpha-1)/A / (1 + M·xi^alpha)."""
    e = np.asarray(e, float)
    xi = e * np.tanh(e / W) / A
    return np.tanh(e / W) * M * alpha * xi ** (alpha - 1) / A / (1 + M * xi**alpha)


def fd1(f, x, h):
    return (f(x + h) - f(x - h)) / (2 * h)


def fd2(f, x, h):
    return (f(x + h) - 2 * f(x) + f(x - h)) / h**2


@jax.jit
def _grad_hess(term, e):
    f = lambda x: jnp.sum(term(x))  # noqa: E731
    return jax.grad(f)(e), jax.hessian(f)(e)


def grad_hess(term, e):
    """jax.grad and jax.hessian of sum(term(e)).

    The term is a traced argument, so one compilation serves every alpha/A of a class and shape
    (keeps the suite fast); ``test_closed_over_terms_match`` checks the terms closed over as
    constants (Python-float parameters, as a solver closing over its cost sees them) agree.
    """
    g, H = _grad_hess(term, jnp.asarray(e, dtype=jnp.float64))
    return np.asarray(g), np.asarray(H)


def assert_all_finite(*arrays):
    for a in arrays:
        assert np.all(np.isfinite(np.asarray(a))), a


def test_x64_and_interface():
    assert jnp.asarray(1.0).dtype == jnp.float64
    assert issubclass(Power, CostTerm) and issubclass(Tamed, CostTerm)
    with pytest.raises(TypeError):
        CostTerm()  # abstract
    p = Power(A=1.0, alpha=2.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.A = 2.0  # immutable
    e = jnp.linspace(-1, 1, 12).reshape(3, 4)
    assert p(e).shape == (3, 4) and Tamed(A=1.0, alpha=2.0)(e).shape == (3, 4)
    assert p(0.5).shape == ()


# ------------------------------------------------------------------------------------------------
# Power: values
# ------------------------------------------------------------------------------------------------
S_GRID = np.concatenate([-np.logspace(-2, 2, 41), np.logspace(-2, 2, 41)])  # |s| >= 1e-2


@pytest.mark.parametrize("alpha", [a for a in POWER_ALPHAS if a >= 2])
def test_power_eps0_is_exact(alpha):
    e = S_GRID * A
    got = np.asarray(Power(A=A, alpha=alpha, eps=0.0)(e))
    np.testing.assert_allclose(got, np_power(e, A, alpha), rtol=1e-13, atol=0)
    assert float(Power(A=A, alpha=alpha, eps=0.0)(0.0)) == 0.0


def deviation_bound(s, alpha, eps):
    """Documented bound on |P_eps(s) - |s|^alpha| / |s|^alpha."""
    s = np.abs(s)
    if alpha <= 2:
        return (eps / s) ** alpha
    return (alpha / 2) * (eps / s) ** 2 * (1 + (eps / s) ** 2) ** (alpha / 2 - 1)


@pytest.mark.parametrize("alpha", POWER_ALPHAS)
def test_power_default_eps_within_documented_bound(alpha):
    eps = 1e-6
    e = S_GRID * A
    ref = np_power(e, A, alpha)
    dev = np.asarray(Power(A=A, alpha=alpha)(e)) - ref
    # sign of the deviation: <= 0 for alpha <= 2, >= 0 for alpha >= 2 (up to rounding, 1e-14 rel)
    if alpha < 2:
        assert np.all(dev <= 1e-14 * ref)
    if alpha > 2:
        assert np.all(dev >= -1e-14 * ref)
    # size: within the documented relative bound, plus float64 rounding (1e-14 relative)
    assert np.all(np.abs(dev) / ref <= deviation_bound(e / A, alpha, eps) * (1 + 1e-9) + 1e-14)
    assert float(Power(A=A, alpha=alpha)(0.0)) == 0.0


@pytest.mark.parametrize("alpha", [1.0, 1.01])
def test_power_bound_is_sharp_for_alpha_below_2(alpha):
    # for alpha < 2 the deviation tends to -eps^alpha as |s| grows: the bound eps^alpha is sharp
    eps = 1e-6
    s = 1e3
    dev = float(Power(A=1.0, alpha=alpha, eps=eps)(s)) - s**alpha
    assert -(eps**alpha) <= dev <= -0.99 * eps**alpha


@pytest.mark.parametrize("alpha", POWER_ALPHAS)
def test_power_small_eps_relative_1e9(alpha):
    # with eps = 1e-12 the smoothing is below 1e-9 relative wherever |s| >= 1e-2
    # (the default eps = 1e-6 gives up to 1e-4 there for alpha = 1: see the bound test above)
    e = S_GRID * A
    got = np.asarray(Power(A=A, alpha=alpha, eps=1e-12)(e))
    np.testing.assert_allclose(got, np_power(e, A, alpha), rtol=1e-9, atol=0)


# ------------------------------------------------------------------------------------------------
# derivatives away from 0 vs finite differences
# ------------------------------------------------------------------------------------------------
E_POINTS = np.array([-1.5, -0.4, -0.03, 0.02, 0.1, 0.3, 0.9])
H1, H2 = 1e-6, 1e-4  # FD steps for first / second derivatives (e is O(0.01 .. 1))


def check_against_fd(term, ref, e_points, rtol_g=1e-7, rtol_h=1e-5):
    g, H = grad_hess(term, e_points)
    g_fd = np.array([fd1(ref, x, H1 * max(abs(x), 0.05)) for x in e_points])
    h_fd = np.array([fd2(ref, x, H2 * max(abs(x), 0.05)) for x in e_points])
    # the Hessian of a sum of elementwise terms is diagonal
    np.testing.assert_array_equal(H - np.diag(np.diag(H)), 0.0)
    # tolerances: FD rounding ~1e-16·f/h and ~1e-16·f/h², truncation ~h²; atol scaled by |f|
    scale = np.maximum(np.abs(ref(e_points)), 1.0)
    np.testing.assert_allclose(g, g_fd, rtol=rtol_g, atol=1e-8 * scale.max())
    np.testing.assert_allclose(np.diag(H), h_fd, rtol=rtol_h, atol=1e-5 * scale.max())


@pytest.mark.parametrize("alpha, eps", POWER_CASES)
def test_power_derivatives_vs_fd(alpha, eps):
    e = np.array([-1.5, -0.4, -0.05, 0.05, 0.3, 0.9])  # |s| >= 0.08: smoothing effect < 1e-10
    check_against_fd(Power(A=A, alpha=alpha, eps=eps), lambda x: np_power(x, A, alpha), e)


@pytest.mark.parametrize("alpha", [1.0] + TAMED_ALPHAS)
def test_tamed_exact_derivatives_vs_fd(alpha):
    check_against_fd(Tamed(A=A, alpha=alpha), lambda x: np_tamed(x, A, alpha, M, W), E_POINTS)


@pytest.mark.parametrize("alpha", [1.0] + TAMED_ALPHAS)
def test_tamed_soft_derivatives_are_315_and_its_derivative(alpha):
    term = Tamed(A=A, alpha=alpha, soft_sign_derivative=True)
    # values unchanged
    np.testing.assert_allclose(
        np.asarray(term(E_POINTS)), np_tamed(E_POINTS, A, alpha, M, W), rtol=1e-13
    )
    g, H = grad_hess(term, E_POINTS)
    # first derivative: (3.15) exactly (same expression, different evaluation: 1e-12)
    np.testing.assert_allclose(g, np_slope_315(E_POINTS, A, alpha, M, W), rtol=1e-12)
    # second derivative: the derivative of the (3.15) expression (FD of the NumPy (3.15))
    slope = lambda x: np_slope_315(x, A, alpha, M, W)  # noqa: E731
    h_fd = np.array([fd1(slope, x, H1 * max(abs(x), 0.05)) for x in E_POINTS])
    np.testing.assert_allclose(np.diag(H), h_fd, rtol=1e-6, atol=1e-8)
    np.testing.assert_array_equal(H - np.diag(np.diag(H)), 0.0)


def test_power_alpha1_curvature_at_zero_is_smoothing():
    # LTI's A_1 term: the kink becomes a curvature 1/(A² eps) at 0 — finite
    A1, eps = 1.1, 1e-6
    term = Power(A=A1, alpha=1.0, eps=eps)
    hess0 = float(jax.hessian(term)(0.0))
    assert math.isfinite(hess0)
    np.testing.assert_allclose(hess0, 1.0 / (A1**2 * eps), rtol=1e-12)
    # independent check: FD of the NumPy smoothed formula inside the smoothed region |e| << eps·A
    np_smoothed = lambda x: np.sqrt((x / A1) ** 2 + eps**2) - eps  # noqa: E731
    np.testing.assert_allclose(fd2(np_smoothed, 0.0, 1e-3 * eps * A1), hess0, rtol=1e-5)


@pytest.mark.parametrize("alpha", POWER_ALPHAS)
def test_power_hessian_at_zero_formula(alpha):
    eps = 1e-6
    hess0 = float(jax.hessian(Power(A=A, alpha=alpha, eps=eps))(0.0))
    np.testing.assert_allclose(hess0, alpha * eps ** (alpha - 2) / A**2, rtol=1e-12)


# ------------------------------------------------------------------------------------------------
# e = 0: no NaN / inf, exact limits
# ------------------------------------------------------------------------------------------------
ZERO_INPUTS = [0.0, np.array([0.0, 0.3, 0.0, -0.2, 0.0])]


@pytest.mark.parametrize("e", ZERO_INPUTS, ids=["scalar", "vector"])
@pytest.mark.parametrize("alpha, eps", POWER_CASES)
def test_power_finite_at_zero(e, alpha, eps):
    term = Power(A=A, alpha=alpha, eps=eps)
    g, H = grad_hess(term, e)
    assert_all_finite(term(e), g, H)
    zero = np.asarray(e) == 0
    assert np.all(np.atleast_1d(g)[np.atleast_1d(zero)] == 0.0)
    if eps == 0.0:  # exact limits: 2/A² for alpha = 2, 0 above
        want = 2 / A**2 if alpha == 2 else 0.0
        np.testing.assert_allclose(
            np.atleast_1d(np.diag(np.atleast_2d(H)))[np.atleast_1d(zero)], want, rtol=1e-14, atol=0
        )


@pytest.mark.parametrize("e", ZERO_INPUTS, ids=["scalar", "vector"])
@pytest.mark.parametrize("alpha", [1.0] + TAMED_ALPHAS)
@pytest.mark.parametrize("soft", [False, True], ids=["exact", "soft315"])
def test_tamed_finite_at_zero_and_limits(e, alpha, soft):
    term = Tamed(A=A, alpha=alpha, M=M, W=W, soft_sign_derivative=soft)
    g, H = grad_hess(term, e)
    assert_all_finite(term(e), g, H)
    zero = np.atleast_1d(np.asarray(e) == 0)
    g0 = np.atleast_1d(g)[zero]
    h0 = np.diag(np.atleast_2d(H))[zero]
    assert np.all(g0 == 0.0) and np.all(np.asarray(term(e))[np.asarray(e) == 0] == 0.0)
    if alpha == 1.0:
        # exact: h ≈ M e²/(W A) → 2M/(WA); (3.15) drops half of d(e tanh(e/W))/de → M/(WA)
        want = (M / (W * A)) if soft else (2 * M / (W * A))
    else:
        want = 0.0
    np.testing.assert_allclose(h0, want, rtol=1e-12, atol=0)


def test_tamed_exact_curvature_at_zero_vs_fd():
    # independent check of 2M/(W·A) for alpha = 1 (FD of the NumPy (3.14))
    f = lambda x: np_tamed(x, A, 1.0, M, W)  # noqa: E731
    np.testing.assert_allclose(fd2(f, 0.0, 1e-4), 2 * M / (W * A), rtol=1e-6)


def test_tamed_tiny_errors_stay_finite():
    # bases far below the guard floor (xi ~ 1e-300 and subnormal) give finite derivatives
    e = np.array([1e-150, -1e-160, 1e-200, 5e-324])
    for alpha in [1.0] + TAMED_ALPHAS:
        for soft in (False, True):
            g, H = grad_hess(Tamed(A=A, alpha=alpha, soft_sign_derivative=soft), e)
            assert_all_finite(g, H)
    for alpha in [a for a in POWER_ALPHAS if a >= 2]:
        g, H = grad_hess(Power(A=A, alpha=alpha, eps=0.0), e)
        assert_all_finite(g, H)


# ------------------------------------------------------------------------------------------------
# (3.15) against autodiff
# ------------------------------------------------------------------------------------------------
@jax.jit
def _grad_each(term, e):
    return jax.vmap(jax.grad(term))(e)


def rel_diff_315(e, alpha, A=A, M=M, W=W):
    e = jnp.asarray(e, dtype=jnp.float64)
    exact = _grad_each(Tamed(A=A, alpha=alpha, M=M, W=W), e)
    soft = _grad_each(Tamed(A=A, alpha=alpha, M=M, W=W, soft_sign_derivative=True), e)
    return np.abs(np.asarray(soft - exact) / np.asarray(exact))


@pytest.mark.parametrize("alpha", [1.0] + TAMED_ALPHAS)
def test_315_quoted_differences(alpha):
    # (3.15) against autodiff: 49 % at e = 0.02, 36 % at 0.1, 2.9 % at 0.3 (W = 0.1, A = 0.6, M =
    # 0.6); measured 49.34 %, 35.54 %, 2.889 % (for every alpha); quoted values ±1 percentage point
    r = rel_diff_315(np.array([0.02, 0.1, 0.3, -0.02, -0.1, -0.3]), alpha)
    np.testing.assert_allclose(r, [0.49, 0.36, 0.029] * 2, rtol=0, atol=0.01)


@pytest.mark.parametrize("alpha", [1.0] + TAMED_ALPHAS)
@pytest.mark.parametrize("A_, M_", [(0.6, 0.6), (2.0, 3.0), (0.3, 0.1)])
def test_315_difference_law(alpha, A_, M_):
    # (3.15) drops (e/W)·sech²(e/W) from d(e·tanh(e/W))/de, so the relative difference is
    # u·sech²u / (tanh u + u·sech²u), u = |e|/W — independent of A, M and alpha. atol 1e-13: the
    # rounding of a difference of two gradients that agree to 1e-10 or better (large |e|)
    e = np.concatenate([-np.logspace(-2.5, 0.3, 15), np.logspace(-2.5, 0.3, 15)])
    u = np.abs(e) / W
    sech2 = 1 / np.cosh(u) ** 2
    law = u * sech2 / (np.tanh(u) + u * sech2)
    np.testing.assert_allclose(rel_diff_315(e, alpha, A_, M_), law, rtol=1e-9, atol=1e-13)


@pytest.mark.parametrize("alpha", [1.0] + TAMED_ALPHAS)
def test_315_agrees_only_beyond_10W(alpha):
    # for |e| >= 10 W the difference is at most 10·sech²(10)/tanh(10) = 8.2e-8 (measured
    # 8.24e-8 at |e| = 10 W, decreasing beyond); tolerance 1e-7 relative
    e = np.concatenate([-np.linspace(10 * W, 5.0, 50), np.linspace(10 * W, 5.0, 50)])
    r = rel_diff_315(e, alpha)
    assert r.max() <= 1e-7
    assert r.max() >= 5e-8  # ... and not much smaller: the bound is the real size at 10 W
    # inside 10 W it is not an agreement at all (above 1e-7, e.g. 2.9 % at 3 W)
    assert rel_diff_315(np.array([0.9 * 10 * W]), alpha)[0] > 1e-7


# ------------------------------------------------------------------------------------------------
# validation
# ------------------------------------------------------------------------------------------------
NAN = float("nan")


@pytest.mark.parametrize(
    "make, expected",
    [
        (lambda: Power(A=0.0, alpha=2.0), "A=0.0"),
        (lambda: Power(A=-1.0, alpha=2.0), "A=-1.0"),
        (lambda: Power(A=NAN, alpha=2.0), "A=nan"),
        (lambda: Power(A=math.inf, alpha=2.0), "A=inf"),
        (lambda: Power(A=1.0, alpha=-1.0), "alpha=-1.0"),
        (lambda: Power(A=1.0, alpha=0.0), "alpha=0.0"),
        (lambda: Power(A=1.0, alpha=NAN), "alpha=nan"),
        (lambda: Power(A=1.0, alpha=2.0, eps=-1e-6), "eps=-1e-06"),
        (lambda: Power(A=1.0, alpha=1.0, eps=0.0), "eps=0.0"),
        (lambda: Power(A=1.0, alpha=1.8, eps=0.0), "alpha=1.8"),
        (lambda: Tamed(A=0.0, alpha=2.0), "A=0.0"),
        (lambda: Tamed(A=NAN, alpha=2.0), "A=nan"),
        (lambda: Tamed(A=1.0, alpha=-1.0), "alpha=-1.0"),
        (lambda: Tamed(A=1.0, alpha=0.5), "alpha=0.5"),
        (lambda: Tamed(A=1.0, alpha=NAN), "alpha=nan"),
        (lambda: Tamed(A=1.0, alpha=2.0, W=0.0), "W=0.0"),
        (lambda: Tamed(A=1.0, alpha=2.0, W=NAN), "W=nan"),
        (lambda: Tamed(A=1.0, alpha=2.0, M=0.0), "M=0.0"),
        (lambda: Tamed(A=1.0, alpha=2.0, M=-0.6), "M=-0.6"),
        (lambda: soft_sign(1.0, 0.0), "W=0.0"),
    ],
)
def test_validation_names_field_and_value(make, expected):
    with pytest.raises(ValueError, match=expected.replace(".", r"\.").replace("+", r"\+")):
        make()


def test_allowed_edges():
    Power(A=1.0, alpha=2.0, eps=0.0)
    Power(A=1.0, alpha=0.5)  # alpha < 1 is allowed (thesis mentions it)
    Tamed(A=1.0, alpha=1.0)
    Power(A=np.array([0.5, 1.0]), alpha=2.0)  # array parameters are checked elementwise
    with pytest.raises(ValueError, match="A="):
        Power(A=np.array([0.5, 0.0]), alpha=2.0)


def test_soft_sign():
    e = np.linspace(-1, 1, 21)
    np.testing.assert_allclose(np.asarray(soft_sign(e, W)), np.tanh(e / W), rtol=1e-15)


# ------------------------------------------------------------------------------------------------
# JAX behaviour
# ------------------------------------------------------------------------------------------------
TERMS = [
    Power(A=A, alpha=1.0),
    Power(A=A, alpha=6.1, eps=0.0),
    Tamed(A=A, alpha=6.0),
    Tamed(A=A, alpha=1.8, soft_sign_derivative=True),
]


@pytest.mark.parametrize("term", TERMS, ids=lambda t: repr(t).replace("\n", ""))
def test_jit_and_vmap(term):
    e = jnp.array([[0.0, 0.2, -0.7], [1.3, -0.01, 0.0]])
    eager = np.asarray(term(e))
    np.testing.assert_allclose(np.asarray(jax.jit(term)(e)), eager, rtol=1e-14)
    # the module as a traced argument (its float fields become traced leaves)
    np.testing.assert_allclose(np.asarray(jax.jit(lambda t, x: t(x))(term, e)), eager, rtol=1e-14)
    np.testing.assert_allclose(np.asarray(jax.vmap(term)(e)), eager, rtol=1e-14)
    g = jax.jit(jax.vmap(jax.grad(lambda x: jnp.sum(term(x)))))(e)
    np.testing.assert_allclose(
        np.asarray(g), np.asarray(jax.grad(lambda x: jnp.sum(term(x)))(e)), rtol=1e-14
    )
    H = jax.jit(jax.hessian(lambda x: jnp.sum(term(x))))(e[0])
    assert_all_finite(H)


def test_closed_over_terms_match():
    # Python-float parameters closed over by jit (Power then takes its static eps > 0 branch):
    # same values, gradients and Hessians as the traced-parameter path, finite at e = 0
    e = jnp.array([0.0, 0.3, 0.0, -0.2])
    # (only Power branches on Python types; the Tamed pair checks constant folding of custom_jvp)
    terms = [Power(A=A, alpha=a) for a in (1.0, 1.01, 1.8, 2.0, 8.0)]
    terms += [
        Power(A=A, alpha=6.1, eps=0.0),
        Tamed(A=A, alpha=1.0, soft_sign_derivative=True),
        Tamed(A=A, alpha=1.8),
    ]
    for term in terms:
        f = lambda x: jnp.sum(term(x))  # noqa: E731
        v, g, H = jax.jit(lambda x: (term(x), jax.grad(f)(x), jax.hessian(f)(x)))(e)
        assert_all_finite(v, g, H)
        g_t, H_t = grad_hess(term, e)
        np.testing.assert_allclose(
            np.asarray(v), np.asarray(jax.jit(lambda t, x: t(x))(term, e)), rtol=1e-14, atol=0
        )
        np.testing.assert_allclose(np.asarray(g), g_t, rtol=1e-13, atol=0)
        # away from e = 0 the smoothed |e| (alpha = 1) has a curvature ε²/(A (e² + ε²)^{3/2})
        # ≈ 2e-11 that is the difference of terms of size 1/(A|e|) <= 8.3: its round-off is
        # ≈ 8.3 × 2.2e-16 absolute, and the two paths may round differently (XLA's code
        # generator decides; both are 2e-5 relative from the exact value here)
        np.testing.assert_allclose(
            np.asarray(H), H_t, rtol=1e-13, atol=8.3 * 4 * np.finfo(float).eps
        )


@pytest.mark.parametrize("cls", [Power, Tamed])
def test_vmap_over_parameters_compiles_once(cls):
    traces = []

    @jax.jit
    def cost(A_, e):
        traces.append(None)
        return jnp.sum(cls(A=A_, alpha=2.0)(e))  # built from a tracer: checks are skipped

    e = jnp.array([0.0, 0.3, -0.5])
    As = jnp.array([0.3, 0.6, 1.2])
    batched = jax.vmap(cost, in_axes=(0, None))(As, e)
    want = [float(jnp.sum(cls(A=float(a), alpha=2.0)(e))) for a in As]
    np.testing.assert_allclose(np.asarray(batched), want, rtol=1e-13)
    n = len(traces)
    cost(jnp.asarray(0.6), e)
    cost(jnp.asarray(0.9), e)  # a new value of the same shape: no retrace
    assert len(traces) == n + 1
