"""Tests for banach.kinematics.lie (thesis (4.7), (4.13)–(4.16)).

References: scipy.spatial.transform.Rotation, scipy.linalg.expm, numpy.linalg.inv, autodiff,
mpmath; laws (orthogonality, det = 1, one-parameter group) on random samples.
"""

import jax
import jax.numpy as jnp
import mpmath
import numpy as np
import pytest
import scipy.linalg
from scipy.spatial.transform import Rotation

import banach  # noqa: F401  (float64)
from banach.kinematics import lie

# One compiled executable per function (single samples, looped over in Python): eager JAX would
# compile every primitive separately, and each batch size would be a new executable.
hat_j = jax.jit(lie.hat)
vee_j = jax.jit(lie.vee)
rodrigues_j = jax.jit(lie.rodrigues)
so3_exp_j = jax.jit(lie.so3_exp)
so3_log_j = jax.jit(lie.so3_log)
angle_j = jax.jit(lie.rotation_angle)
geodesic_j = jax.jit(lie.geodesic_angle)
xyz_j = jax.jit(lie.rotation_xyz)


@jax.jit
def log_derivatives(R, dR):
    """(jvp of so3_log along dR, jacfwd of so3_log, grad of rotation_angle) at R."""
    return (
        jax.jvp(lie.so3_log, (R,), (dR,))[1],
        jax.jacfwd(lie.so3_log)(R),
        jax.grad(lie.rotation_angle)(R),
    )


@jax.jit
def se3_parts(e, r, q):
    """H, H⁻¹, dH/dq, its autodiff, the tangent, for a revolute and a prismatic joint."""
    out = {}
    for kind in lie.JOINT_TYPES:
        H = lie.homogeneous(e, r, q, kind)
        out[kind] = dict(
            H=H,
            H_inv=lie.homogeneous_inverse(H),
            dH=lie.homogeneous_derivative(e, r, q, kind),
            dH_ad=jax.jacfwd(lambda t, kind=kind: lie.homogeneous(e, r, t, kind))(q),
            T=lie.joint_tangent(e, r, q, kind),
            H0=lie.homogeneous(e, r, 0.0 * q, kind),
        )
    return out


transport_j = jax.jit(lie.transport_tangent)


def each(fn, *arrays):
    """fn applied to each row of the arrays, stacked (NumPy)."""
    return np.stack([np.asarray(fn(*row)) for row in zip(*arrays)])


def random_axes(rng, n):
    a = rng.standard_normal((n, 3))
    return a / np.linalg.norm(a, axis=1, keepdims=True)


@pytest.fixture
def rng():
    return np.random.default_rng(20240505)


# ------------------------------------------------------------------------------------------
# so(3), Rodrigues (4.13)
# ------------------------------------------------------------------------------------------


def test_hat_vee_cross_product(rng):
    w, x = rng.standard_normal((2, 3))
    W = np.asarray(hat_j(w))
    np.testing.assert_allclose(W @ x, np.cross(w, x), rtol=0, atol=1e-15)
    np.testing.assert_allclose(W, -W.T, rtol=0, atol=0)
    np.testing.assert_allclose(vee_j(W), w, rtol=0, atol=0)
    # the thesis's generator: G = e1·E1 + e2·E2 + e3·E3
    E1 = np.array([[0, 0, 0], [0, 0, -1], [0, 1, 0]])
    E2 = np.array([[0, 0, 1], [0, 0, 0], [-1, 0, 0]])
    E3 = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 0]])
    np.testing.assert_array_equal(W, w[0] * E1 + w[1] * E2 + w[2] * E3)


def test_rodrigues_matches_scipy_and_expm(rng):
    e = random_axes(rng, 200)
    th = rng.uniform(-2 * np.pi, 2 * np.pi, 200)
    O = each(rodrigues_j, e, th)
    ref = Rotation.from_rotvec(e * th[:, None]).as_matrix()
    np.testing.assert_allclose(O, ref, rtol=0, atol=5e-15)
    for k in range(0, 200, 20):
        expm = scipy.linalg.expm(th[k] * np.asarray(hat_j(e[k])))
        np.testing.assert_allclose(O[k], expm, rtol=0, atol=2e-14)


def test_rodrigues_group_laws(rng):
    e = random_axes(rng, 500)
    t1, t2 = rng.uniform(-10, 10, (2, 500))
    O1 = each(rodrigues_j, e, t1)
    O2 = each(rodrigues_j, e, t2)
    O12 = each(rodrigues_j, e, t1 + t2)
    eye = np.broadcast_to(np.eye(3), O1.shape)
    np.testing.assert_allclose(np.einsum("kji,kjl->kil", O1, O1), eye, rtol=0, atol=4e-15)
    np.testing.assert_allclose(np.linalg.det(O1), 1.0, rtol=0, atol=4e-15)
    np.testing.assert_allclose(O1 @ O2, O12, rtol=0, atol=2e-14)  # one-parameter group
    np.testing.assert_allclose(np.einsum("kij,kj->ki", O1, e), e, rtol=0, atol=4e-15)  # axis fixed
    Om = each(rodrigues_j, e, -t1)
    np.testing.assert_allclose(Om, np.transpose(O1, (0, 2, 1)), rtol=0, atol=4e-15)


def test_rotation_xyz_is_fixed_axis_product(rng):
    phi = rng.uniform(-0.5, 0.5, 3)
    ref = Rotation.from_euler("XYZ", phi).as_matrix()  # intrinsic XYZ = Rx(φ1)Ry(φ2)Rz(φ3)
    np.testing.assert_allclose(xyz_j(phi), ref, rtol=0, atol=1e-15)


# ------------------------------------------------------------------------------------------
# SO(3) exp / log, rotation angle
# ------------------------------------------------------------------------------------------


def test_so3_exp_matches_scipy(rng):
    w = rng.standard_normal((100, 3)) * rng.uniform(0, 3, (100, 1))
    w[:5] *= 1e-8  # the series branch
    np.testing.assert_allclose(
        each(so3_exp_j, w), Rotation.from_rotvec(w).as_matrix(), rtol=0, atol=5e-15
    )
    np.testing.assert_allclose(so3_exp_j(np.zeros(3)), np.eye(3), rtol=0, atol=0)


@pytest.mark.parametrize("scale", ["tiny", "small", "generic", "near_pi"])
def test_so3_log_round_trip(rng, scale):
    axes = random_axes(rng, 200)
    th = {
        "tiny": 10.0 ** rng.uniform(-14, -5, 200),
        "small": rng.uniform(1e-5, 1e-2, 200),
        "generic": rng.uniform(1e-2, np.pi - 1e-2, 200),
        "near_pi": np.pi - 10.0 ** rng.uniform(-12, -2, 200),
    }[scale]
    w = axes * th[:, None]
    R = Rotation.from_rotvec(w).as_matrix()
    w_back = each(so3_log_j, R)
    # absolute precision ~1e-15 everywhere, relative precision for tiny angles
    err = np.linalg.norm(w_back - w, axis=1)
    assert np.all(err <= 2e-15 + 1e-13 * th), err.max()
    np.testing.assert_allclose(each(so3_exp_j, w_back), R, rtol=0, atol=5e-15)
    ref = Rotation.from_matrix(R).as_rotvec()
    if scale != "near_pi":  # scipy is ambiguous in sign very close to π
        np.testing.assert_allclose(w_back, ref, rtol=0, atol=1e-13)


def test_so3_log_at_pi_and_identity():
    for axis in np.eye(3).tolist() + [[1 / np.sqrt(3)] * 3]:
        R = Rotation.from_rotvec(np.pi * np.asarray(axis)).as_matrix()
        w = np.asarray(so3_log_j(R))
        assert np.linalg.norm(w) == pytest.approx(np.pi, abs=1e-15)
        np.testing.assert_allclose(so3_exp_j(w), R, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(so3_log_j(np.eye(3)), np.zeros(3))


def test_so3_log_gradients_finite_and_exact_at_identity(rng):
    # d/dt log(exp(t·hat(u))) at t = 0 is u, and no NaN at the identity or at π.
    u = rng.standard_normal(3)
    tangent, _, _ = log_derivatives(jnp.eye(3), hat_j(u))
    np.testing.assert_allclose(tangent, u, rtol=0, atol=1e-15)
    for R in (np.eye(3), Rotation.from_rotvec([np.pi, 0, 0]).as_matrix()):
        _, J, g = log_derivatives(jnp.asarray(R), hat_j(u))
        assert np.all(np.isfinite(J)) and np.all(np.isfinite(g))


def test_geodesic_angle_accuracy_near_zero_and_pi(rng):
    thetas = np.array([1e-12, 1e-9, 1e-6, 1e-3, 0.5, 2.0, np.pi - 1e-3, np.pi - 1e-6, np.pi - 1e-9])
    axes = random_axes(rng, thetas.size)
    Rt = Rotation.from_rotvec(axes * thetas[:, None]).as_matrix()
    # against the identity: relative precision near 0, round-off near π
    got = each(geodesic_j, np.broadcast_to(np.eye(3), Rt.shape), Rt)
    assert np.all(np.abs(got - thetas) <= 1e-15 + 1e-13 * thetas), np.abs(got - thetas)
    # between two generic rotations the product R_aᵀR_b is rounded at 1e-16 absolute, so the
    # angle is defined to ~1e-16 absolute, at both ends
    Ra = Rotation.random(thetas.size, random_state=7).as_matrix()
    Rb = np.einsum("kij,kjl->kil", Ra, Rt)
    got = each(geodesic_j, Ra, Rb)
    assert np.all(np.abs(got - thetas) <= 2e-15), np.abs(got - thetas)
    # the textbook acos form loses the small angles entirely and half the digits near π
    c = (np.einsum("kji,kji->k", Ra, Rb) - 1) / 2
    naive = np.arccos(np.clip(c, -1, 1))
    assert abs(naive[1] - thetas[1]) > 0.1 * thetas[1]
    assert abs(naive[-1] - thetas[-1]) > 1e-12


def test_rotation_angle_against_mpmath():
    # A rotation about X3 by θ ≈ 4.5e-7 built from cos θ; its angle in 50 digits.
    mpmath.mp.dps = 50
    c = 0.9999999999999
    s = float(mpmath.sqrt(1 - mpmath.mpf(c) ** 2))
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    ref = float(mpmath.atan2(mpmath.mpf(s), mpmath.mpf(c)))
    assert float(angle_j(R)) == pytest.approx(ref, rel=1e-14)


# ------------------------------------------------------------------------------------------
# SE(3): homogeneous matrices and tangents (4.7), (4.14)–(4.16)
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("joint_type", ["revolute", "prismatic"])
def test_homogeneous_inverse_derivative_tangent(rng, joint_type):
    e = random_axes(rng, 1)[0]
    r = rng.standard_normal(3)
    parts = {k: np.asarray(v) for k, v in se3_parts(e, r, 0.7)[joint_type].items()}
    H = parts["H"]
    np.testing.assert_allclose(H[3], [0, 0, 0, 1], rtol=0, atol=0)
    np.testing.assert_allclose(parts["H_inv"], np.linalg.inv(H), rtol=0, atol=1e-14)
    dH = parts["dH"]
    np.testing.assert_allclose(dH, parts["dH_ad"], rtol=0, atol=1e-15)
    T = parts["T"]
    np.testing.assert_allclose(T, dH @ np.linalg.inv(H), rtol=0, atol=1e-14)
    Om, v = lie.tangent_blocks(T)
    if joint_type == "revolute":
        np.testing.assert_allclose(Om, hat_j(e), rtol=0, atol=0)  # Ω = dO/dq·O⁻¹ = G(e)
        np.testing.assert_allclose(v, -np.asarray(hat_j(e)) @ r, rtol=0, atol=1e-15)
        np.testing.assert_allclose(parts["H0"][:3, :3], np.eye(3), atol=0)
        np.testing.assert_allclose(H[:3, 3], r, atol=0)
    else:
        np.testing.assert_allclose(Om, 0, atol=0)
        np.testing.assert_allclose(v, e, atol=0)
        np.testing.assert_allclose(H[:3, 3], r + 0.7 * e, rtol=0, atol=1e-15)


def test_transport_tangent_stays_in_se3(rng):
    e = random_axes(rng, 3)
    r = rng.standard_normal((3, 3))
    P = np.asarray(se3_parts(e[0], r[0], 0.3)["revolute"]["H"]) @ np.asarray(
        se3_parts(e[1], r[1], -1.1)["prismatic"]["H"]
    )
    T0 = np.asarray(se3_parts(e[2], r[2], 0.2)["revolute"]["T"])
    T = np.asarray(transport_j(P, T0))
    np.testing.assert_allclose(T, P @ T0 @ np.linalg.inv(P), rtol=0, atol=1e-14)
    np.testing.assert_allclose(T[:3, :3], -T[:3, :3].T, rtol=0, atol=1e-15)
    np.testing.assert_allclose(T[3], 0, atol=0)


def test_bad_joint_type():
    with pytest.raises(ValueError, match="joint_type must be one of"):
        lie.homogeneous([0, 0, 1], [0, 0, 0], 0.0, "spherical")


def test_rotation_angle_of_a_plane_rotation_in_k_dimensions():
    """The one angle implementation also measures the adaptive solver's 𝒩 ∈ O(n + 1): a rotation
    by ξ in one plane of ℝ⁹, built by expm of ξ·(e_a e_bᵀ − e_b e_aᵀ) (independent), has angle |ξ|,
    from 1e-9 to π − 1e-6; and for 3×3 rotations the general formula equals the geodesic angle."""
    import scipy.linalg

    rng = np.random.default_rng(11)
    Q, _ = np.linalg.qr(rng.standard_normal((9, 9)))
    G = np.outer(Q[:, 0], Q[:, 1]) - np.outer(Q[:, 1], Q[:, 0])
    for xi in (1e-9, 1e-4, 0.3, 2.0, np.pi - 1e-6):
        N = scipy.linalg.expm(xi * G)
        assert float(angle_j(N)) == pytest.approx(xi, rel=1e-12, abs=1e-15)
    R = Rotation.random(5, random_state=4).as_matrix()
    for k in range(4):
        ref = np.arccos(np.clip((np.trace(R[k].T @ R[k + 1]) - 1) / 2, -1, 1))
        assert float(geodesic_j(R[k], R[k + 1])) == pytest.approx(ref, abs=1e-10)
