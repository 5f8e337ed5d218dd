"""Tests for banach.fpt (thesis (2.12), (3.11), (3.12), (4.4)–(4.5), Table 2.3): φ maps, Dineva/Jᵀ/σ
iterations, RFPT, abstract rotations.

Every numerical check has an independent reference (closed forms, finite differences, NumPy
loops, mpmath, jax.scipy.linalg.expm) and an explicit tolerance; rates are tested against the
predicted spectral radius / contraction factor.
"""

import math

import jax
import jax.numpy as jnp
import mpmath
import numpy as np
import pytest

import banach  # noqa: F401  (enables float64)
from banach import fpt
from banach.fpt import (
    RFPT,
    RFPTMIMO,
    Dineva,
    PhiAtanh,
    PhiLinear,
    abstract_rotation,
    apply_abstract_rotation,
    augment,
    dineva_jt_step,
    dineva_step,
    phi_atanh,
    phi_custom,
    phi_linear,
    rfpt_contraction_factor,
    rotate,
    rotation_matrix,
    sigma_iterate,
    sigma_rule,
    spectral_radius,
)


# Jitted once per shape and phi type: eager JAX compiles every primitive separately, which
# would dominate the run time of this file.
step_jit = jax.jit(dineva_step)
jacfwd_h = jax.jit(jax.jacfwd(dineva_step, argnums=1))
jacrev_h = jax.jit(jax.jacrev(dineva_step, argnums=1))
rotation_jit = jax.jit(abstract_rotation)
matrix_jit = jax.jit(rotation_matrix)
rotate_jit = jax.jit(rotate)
apply_jit = jax.jit(apply_abstract_rotation)
augment_jit = jax.jit(augment)


def random_spd(rng, eigenvalues):
    Q, _ = np.linalg.qr(rng.standard_normal((len(eigenvalues), len(eigenvalues))))
    return Q @ np.diag(eigenvalues) @ Q.T


# ------------------------------------------------------------------------------------------
# φ maps
# ------------------------------------------------------------------------------------------


def test_phi_fixed_points():
    assert phi_linear.xi_star == pytest.approx(0.6, abs=1e-15)
    assert phi_linear.slope == 0.5
    assert isinstance(phi_atanh.xi_star, float) and isinstance(phi_atanh.slope, float)
    # independent reference: mpmath root of atanh(tanh(x + 0.3)/2) - x, and its derivative
    g = lambda x: mpmath.atanh(mpmath.tanh(x + mpmath.mpf("0.3")) / 2)  # noqa: E731
    with mpmath.workdps(40):
        xs = mpmath.findroot(lambda x: g(x) - x, 0.26)
        slope, d2, d3 = (mpmath.diff(g, xs, k) for k in (1, 2, 3))
    assert phi_atanh.xi_star == pytest.approx(float(xs), abs=1e-14)
    assert phi_atanh.xi_star == pytest.approx(0.259456367, abs=1e-9)
    assert phi_atanh.slope == pytest.approx(float(slope), abs=1e-13)
    assert phi_atanh.slope == pytest.approx(0.396737, abs=1e-6)
    np.testing.assert_allclose(phi_atanh.series, [float(d2) / 2, float(d3) / 6], rtol=1e-12)
    assert phi_linear.series == (0.0, 0.0)
    assert float(phi_atanh(phi_atanh.xi_star)) == pytest.approx(phi_atanh.xi_star, abs=1e-15)
    # elementwise on arrays
    xi = jnp.linspace(-1, 1, 5)
    np.testing.assert_allclose(phi_linear(xi), 0.5 * xi + 0.3, rtol=0, atol=1e-15)


def test_phi_custom_finds_fixed_points():
    lin = phi_custom(lambda x: 0.5 * x + 0.3)
    assert lin.xi_star == pytest.approx(0.6, abs=1e-14)
    assert lin.slope == pytest.approx(0.5, abs=1e-15)
    at = phi_custom(lambda x: jnp.arctanh(jnp.tanh(x + 0.3) / 2))
    assert at.xi_star == pytest.approx(phi_atanh.xi_star, abs=1e-14)
    assert at.slope == pytest.approx(phi_atanh.slope, abs=1e-14)
    # negative slope, iteration oscillates but converges: Dottie number
    cos = phi_custom(jnp.cos)
    assert cos.xi_star == pytest.approx(0.7390851332151607, abs=1e-13)
    assert cos.slope == pytest.approx(-math.sin(0.7390851332151607), abs=1e-12)
    # elementwise, and usable (a static callable inside a pytree) in a jitted Dineva step
    np.testing.assert_allclose(cos(jnp.zeros(3)), np.ones(3), atol=0)
    h = jnp.array([0.3, -0.4])
    literal = (math.cos(-0.5 * 0.5 + cos.xi_star) - cos.xi_star) * np.asarray(h) / 0.5
    np.testing.assert_allclose(step_jit(jnp.zeros(2), h, -0.5, cos), literal, rtol=1e-13)
    J0 = jacfwd_h(jnp.zeros(2), jnp.zeros(2), -0.5, cos)
    np.testing.assert_allclose(J0, -0.5 * cos.slope * np.eye(2), rtol=0, atol=1e-15)


def test_phi_atanh_other_D():
    # D = 0: atanh(tanh(x)/2) = x/2 - x^3/8 + O(x^5), fixed point 0 (Taylor series by hand)
    phi = PhiAtanh(D=0.0)
    assert phi.xi_star == pytest.approx(0.0, abs=1e-15)
    assert phi.slope == pytest.approx(0.5, abs=1e-15)
    np.testing.assert_allclose(phi.series, [0.0, -1 / 8], rtol=0, atol=1e-14)


def test_phi_custom_bracket_fallback():
    # the iteration from 0 runs off to -inf (2x - 1 branch); the root finder must find the
    # attractive point 3 and skip the sign change across the jump at 0.5
    phi = phi_custom(lambda x: jnp.where(x >= 0.5, 3 + 0.9 * (x - 3), 2 * x - 1))
    assert phi.xi_star == pytest.approx(3.0, abs=1e-12)
    assert phi.slope == pytest.approx(0.9, abs=1e-15)
    assert phi.series == (0.0, 0.0)


@pytest.mark.parametrize(
    "fn, slope_text",
    [(lambda x: 2 * x + 1, "2.0"), (lambda x: -1.5 * x + 1, "-1.5")],
)
def test_phi_custom_rejects_non_attractive(fn, slope_text):
    with pytest.raises(ValueError, match=slope_text):
        phi_custom(fn)


def test_phi_linear_rejects_non_attractive():
    with pytest.raises(ValueError, match="1.5"):
        PhiLinear(slope_=1.5)


# ------------------------------------------------------------------------------------------
# Dineva's step (2.12)
# ------------------------------------------------------------------------------------------


def mp_phi(phi):
    """mpmath versions of the shipped φ maps (independent references)."""
    if phi is phi_linear:
        return lambda x: x / 2 + mpmath.mpf("0.3")
    return lambda x: mpmath.atanh(mpmath.tanh(x + mpmath.mpf("0.3")) / 2)


@pytest.mark.parametrize("phi", [phi_linear, phi_atanh], ids=["linear", "atanh"])
def test_dineva_zero_error_is_smooth_fixed_point(phi):
    q = jnp.array([0.3, -1.2, 2.0])
    h0 = jnp.zeros(3)
    for A in (-0.5, 2.0):
        np.testing.assert_array_equal(step_jit(q, h0, A, phi), q)
        expected = A * phi.slope * np.eye(3)
        for jac in (jacfwd_h, jacrev_h):
            J = jac(q, h0, A, phi)
            assert np.all(np.isfinite(J))
            np.testing.assert_allclose(J, expected, rtol=0, atol=1e-15)
    if phi is phi_linear:
        np.testing.assert_allclose(jacfwd_h(q, h0, -0.5, phi), -0.25 * np.eye(3), atol=0)


def mp_dineva_step(phi, A, h):
    """(2.12) at q = 0, literally, in 50-digit arithmetic (h a list of mpf)."""
    g = mp_phi(phi)
    xs = mpmath.findroot(lambda x: g(x) - x, 0.3)
    r = mpmath.sqrt(sum(x * x for x in h))
    return [(g(A * r + xs) - xs) * x / r for x in h]


@pytest.mark.parametrize("phi", [phi_linear, phi_atanh], ids=["linear", "atanh"])
def test_dineva_jacobian_and_value_vs_references(phi):
    """Value and Jacobian at nonzero h against (2.12) in mpmath, the Jacobian by central finite
    differences there (50 digits, so neither truncation nor round-off matters)."""
    rng = np.random.default_rng(0)
    u = rng.standard_normal(3)
    q = np.zeros(3)
    A = -0.7
    for scale in (1e-6, 1e-3, 0.5):  # series branch, just past it, far
        h = scale * u
        with mpmath.workdps(50):
            hm = [mpmath.mpf(float(x)) for x in h]
            value_ref = np.array([float(x) for x in mp_dineva_step(phi, A, hm)])
            delta = mpmath.mpf(10) ** -20
            J_ref = np.zeros((3, 3))
            for k in range(3):
                hp = [x + (delta if i == k else 0) for i, x in enumerate(hm)]
                hn = [x - (delta if i == k else 0) for i, x in enumerate(hm)]
                fp, fn = mp_dineva_step(phi, A, hp), mp_dineva_step(phi, A, hn)
                J_ref[:, k] = [float((p_ - n_) / (2 * delta)) for p_, n_ in zip(fp, fn)]
        J_ad = jacfwd_h(q, jnp.asarray(h), A, phi)
        np.testing.assert_allclose(J_ad, J_ref, rtol=1e-10, atol=1e-12)
        # the float64 step loses ~eps*xi*/|A r phi'| to cancellation just above the series threshold
        np.testing.assert_allclose(step_jit(q, h, A, phi), value_ref, rtol=1e-11)


def test_dineva_series_branch_is_continuous():
    """ψ across the series threshold |A r| = 1e-4 agrees with an mpmath reference."""
    psi_jit = jax.jit(fpt._psi)
    A = -0.5
    g = lambda x: mpmath.atanh(mpmath.tanh(x + mpmath.mpf("0.3")) / 2)  # noqa: E731
    for r in (0.99e-4 / 0.5, 1.01e-4 / 0.5, 1e-12, 1e-7):
        with mpmath.workdps(50):
            xs = mpmath.findroot(lambda x: g(x) - x, 0.26)
            psi_ref = (g(A * mpmath.mpf(r) + xs) - xs) / mpmath.mpf(r)
        psi = float(psi_jit(jnp.asarray(r), A, phi_atanh))
        assert psi == pytest.approx(float(psi_ref), rel=1e-11)


def test_dineva_atanh_step_is_bounded():
    rng = np.random.default_rng(1)
    e = rng.standard_normal(4)
    e /= np.linalg.norm(e)
    lo, hi = -math.atanh(0.5) - phi_atanh.xi_star, math.atanh(0.5) - phi_atanh.xi_star
    assert lo == pytest.approx(-0.8087, abs=1e-4) and hi == pytest.approx(0.2899, abs=1e-4)
    for A, bound in ((-3.0, lo), (3.0, hi)):
        for r in (1.0, 10.0, 1e3, 1e8):
            step = np.asarray(step_jit(jnp.zeros(4), r * e, A, phi_atanh))
            assert np.linalg.norm(step) < abs(bound) + 1e-15
        np.testing.assert_allclose(step, bound * e, atol=1e-12)  # saturated at r = 1e8


def test_dineva_vmap_over_A_and_errors():
    hs = jnp.array([[0.0, 0.0], [1.0, -2.0], [1e-8, 3e-8]])
    As = jnp.array([-0.5, -1.0, 0.2])
    out = jax.jit(jax.vmap(dineva_step, in_axes=(None, 0, 0, None)))(jnp.ones(2), hs, As, phi_atanh)
    ref = np.stack([step_jit(jnp.ones(2), h, A, phi_atanh) for h, A in zip(hs, As)])
    np.testing.assert_allclose(out, ref, rtol=1e-15, atol=0)


def test_dineva_scalar():
    assert float(step_jit(1.0, 0.4, -0.5, phi_linear)) == pytest.approx(1.0 - 0.25 * 0.4, abs=1e-15)
    assert float(jacfwd_h(1.0, 0.0, -0.5, phi_linear)) == -0.25


# ------------------------------------------------------------------------------------------
# Convergence rate vs spectral radius (3.10)
# ------------------------------------------------------------------------------------------


def _measured_rate(response, q0, q_star, A, phi, n):
    x_des = response(q_star)
    step = jax.jit(lambda q: dineva_step(q, response(q) - x_des, A, phi))
    q, errs = q0, [np.linalg.norm(q0 - q_star)]
    for _ in range(n):
        q = step(q)
        errs.append(float(jnp.linalg.norm(q - q_star)))
    return np.array(errs)


@pytest.mark.parametrize("phi, n", [(phi_linear, 150), (phi_atanh, 300)], ids=["linear", "atanh"])
def test_contraction_rate_matches_spectral_radius(phi, n):
    rng = np.random.default_rng(2)
    M = random_spd(rng, [1.0, 4.0, 8.0])
    A = -0.05 / phi.slope  # A·φ' = -0.05: factors 0.95, 0.8, 0.6
    rho = float(spectral_radius(A, M, phi))
    ref = np.max(np.abs(np.linalg.eigvals(np.eye(3) + phi.slope * A * M)))
    assert rho == pytest.approx(ref, rel=1e-14)
    assert rho == pytest.approx(0.95, rel=1e-12)
    q_star = rng.standard_normal(3)
    M_j = jnp.asarray(M)
    errs = _measured_rate(lambda q: M_j @ q, q_star + rng.standard_normal(3), q_star, A, phi, n)
    ratio = errs[-1] / errs[-2]
    assert ratio == pytest.approx(rho, rel=1e-6)
    assert errs[-1] < 1e-2 * errs[0]


def test_divergence_when_spectral_radius_exceeds_one():
    rng = np.random.default_rng(3)
    M = random_spd(rng, [1.0, 4.0, 8.0])
    A = -0.6  # 1 - 0.3·8 = -1.4
    rho = float(spectral_radius(A, M))
    assert rho == pytest.approx(1.4, rel=1e-12)
    q_star = rng.standard_normal(3)
    M_j = jnp.asarray(M)
    q0 = q_star + 1e-3 * rng.standard_normal(3)
    errs = _measured_rate(lambda q: M_j @ q, q0, q_star, A, phi_linear, 60)
    assert errs[-1] > 1e3 * errs[0]
    assert errs[-1] / errs[-2] == pytest.approx(rho, rel=1e-6)


def test_spectral_radius_rejects_non_square():
    with pytest.raises(ValueError, match="J.T @ J"):
        spectral_radius(-0.1, np.ones((2, 3)))


# ------------------------------------------------------------------------------------------
# Jᵀ form (3.11)
# ------------------------------------------------------------------------------------------


def test_jt_form_on_redundant_linear_map():
    rng = np.random.default_rng(4)
    J = jnp.asarray(rng.standard_normal((2, 3)))
    x_des = jnp.asarray(rng.standard_normal(2))
    q0 = jnp.asarray(rng.standard_normal(3))
    lam_max = float(np.max(np.linalg.eigvalsh(np.asarray(J.T @ J))))
    A = -1.0 / (phi_linear.slope * lam_max)  # the fastest stable choice for the largest mode
    # JᵀJ has a zero eigenvalue: spectral radius exactly 1 (stagnation, not divergence)
    assert float(spectral_radius(A, J.T @ J)) == pytest.approx(1.0, abs=1e-12)
    step = jax.jit(lambda q: dineva_jt_step(q, J @ q - x_des, J, A))
    q = q0
    for _ in range(400):
        q = step(q)
    assert float(jnp.linalg.norm(J @ q - x_des)) < 1e-12
    # gradient steps never leave q0 + row space of J: the min-change solution (NumPy pinv)
    q_ref = np.asarray(q0) + np.linalg.pinv(np.asarray(J)) @ np.asarray(x_des - J @ q0)
    np.testing.assert_allclose(q, q_ref, atol=1e-11)
    # residual contraction: the largest |1 + Aφ'λ| over the *nonzero* eigenvalues of JJᵀ
    lam = np.linalg.eigvalsh(np.asarray(J @ J.T))
    rate = np.max(np.abs(1 + A * 0.5 * lam))
    assert 0 < rate < 0.5
    r, rs = q0, []
    for _ in range(6):  # the lambda_max mode dies in one step (factor 0); then pure rate
        r = step(r)
        rs.append(float(jnp.linalg.norm(J @ r - x_des)))
    np.testing.assert_allclose(np.array(rs[2:]) / np.array(rs[1:-1]), rate, rtol=1e-6)


# ------------------------------------------------------------------------------------------
# σ switching (3.12)
# ------------------------------------------------------------------------------------------


def test_sigma_rule():
    assert float(sigma_rule(jnp.array([1.0, 2.0]), jnp.array([1.0, -0.4]))) == 1.0
    assert float(sigma_rule(jnp.array([1.0, 2.0]), jnp.array([-1.0, 0.4]))) == -1.0
    assert float(sigma_rule(jnp.zeros(2), jnp.zeros(2))) == 1.0  # >= 0
    assert float(sigma_rule(0.5, -0.1)) == -1.0


NP_PHI = {  # NumPy versions of the shipped φ maps, for the reference loops
    "linear": lambda x: x / 2 + 0.3,
    "atanh": lambda x: np.arctanh(np.tanh(x + 0.3) / 2),
}


def _sigma_reference(response, q0, target, A, phi_name, n):
    """Plain NumPy loop of (3.12) with the step-just-taken rule (response: a NumPy function)."""
    phi = NP_PHI[phi_name]
    xs = {"linear": phi_linear, "atanh": phi_atanh}[phi_name].xi_star
    q, sigma = np.asarray(q0, dtype=float), 1.0
    x = np.asarray(response(q))
    sigmas, res = [], [np.linalg.norm(x - target)]
    for _ in range(n):
        h = sigma * (x - target)
        r = np.linalg.norm(h)
        step = (phi(A * r + xs) - xs) * h / r if r > 0 else 0 * h
        q_new = q + step
        x_new = np.asarray(response(q_new))
        sigmas.append(sigma)
        sigma = 1.0 if np.dot(np.atleast_1d(q_new - q), np.atleast_1d(x_new - x)) >= 0 else -1.0
        q, x = q_new, x_new
        res.append(np.linalg.norm(x - target))
    return q, np.array(sigmas), np.array(res)


def test_sigma_flips_after_the_step_just_taken():
    # decreasing scalar response with A < 0 (chosen for an increasing one): the first step goes
    # the wrong way, so σ_2 must already be -1 (a one-step-late rule would give σ_2 = +1).
    response = lambda q: -q  # noqa: E731
    target = jnp.asarray(1.0)
    A = -0.5
    n = 100
    q, info = jax.jit(sigma_iterate, static_argnums=(0, 4))(response, 0.0, target, A, n)
    sig = np.asarray(info["sigma"])
    assert sig[0] == 1.0 and sig[1] == -1.0
    np.testing.assert_array_equal(sig[1:], -1.0)
    assert int(info["sigma_changes"]) == 1
    assert info["residual_norm"].shape == (n + 1,) and info["sigma"].shape == (n,)
    assert float(q) == pytest.approx(-1.0, abs=1e-9)  # x(q) = 1
    # after the wrong first step the error contracts by |1 + Aφ'·1| = 0.75
    res = np.asarray(info["residual_norm"])
    assert res[1] > res[0]
    np.testing.assert_allclose(res[3:40] / res[2:39], 0.75, rtol=1e-9)
    q_ref, sig_ref, res_ref = _sigma_reference(lambda q: -q, 0.0, 1.0, A, "linear", n)
    np.testing.assert_array_equal(sig, sig_ref)
    np.testing.assert_allclose(res, res_ref, rtol=1e-12, atol=1e-15)
    # the sign rule: A·φ' > 0 diverges for a decreasing and an increasing response alike
    for resp in (lambda q: -q, lambda q: q):
        _, info = sigma_iterate(resp, 0.0, target, -A, 30)
        assert float(info["residual_norm"][-1]) > 100 * float(info["residual_norm"][0])


def test_sigma_iterate_square_nonlinear_problem():
    rng = np.random.default_rng(5)
    M_np = random_spd(rng, [1.0, 2.0])
    M = jnp.asarray(M_np)

    def response(q):  # a decreasing response: -(M q + 0.1 sin q)
        return -(M @ q + 0.1 * jnp.sin(q))

    q_star = jnp.array([0.4, -0.3])
    target = response(q_star)
    q0 = jnp.array([0.0, 0.0])
    run = jax.jit(sigma_iterate, static_argnums=(0, 4, 5))
    # 100 steps at rate ~0.78 stop short of round-off, where sigma would flip on noise
    q, info = run(response, q0, target, -0.5, 100, phi_atanh)
    np.testing.assert_allclose(q, q_star, atol=1e-9)
    assert float(info["residual_norm"][-1]) < 1e-9
    q_ref, sig_ref, res_ref = _sigma_reference(
        lambda q: -(M_np @ q + 0.1 * np.sin(q)), q0, np.asarray(target), -0.5, "atanh", 100
    )
    np.testing.assert_array_equal(info["sigma"], sig_ref)
    assert int(info["sigma_changes"]) == int(np.sum(sig_ref[1:] != sig_ref[:-1])) >= 1
    np.testing.assert_allclose(q, q_ref, atol=1e-12)


def test_sigma_iterate_rejects_non_square():
    with pytest.raises(ValueError, match="square"):
        sigma_iterate(lambda q: q[:2], jnp.zeros(3), jnp.zeros(2), -0.5, 3)


# ------------------------------------------------------------------------------------------
# RFPT (thesis §2.3, Table 2.3)
# ------------------------------------------------------------------------------------------


def test_rfpt_fixed_points():
    rfpt = jax.jit(RFPT())
    r_def = jnp.array([0.123456789, -3.5, 42.0])
    r_des = jnp.array([1.0, 2.0, -7.0])
    np.testing.assert_array_equal(rfpt(r_def, r_des, r_des), r_def)  # useful fixed point, exact
    false = jnp.full(3, -RFPT().K_c)
    for r_real in (jnp.array([5.0, -1e3, 0.0]), r_des + 1.0):
        np.testing.assert_array_equal(rfpt(false, r_real, r_des), false)
    # the literal formula (Kósi's FPTControl.jl ``G_SISO``) at a generic point
    r_real = jnp.array([0.5, 2.5, -6.0])
    literal = (r_def + 1e4) * (1 - np.tanh(1.3e-4 * (r_real - r_des))) - 1e4
    np.testing.assert_allclose(rfpt(r_def, r_real, r_des), literal, rtol=0, atol=1e-11)


def test_rfpt_contraction_factor_thesis_values():
    factor = rfpt_contraction_factor
    assert factor(1e4, -1.0, 1.3e-4, 5 / 4, 0.0) == pytest.approx(-0.625, abs=1e-12)
    assert factor(1e4, -1.0, 1.3e-4, 5 / 6, 0.0) == pytest.approx(-1 / 12, abs=1e-12)
    # A_c K_c = 1.3 in all thesis settings, so they behave alike
    for A_c, K_c in ((1.3e-2, 1e2), (1.3e-3, 1e3)):
        assert factor(K_c, -1.0, A_c, 5 / 4, 0.0) == pytest.approx(-0.625, abs=1e-12)
    # the wrong sign of B_c is not contractive
    assert factor(1e4, 1.0, 1.3e-4, 5 / 4, 0.0) > 1


@pytest.mark.parametrize("k", [5 / 4, 5 / 6])
def test_rfpt_rate_matches_contraction_factor(k):
    rfpt = RFPT()
    c, r_des = 0.7, 3.0
    r_star = (r_des - c) / k
    factor = rfpt_contraction_factor(rfpt.K_c, rfpt.B_c, rfpt.A_c, k, r_star)
    step = jax.jit(lambda r: rfpt(r, k * r + c, r_des))
    r, errs = r_star + 1.0, [1.0]
    n = 20 if k > 1 else 8
    for _ in range(n):
        r = step(r)
        errs.append(abs(float(r) - r_star))
    assert errs[-1] < 1e-3
    assert errs[-1] / errs[-2] == pytest.approx(abs(factor), rel=1e-6 if k > 1 else 1e-3)
    assert k * float(r) + c == pytest.approx(r_des, abs=1e-3)


def test_rfpt_mimo_fixed_point_and_gradients():
    mimo = RFPTMIMO()
    r_def = jnp.array([0.3, -0.2])
    r_des = jnp.array([1.0, 2.0])
    np.testing.assert_array_equal(jax.jit(mimo)(r_def, r_des, r_des), r_def)
    g = jax.jit(jax.grad(lambda rd, rr: jnp.sum(mimo(rd, rr, r_des)), argnums=(0, 1)))(r_def, r_des)
    assert all(np.all(np.isfinite(x)) for x in g)
    np.testing.assert_array_equal(g[0], np.ones(2))


@pytest.mark.parametrize("sigmoid", ["tanh", "kosi"])
def test_rfpt_mimo_converges_on_linear_response(sigmoid):
    rng = np.random.default_rng(6)
    M = jnp.asarray(random_spd(rng, [0.5, 0.9]))
    c = jnp.array([0.2, -0.1])
    r_des = jnp.array([1.0, 0.5])
    mimo = RFPTMIMO(sigmoid=sigmoid)
    step = jax.jit(lambda r: mimo(r, M @ r + c, r_des))
    r, res = jnp.zeros(2), []
    for _ in range(60):
        r = step(r)
        res.append(float(jnp.linalg.norm(M @ r + c - r_des)))
    assert res[-1] < 1e-10
    # linearized rate (K_c >> |r|): spectral radius of I + B_c A_c K_c M, factors 0.35, -0.17
    gain = mimo.B_c * mimo.A_c * mimo.K_c
    rho = np.max(np.abs(np.linalg.eigvals(np.eye(2) + gain * np.asarray(M))))
    assert rho == pytest.approx(0.35, rel=1e-12)
    assert res[15] / res[14] == pytest.approx(rho, rel=1e-3)
    # wrong sign of B_c: no convergence
    wrong = RFPTMIMO(B_c=1.0, sigmoid=sigmoid)
    r = jnp.zeros(2)
    for _ in range(20):
        r = wrong(r, M @ r + c, r_des)
    assert float(jnp.linalg.norm(M @ r + c - r_des)) > 1.0


def test_rfpt_mimo_rejects_unknown_sigmoid():
    with pytest.raises(ValueError, match="sigmoid"):
        RFPTMIMO(sigmoid="logistic")


def test_dineva_deformation_control_form():
    dev = jax.jit(Dineva(A=-0.5))
    # plant r_real = 2 r_def: error factor 1 + A φ' 2 = 0.5
    r, errs = jnp.array([1.0]), []
    for _ in range(10):
        r = dev(r, 2 * r, jnp.array([4.0]))
        errs.append(abs(float(r[0]) - 2.0))
    np.testing.assert_allclose(np.array(errs[1:]) / np.array(errs[:-1]), 0.5, rtol=1e-9)
    assert Dineva(A=-0.5, phi=phi_atanh).phi is phi_atanh
    np.testing.assert_array_equal(dev(jnp.array([1.0]), jnp.array([4.0]), jnp.array([4.0])), [1.0])


# ------------------------------------------------------------------------------------------
# Abstract rotations (4.4)–(4.5)
# ------------------------------------------------------------------------------------------


def _random_pair(rng, n, b_norm, scale):
    """b with norm b_norm and a at distance `scale` from it."""
    b = rng.standard_normal(n)
    b *= b_norm / np.linalg.norm(b)
    u = rng.standard_normal(n)
    return b + scale * u / np.linalg.norm(u), b


def test_rotation_is_orthogonal_with_unit_determinant():
    rng = np.random.default_rng(7)
    for _ in range(5):
        a, b = rng.standard_normal(3), rng.standard_normal(3)
        R_a = 1.5 * max(np.linalg.norm(a), np.linalg.norm(b))
        e_a, e_b, xi = rotation_jit(a, b, R_a)
        assert float(jnp.vdot(e_a, e_b)) == pytest.approx(0.0, abs=1e-15)
        assert float(jnp.linalg.norm(e_a)) == pytest.approx(1.0, abs=1e-15)
        O = np.asarray(matrix_jit(e_a, e_b, xi))
        np.testing.assert_allclose(O.T @ O, np.eye(4), atol=1e-14)
        assert np.linalg.det(O) == pytest.approx(1.0, abs=1e-13)
        B, A = np.asarray(augment_jit(b, R_a)), np.asarray(augment_jit(a, R_a))
        np.testing.assert_allclose(O @ B, A, atol=1e-14 * R_a)


def _mp_reference(a, b, R_a):
    """A and ξ in 50-digit arithmetic from the (exactly representable) float inputs."""
    with mpmath.workdps(50):
        R = mpmath.mpf(R_a)
        am = [mpmath.mpf(float(x)) for x in a]
        bm = [mpmath.mpf(float(x)) for x in b]
        A = am + [mpmath.sqrt(R**2 - sum(x * x for x in am))]
        B = bm + [mpmath.sqrt(R**2 - sum(x * x for x in bm))]
        chord = mpmath.sqrt(sum((x - y) ** 2 for x, y in zip(A, B)))
        xi = 2 * mpmath.asin(chord / (2 * R))
        return np.array([float(x) for x in A]), float(xi)


@pytest.mark.parametrize(
    "b_norm, scale",
    [(50.0, 1.0), (50.0, 1e-3), (50.0, 1e-6), (50.0, 1e-9), (1.0, 1e-9), (1e-9, 1e-9)],
)
def test_rotation_maps_B_onto_A_at_every_scale(b_norm, scale):
    rng = np.random.default_rng(8)
    R_a = 100.0
    a, b = _random_pair(rng, 3, b_norm, scale)
    A_ref, xi_ref = _mp_reference(a, b, R_a)
    e_a, e_b, xi = rotation_jit(a, b, R_a)
    assert float(xi) == pytest.approx(xi_ref, rel=1e-12)
    B = augment_jit(b, R_a)
    top_tol = 1e-14 * max(np.linalg.norm(a), np.linalg.norm(b))
    for rotated in (rotate_jit(e_a, e_b, xi, B), matrix_jit(e_a, e_b, xi) @ B):
        np.testing.assert_allclose(rotated, A_ref, rtol=0, atol=1e-13 * R_a)
        np.testing.assert_allclose(rotated[:-1], a, rtol=0, atol=top_tol)
    # the lambda = 1 application to c = b gives a (projection of the same rotation)
    np.testing.assert_allclose(apply_jit(a, b, b, R_a, 1.0), a, rtol=0, atol=top_tol)


def test_closed_form_matches_expm():
    rng = np.random.default_rng(9)
    expm = jax.jit(jax.scipy.linalg.expm)
    for R_a in (1.2, 3.0, 100.0):
        a, b = _random_pair(rng, 3, 0.5 * R_a, 0.8 * R_a)
        e_a, e_b, xi = rotation_jit(a, b, R_a)
        G = jnp.outer(e_a, e_b) - jnp.outer(e_b, e_a)
        for angle in (xi, 0.37 * xi, -2.5):
            O_ref = expm(angle * G)
            np.testing.assert_allclose(matrix_jit(e_a, e_b, angle), O_ref, atol=1e-13)
            v = jnp.asarray(rng.standard_normal(4))
            np.testing.assert_allclose(rotate_jit(e_a, e_b, angle, v), O_ref @ v, atol=1e-13)


def test_rotation_group_law():
    rng = np.random.default_rng(10)
    a, b = _random_pair(rng, 3, 2.0, 1.0)
    e_a, e_b, xi = rotation_jit(a, b, 5.0)
    O = lambda t: np.asarray(matrix_jit(e_a, e_b, t))  # noqa: E731
    np.testing.assert_allclose(O(0.3 * xi) @ O(0.7 * xi), O(xi), atol=1e-14)
    np.testing.assert_allclose(O(-xi) @ O(xi), np.eye(4), atol=1e-14)


def test_parallel_vectors_give_identity_and_finite_gradients():
    a = jnp.array([0.3, -0.4, 0.5])
    R_a, c = 100.0, jnp.array([1.0, 2.0, -1.0])
    e_a, e_b, xi = rotation_jit(a, a, R_a)
    assert float(xi) == 0.0
    np.testing.assert_array_equal(matrix_jit(e_a, e_b, xi), np.eye(4))
    np.testing.assert_array_equal(apply_jit(a, a, c, R_a, 5e-4), c)

    @jax.jit
    def grads(a_, b_):
        g_apply = jax.grad(
            lambda x, y: jnp.sum(apply_abstract_rotation(x, y, c, R_a, 0.5)), argnums=(0, 1)
        )
        g_xi = jax.grad(lambda x, y: abstract_rotation(x, y, R_a)[2], argnums=(0, 1))
        return g_apply(a_, b_), g_xi(a_, b_)

    for x in (a, jnp.zeros(3)):  # a = b = 0 is the IK fixed point (zero steps)
        for g in jax.tree_util.tree_leaves(grads(x, x)):
            assert np.all(np.isfinite(g))


def test_apply_abstract_rotation_lambda():
    rng = np.random.default_rng(11)
    R_a = 10.0
    a, b = _random_pair(rng, 3, 3.0, 0.5)
    c = rng.standard_normal(3)
    np.testing.assert_array_equal(apply_jit(a, b, c, R_a, 0.0), c)
    np.testing.assert_allclose(apply_jit(a, b, b, R_a, 1.0), a, atol=1e-14 * R_a)
    e_a, e_b, xi = rotation_jit(a, b, R_a)
    B = augment_jit(b, R_a)
    half = rotate_jit(e_a, e_b, 0.5 * xi, B)
    # half the angle applied twice is the whole rotation
    np.testing.assert_allclose(rotate_jit(e_a, e_b, 0.5 * xi, half)[:-1], a, atol=1e-14 * R_a)
    np.testing.assert_allclose(apply_jit(a, b, b, R_a, 0.5), half[:-1], atol=1e-15 * R_a)
    # the augmented vector keeps norm R_a: only its projection shrinks or dilates
    assert float(jnp.linalg.norm(half)) == pytest.approx(R_a, rel=1e-15)


def test_radius_validation():
    with pytest.raises(ValueError, match="R_a must exceed"):
        augment(jnp.array([3.0, 4.0]), 5.0)
    with pytest.raises(ValueError, match=r"\|\|b\|\|"):
        abstract_rotation(jnp.array([1.0, 0.0]), jnp.array([30.0, 0.0]), 10.0)
    # inside jit there is no check and the result is NaN-free
    out = apply_jit(jnp.array([1.0, 0.0, 0.0]), jnp.array([30.0, 0.0, 0.0]), jnp.ones(3), 10.0, 0.5)
    assert np.all(np.isfinite(out))
