"""Tests for banach.kinematics.chain (thesis (4.7)–(4.16), Table 4.1).

References: a plain NumPy/scipy product of homogeneous matrices, autodiff (jax.jacfwd),
central finite differences, closed forms of the planar arm, scipy rotations.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import banach  # noqa: F401  (float64)
from banach.kinematics import (
    EIGHT_AXIS_ANGLES,
    EIGHT_AXIS_AXES,
    SerialChain,
    eight_axis_canonical,
    eight_axis_exact,
    eight_axis_shifts,
    perturb,
    perturbed,
    planar_2dof,
    planar_critical_distance,
    planar_jacobian,
    planar_position,
    pose_output,
    split_output,
)

N_SAMPLES = 16
FD_STEP = 1e-6


def _evaluate_one(chain, q):
    """Everything the tests compare, for one q (compiled once per chain structure)."""
    R, p = chain.forward(q)
    Om, v = chain.tangents(q)
    return dict(
        R=R,
        p=p,
        x=chain.output(q),
        J=chain.jacobian(q),
        J_ad=chain.jacobian_autodiff(q),
        Om=Om,
        v=v,
        J6=chain.jacobian6(q),
        x_f=chain.output_and_jacobian(q)[0],
        J_f=chain.output_and_jacobian(q)[1],
    )


evaluate = jax.jit(jax.vmap(_evaluate_one, in_axes=(None, 0)))


def _task_one(chain, q, R_t, p_t):
    e = chain.task6_error(q, R_t, p_t)
    de_dq = jax.jacfwd(chain.task6_error)(q, R_t, p_t)
    return e, de_dq, chain.pose_errors(q, R_t, p_t)


task_eval = jax.jit(jax.vmap(_task_one, in_axes=(None, 0, 0, 0)))


CANONICAL = eight_axis_canonical()
EXACT = eight_axis_exact()


def mixed_chain():
    """A 4-joint chain with a prismatic joint, a tool rotation and a base transform."""
    rng = np.random.default_rng(3)
    axes = rng.standard_normal((4, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return SerialChain(
        axes,
        rng.standard_normal((4, 3)),
        [0.3, -0.2, 0.5],
        ("revolute", "prismatic", "revolute", "revolute"),
        tool_rotation=Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix(),
        base_rotation=Rotation.from_rotvec([1.0, 0.4, -0.7]).as_matrix(),
        base_position=[0.1, 0.2, -0.3],
    )


MIXED = mixed_chain()
CHAINS = {"canonical": CANONICAL, "exact": EXACT, "mixed": MIXED}


def random_q(chain, seed):
    """N_SAMPLES joint vectors: row 0 is the home position q = 0, the rest uniform in ±π."""
    qs = np.random.default_rng(seed).uniform(-np.pi, np.pi, (N_SAMPLES, chain.n_joints))
    qs[0] = 0.0
    return qs


_RESULTS = {}


def results(name):
    """evaluate() on the chain's standard samples, computed once per test session."""
    if name not in _RESULTS:
        chain = CHAINS[name]
        qs = random_q(chain, 1)
        _RESULTS[name] = qs, {k: np.asarray(v) for k, v in evaluate(chain, qs).items()}
    return _RESULTS[name]


def fd_jacobian(chain, q, h=FD_STEP):
    """Central differences of the 12-row output at q, evaluated with the same executable as
    :func:`results` (the 2n shifted points padded to a batch of N_SAMPLES)."""
    n = chain.n_joints
    shifted = np.concatenate([q + h * np.eye(n), q - h * np.eye(n)])
    batch = np.zeros((N_SAMPLES, n))
    batch[: 2 * n] = shifted
    x = np.asarray(evaluate(chain, batch)["x"])[: 2 * n]
    return ((x[:n] - x[n:]) / (2 * h)).T


def reference_pose(chain, q):
    """Plain NumPy FK: B · Π H_i(q_i) · [[R̃, r̃], [0, 1]] with scipy rotations (4.7)."""
    P = np.eye(4)
    P[:3, :3] = np.asarray(chain.base_rotation)
    P[:3, 3] = np.asarray(chain.base_position)
    for i, kind in enumerate(chain.joint_types):
        H = np.eye(4)
        e, r = np.asarray(chain.axes[i]), np.asarray(chain.shifts[i])
        if kind == "revolute":
            H[:3, :3] = Rotation.from_rotvec(e * q[i]).as_matrix()
            H[:3, 3] = r
        else:
            H[:3, 3] = r + q[i] * e
        P = P @ H
    tool = np.eye(4)
    tool[:3, :3] = np.asarray(chain.tool_rotation)
    tool[:3, 3] = np.asarray(chain.tool_point)
    P = P @ tool
    return P[:3, :3], P[:3, 3]


def np_hat(w):
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


# ------------------------------------------------------------------------------------------
# Forward kinematics
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(CHAINS))
def test_forward_matches_numpy_reference(name):
    chain = CHAINS[name]
    qs, res = results(name)
    R, p, x = res["R"], res["p"], res["x"]
    for k in range(len(qs)):
        R_ref, p_ref = reference_pose(chain, qs[k])
        np.testing.assert_allclose(R[k], R_ref, rtol=0, atol=1e-13)
        np.testing.assert_allclose(p[k], p_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(R[k].T @ R[k], np.eye(3), rtol=0, atol=1e-14)
    np.testing.assert_array_equal(x[:, :9], R.reshape(-1, 9))  # row-major pose rows 1–9
    np.testing.assert_array_equal(x[:, 9:], p)  # location rows 10–12
    R0, p0 = split_output(x[1])
    np.testing.assert_array_equal(pose_output(R0, p0), x[1])


@pytest.mark.parametrize(
    "types",
    [
        ("revolute",),
        ("prismatic",),
        ("revolute", "prismatic"),
        ("prismatic",) + ("revolute",) * 4 + ("prismatic",),
        ("revolute",) * 9,
    ],
)
def test_forward_kinematics_on_other_structures(types):
    # one joint, a prismatic last joint (its q·ω enters p, not the last origin), a longer
    # chain: against the NumPy product (4.7) and, for the Jacobian, forward-mode autodiff
    n = len(types)
    rng = np.random.default_rng(n)
    axes = rng.standard_normal((n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    chain = SerialChain(
        axes,
        rng.standard_normal((n, 3)),
        rng.standard_normal(3),
        types,
        base_rotation=Rotation.from_rotvec([0.2, -0.4, 0.9]).as_matrix(),
        base_position=[0.3, -0.1, 0.2],
    )
    run = jax.jit(
        lambda q: (
            chain.forward(q),
            chain.joint_points(q),
            chain.jacobian(q),
            chain.jacobian_autodiff(q),
        )
    )
    for q in rng.uniform(-np.pi, np.pi, (4, n)):
        (R, p), pts, J, J_ad = run(jnp.asarray(q))
        R_ref, p_ref = reference_pose(chain, q)
        np.testing.assert_allclose(np.asarray(R), R_ref, rtol=0, atol=1e-13)
        np.testing.assert_allclose(np.asarray(p), p_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(pts[-1]), p_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(J), np.asarray(J_ad), rtol=0, atol=1e-12)


def test_eight_axis_home_position():
    # q = 0: every O = I, so r = Σ r^(i) + r̃ and the pose is I (4.7).
    for name, shifts, tool in (
        ("canonical", eight_axis_shifts(1.0, 1.5, 2.0), [2.5, 2.5, 2.5]),
        ("exact", eight_axis_shifts(1.2, 1.8, 2.2), [2.6, 2.4, 2.3]),
    ):
        _, res = results(name)
        np.testing.assert_allclose(res["R"][0], np.eye(3), atol=0)
        np.testing.assert_allclose(res["p"][0], shifts.sum(axis=1) + tool, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(
        eight_axis_shifts(1.0, 1.5, 2.0)[1], [0, 0, 0, 0, 0, 2.0, -1.5, 1.5]
    )  # the restored row of (4.9)


def test_canonical_q1_motion_keeps_height():
    # §4.2.1.1: moving q1 alone (axis ∥ X3) keeps X3 of the end point constant.
    qs = np.zeros((N_SAMPLES, 8)) + np.array([0, 0.3, -0.2, 0.5, 0.1, -0.4, 0.2, 0.6])
    qs[:, 0] = np.linspace(-np.pi, np.pi, N_SAMPLES)
    p = np.asarray(evaluate(CANONICAL, qs)["p"])  # same shapes: no new compilation
    np.testing.assert_allclose(p[:, 2], p[0, 2], rtol=0, atol=1e-13)


# ------------------------------------------------------------------------------------------
# Jacobians: tangents (4.14)–(4.16) vs autodiff vs finite differences
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(CHAINS))
def test_jacobian_analytic_autodiff_fd(name):
    chain = CHAINS[name]
    qs, res = results(name)
    J, J_ad = res["J"], res["J_ad"]
    scale = max(1.0, np.abs(J).max())
    assert J.shape == (N_SAMPLES, 12, chain.n_joints)
    np.testing.assert_allclose(J, J_ad, rtol=0, atol=1e-13 * scale)
    for k in range(1, 5):
        J_fd = fd_jacobian(chain, qs[k])
        np.testing.assert_allclose(J[k], J_fd, rtol=0, atol=1e-8 * scale)  # O(h²) + O(ε/h)


@pytest.mark.parametrize("name", list(CHAINS))
def test_output_and_jacobian_in_one_pass(name):
    # the same values as the two separate calls, hence as autodiff and central differences
    chain = CHAINS[name]
    qs, res = results(name)
    x_f, J_f = res["x_f"], res["J_f"]
    np.testing.assert_array_equal(x_f, res["x"])
    np.testing.assert_array_equal(J_f, res["J"])
    scale = max(1.0, np.abs(J_f).max())
    np.testing.assert_allclose(J_f, res["J_ad"], rtol=0, atol=1e-13 * scale)
    np.testing.assert_allclose(J_f[2], fd_jacobian(chain, qs[2]), rtol=0, atol=1e-8 * scale)


def test_ik_chain_kinematics_and_two_functions_agree():
    from banach.kinematics import ik

    kin = ik.ChainKinematics(CANONICAL)
    q = jnp.asarray(random_q(CANONICAL, 1)[0])
    x, J = kin.pose_and_jacobian(q)  # one joint-by-joint pass: the two calls, bit for bit
    np.testing.assert_array_equal(np.asarray(x), np.asarray(CANONICAL.output(q)))
    np.testing.assert_array_equal(np.asarray(J), np.asarray(CANONICAL.jacobian(q)))
    assert kin.sequential().prefix and not kin.prefix
    # a non-redundant chain (4 joints), so q is determined by the pose: the chain's kinematics
    # (on CPU, track evaluates its prefix-product form) and two lambdas around the chain's
    # methods agree to the tolerance (round-off only; on a redundant arm that round-off moves q
    # along the null space of J)
    chain = MIXED
    q0 = jnp.asarray(random_q(chain, 4)[1])
    xs = jax.vmap(chain.output)(q0[None] + jnp.linspace(0.0, 0.05, 20)[:, None])
    lm = ik.LevenbergMarquardt(tol=1e-12)
    qs, rep = lm.track(ik.ChainKinematics(chain), q0, xs, 30)
    qs2, rep2 = lm.track(
        ik.Functions(lambda q: chain.output(q), lambda q: chain.jacobian(q)), q0, xs, 30
    )
    assert float(jnp.max(rep.residual)) <= 1e-12 and float(jnp.max(rep2.residual)) <= 1e-12
    np.testing.assert_allclose(np.asarray(qs), np.asarray(qs2), rtol=0, atol=1e-10)


# The prefix-product forward kinematics that AbstractIKSolver.track evaluates on CPU
# (SerialChain._kinematics_prefix): the same pose, origins and Jacobian as the joint-by-joint
# product of _kinematics, up to the association of the 3×3 products

_PREFIX_STRUCTURES = [
    ("revolute",),
    ("prismatic",),
    ("revolute", "prismatic"),
    ("prismatic", "revolute", "revolute"),
    ("prismatic",) + ("revolute",) * 4 + ("prismatic",),
    ("revolute",) * 7,
    ("revolute",) * 9,
    # a prismatic joint last in the first group of 7, and first in the second
    ("revolute",) * 6 + ("prismatic",) + ("revolute",) * 2,
    ("revolute",) * 7 + ("prismatic", "revolute"),
]


def _prefix_chains():
    from banach.kinematics import panda

    out = dict(CHAINS, panda=panda())
    for types in _PREFIX_STRUCTURES:
        n = len(types)
        rng = np.random.default_rng(10 + n + 20 * types.count("prismatic"))
        axes = rng.standard_normal((n, 3))
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        out["-".join(t[0] for t in types)] = SerialChain(
            axes,
            rng.standard_normal((n, 3)),
            rng.standard_normal(3),
            types,
            tool_rotation=Rotation.from_rotvec([-0.3, 0.1, 0.6]).as_matrix(),
            base_rotation=Rotation.from_rotvec([0.2, -0.4, 0.9]).as_matrix(),
            base_position=[0.3, -0.1, 0.2],
        )
    return out


PREFIX_CHAINS = _prefix_chains()


def _prefix_one(chain, q):
    x0, J0 = chain.output_and_jacobian(q)
    x1, J1 = chain._output_and_jacobian_prefix(q)
    kin0, kin1 = chain._kinematics(q), chain._kinematics_prefix(q)
    J_ad = jax.jacfwd(lambda q: chain._output_and_jacobian_prefix(q)[0])(q)
    return x0, J0, x1, J1, kin0[2:], kin1[2:], J_ad


_prefix_eval = jax.jit(jax.vmap(_prefix_one, in_axes=(None, 0)))
_prefix_output = jax.jit(
    jax.vmap(lambda c, q: c._output_and_jacobian_prefix(q)[0], in_axes=(None, 0))
)


@pytest.mark.parametrize("name", list(PREFIX_CHAINS))
def test_prefix_product_kinematics_equals_the_joint_by_joint_product(name):
    chain = PREFIX_CHAINS[name]
    n = chain.n_joints
    qs = random_q(chain, 5)
    res = jax.tree_util.tree_map(np.asarray, _prefix_eval(chain, qs))
    x0, J0, x1, J1, (W0, O0), (W1, O1), J_ad = res
    scale = max(1.0, np.abs(x0).max())
    np.testing.assert_allclose(x1, x0, rtol=0, atol=2e-15 * 8 * scale)  # pose, ≈ round-off
    np.testing.assert_allclose(W1, W0, rtol=0, atol=1e-14)  # joint axes in the base frame
    np.testing.assert_allclose(O1, O0, rtol=0, atol=1e-14 * scale)  # origins
    scale_J = max(1.0, np.abs(J0).max())
    np.testing.assert_allclose(J1, J0, rtol=0, atol=1e-14 * scale_J)
    np.testing.assert_allclose(J1, J_ad, rtol=0, atol=1e-13 * scale_J)  # its own autodiff
    for k in (1, 2):  # and against the NumPy product (4.7) and central differences
        R_ref, p_ref = reference_pose(chain, qs[k])
        np.testing.assert_allclose(x1[k, :9], R_ref.reshape(9), rtol=0, atol=1e-13)
        np.testing.assert_allclose(x1[k, 9:], p_ref, rtol=0, atol=1e-12 * scale)
        h = FD_STEP
        shifted = np.concatenate([qs[k] + h * np.eye(n), qs[k] - h * np.eye(n)])
        x = np.asarray(_prefix_output(chain, shifted))
        J_fd = ((x[:n] - x[n:]) / (2 * h)).T
        np.testing.assert_allclose(J1[k], J_fd, rtol=0, atol=1e-8 * scale_J)


def test_track_cpu_strategy_equals_the_plain_one():
    from banach.kinematics import ik, panda
    from banach.kinematics.robots import PANDA_READY

    # the CPU strategy (prefix-product kinematics, J in row blocks, chunked points) and the
    # plain one (joint-by-joint kinematics, J whole, one scan) on the same trajectory: a
    # non-redundant arm (q follows from the pose) agrees to round-off; the redundant Panda in
    # its poses and iteration counts (its q may move along the null space of J by round-off)
    for chain, atol_q in ((MIXED, 1e-10), (panda(), None)):
        kin = ik.ChainKinematics(chain)
        n = chain.n_joints
        q0 = jnp.asarray(random_q(chain, 4)[1] if atol_q else PANDA_READY)
        s = jnp.linspace(0.0, 1.0, 60)[:, None]
        q_path = q0[None] + 0.2 * jnp.sin(2 * jnp.pi * s * (1 + jnp.arange(n) / n))
        xs = jax.vmap(chain.output)(q_path)
        for warm in ("previous", "linear"):
            qa, ra = ik.LevenbergMarquardt(tol=1e-9, execution=ik.Plain()).track(
                kin, q0, xs, 30, warm_start=warm
            )
            qb, rb = ik.LevenbergMarquardt(tol=1e-9, execution=ik.SequentialCPU()).track(
                kin, q0, xs, 30, warm_start=warm
            )
            assert float(jnp.max(ra.residual)) <= 1e-9 and float(jnp.max(rb.residual)) <= 1e-9
            np.testing.assert_array_equal(np.asarray(ra.iterations), np.asarray(rb.iterations))
            np.testing.assert_allclose(np.asarray(rb.x), np.asarray(ra.x), rtol=0, atol=1e-12)
            if atol_q:
                np.testing.assert_allclose(np.asarray(qb), np.asarray(qa), rtol=0, atol=atol_q)


@pytest.mark.parametrize("name", ["canonical", "mixed"])
def test_tangents_match_literal_4x4_products(name):
    # T_i = P_{i−1}·(dH_i/dq_i·H_i⁻¹)·P_{i−1}⁻¹ with literal 4×4 NumPy matrices (4.14)–(4.16).
    chain = CHAINS[name]
    qs, res = results(name)
    for k in (1, 2):
        P = np.eye(4)
        P[:3, :3], P[:3, 3] = np.asarray(chain.base_rotation), np.asarray(chain.base_position)
        for i, kind in enumerate(chain.joint_types):
            e, r, qi = np.asarray(chain.axes[i]), np.asarray(chain.shifts[i]), qs[k, i]
            H, dH = np.eye(4), np.zeros((4, 4))
            if kind == "revolute":
                O = Rotation.from_rotvec(e * qi).as_matrix()
                H[:3, :3], H[:3, 3] = O, r
                dH[:3, :3] = np_hat(e) @ O
            else:
                H[:3, 3] = r + qi * e
                dH[:3, 3] = e
            T = P @ dH @ np.linalg.inv(H) @ np.linalg.inv(P)
            np.testing.assert_allclose(res["Om"][k, i], T[:3, :3], rtol=0, atol=1e-13)
            np.testing.assert_allclose(res["v"][k, i], T[:3, 3], rtol=0, atol=1e-12)
            np.testing.assert_allclose(T[3], 0, atol=1e-15)
            P = P @ H


def test_raw_tangent_entries_are_not_the_jacobian():
    # The literal reading "arrange the tangent's entries in 12 rows" (vec(Ω_i) and v_i) is
    # wrong; the mapping vec(Ω_i·R), Ω_i·p + v_i is right (thesis §4.2.1, read as a Jacobian).
    _, res = results("canonical")
    Om, v, R, p, J_ad = res["Om"][1:], res["v"][1:], res["R"][1:], res["p"][1:], res["J_ad"][1:]
    m = len(Om)
    raw = np.concatenate([Om.reshape(m, 8, 9), v], axis=2).transpose(0, 2, 1)
    assert np.abs(raw - J_ad).max() > 5.0  # off by O(10) (up to 14 on the 8-axis arm)
    assert np.all(np.abs(raw - J_ad).max(axis=(1, 2)) > 0.5)  # at every sample
    # mapped by hand from the same blocks, it agrees with autodiff
    mapped_R = np.einsum("kiab,kbc->kiac", Om, R).reshape(m, 8, 9)
    mapped_p = np.einsum("kiab,kb->kia", Om, p) + v
    mapped = np.concatenate([mapped_R, mapped_p], axis=2).transpose(0, 2, 1)
    np.testing.assert_allclose(mapped, J_ad, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", ["canonical", "exact"])
def test_rank_of_12_row_jacobian_is_6(name):
    _, res = results(name)
    s = np.linalg.svd(res["J"][1:], compute_uv=False)
    assert np.all(s[:, 6:] <= 1e-13 * s[:, :1])  # 12 rows, 6 degrees of freedom
    assert np.all(s[:, 5] > 1e-6 * s[:, 0])  # generic poses: rank exactly 6


@pytest.mark.parametrize("name", ["canonical", "mixed"])
def test_jacobian6_rows(name):
    _, res = results(name)
    J6, J12, R = res["J6"], res["J"], res["R"]
    np.testing.assert_array_equal(J6[:, :3], J12[:, 9:])  # the same position rows
    # angular rows: ω_i = vee(∂R/∂q_i · Rᵀ)
    dR = J12[:, :9].reshape(len(R), 3, 3, -1)
    W = np.einsum("kabi,kcb->kiac", dR, R)
    omega = 0.5 * np.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]],
        axis=1,
    )
    np.testing.assert_allclose(J6[:, 3:], omega, rtol=0, atol=1e-12)


def test_task6_error_derivative_and_known_offsets():
    # On the mixed chain (base transform, prismatic joint, tool rotation):
    qs, res = results("mixed")
    R, p = res["R"], res["p"]
    # at zero error, ∂e/∂q is the 6×n geometric Jacobian (autodiff through so3_log)
    e0, de_dq, _ = task_eval(MIXED, qs, R, p)
    np.testing.assert_allclose(e0, 0.0, atol=1e-15)
    np.testing.assert_allclose(de_dq, res["J6"], rtol=0, atol=1e-12)
    # R_t = Rot(a, θ)ᵀ·R(q), p_t = p(q) − d  →  e = [d; θ·a], errors (|d|, θ)
    rng = np.random.default_rng(11)
    axes = rng.standard_normal((N_SAMPLES, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    theta = rng.uniform(0.01, 3.1, N_SAMPLES)
    theta[:3] = [1e-9, np.pi - 1e-7, 1e-4]  # near 0 and near π
    rotvec = axes * theta[:, None]
    Rt = np.einsum("kba,kbc->kac", Rotation.from_rotvec(rotvec).as_matrix(), R)
    d = rng.standard_normal((N_SAMPLES, 3))
    e, _, (pos_err, ang_err) = task_eval(MIXED, qs, Rt, p - d)
    np.testing.assert_allclose(e[:, :3], d, rtol=0, atol=1e-13)
    np.testing.assert_allclose(e[:, 3:], rotvec, rtol=0, atol=1e-13)
    np.testing.assert_allclose(pos_err, np.linalg.norm(d, axis=1), rtol=1e-13)
    np.testing.assert_allclose(ang_err, theta, rtol=0, atol=1e-13)


# ------------------------------------------------------------------------------------------
# The thesis's 8-axis arm (§4.2)
# ------------------------------------------------------------------------------------------


def test_eight_axis_exact_axis_errors():
    # e^(i) = O1(φ1)O2(φ2)O3(φ3)ě^(i), angles twice Table 4.1: errors 1.8°–15.4° (Table 4.1's "2×"
    # entries)
    ref = np.stack(
        [
            Rotation.from_euler("XYZ", EIGHT_AXIS_ANGLES[i]).apply(EIGHT_AXIS_AXES[:, i])
            for i in range(8)
        ]
    )
    np.testing.assert_allclose(EXACT.axes, ref, rtol=0, atol=1e-15)
    err = np.degrees(np.arccos(np.clip(np.sum(ref * EIGHT_AXIS_AXES.T, axis=1), -1, 1)))
    assert round(err.min(), 1) == 1.8 and round(err.max(), 1) == 15.4, err
    np.testing.assert_allclose(np.linalg.norm(EIGHT_AXIS_AXES, axis=0), 1.0, atol=1e-15)
    # the same as perturbing the canonical axes deterministically
    np.testing.assert_allclose(perturb(CANONICAL, EIGHT_AXIS_ANGLES).axes, EXACT.axes, atol=1e-15)
    np.testing.assert_array_equal(EXACT.shifts, eight_axis_shifts(1.2, 1.8, 2.2).T)
    np.testing.assert_array_equal(EXACT.tool_point, [2.6, 2.4, 2.3])


# ------------------------------------------------------------------------------------------
# Planar 2-DoF arm (§4.4–4.5)
# ------------------------------------------------------------------------------------------

planar_v = jax.jit(
    jax.vmap(lambda c, q: (planar_position(c, q), planar_jacobian(c, q)), in_axes=(None, 0))
)


@pytest.mark.parametrize("L2", [0.5, 1.0, 1.5])
def test_planar_arm_closed_form(L2):
    L1 = 1.0
    arm = planar_2dof(L1, L2)
    qs = random_q(arm, 9)
    qs[:2] = [[0.4, 0.0], [1.1, np.pi]]  # stretched and folded: critical points
    x, J = (np.asarray(a) for a in planar_v(arm, qs))  # one executable for every L2
    q1, q2 = qs[:, 0], qs[:, 1]
    x_ref = np.stack(
        [L1 * np.cos(q1) + L2 * np.cos(q1 + q2), L1 * np.sin(q1) + L2 * np.sin(q1 + q2)], 1
    )
    np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-14)
    J_ref = np.stack(
        [
            np.stack([-x_ref[:, 1], -L2 * np.sin(q1 + q2)], 1),
            np.stack([x_ref[:, 0], L2 * np.cos(q1 + q2)], 1),
        ],
        1,
    )
    np.testing.assert_allclose(J, J_ref, rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(J), L1 * L2 * np.sin(q2), rtol=0, atol=1e-14)
    # distance from the critical circles, via the law of cosines
    r = np.sqrt(L1**2 + L2**2 + 2 * L1 * L2 * np.cos(q2))
    d_ref = np.minimum(np.abs(r - abs(L1 - L2)), np.abs(r - (L1 + L2)))
    d = np.asarray(planar_critical_distance(x, L1, L2))
    np.testing.assert_allclose(d, d_ref, rtol=0, atol=1e-14)
    np.testing.assert_allclose(d[:2], 0.0, atol=1e-14)


# ------------------------------------------------------------------------------------------
# Perturbations, pytree behaviour, bad input
# ------------------------------------------------------------------------------------------


perturbed_j = jax.jit(perturbed)
perturb_batch = jax.jit(jax.vmap(lambda c, phi: perturb(c, phi).axes, in_axes=(None, 0)))


def test_perturbed_chains():
    key = jax.random.PRNGKey(0)
    same = perturbed_j(CANONICAL, key, 0.0, 0.0, 0.0)
    np.testing.assert_array_equal(same.axes, CANONICAL.axes)
    np.testing.assert_array_equal(same.shifts, CANONICAL.shifts)
    np.testing.assert_array_equal(same.tool_point, CANONICAL.tool_point)
    a = perturbed_j(CANONICAL, key, 0.1, 0.1, 0.05)
    b = perturbed_j(CANONICAL, key, 0.1, 0.1, 0.05)
    np.testing.assert_array_equal(a.axes, b.axes)  # reproducible from the key
    np.testing.assert_allclose(np.linalg.norm(a.axes, axis=1), 1.0, atol=1e-15)
    assert np.abs(a.axes - CANONICAL.axes).max() > 1e-3
    assert np.abs(a.shifts - CANONICAL.shifts).max() > 1e-3
    np.testing.assert_allclose(perturb(CANONICAL, length_scales=2.0).shifts, 2 * CANONICAL.shifts)
    # vmapped over calibration errors: a batch of arms
    phis = 0.1 * np.random.default_rng(5).standard_normal((5, 8, 3))
    axes = np.asarray(perturb_batch(CANONICAL, phis))
    assert axes.shape == (5, 8, 3)
    np.testing.assert_allclose(axes[2], perturb(CANONICAL, phis[2]).axes, rtol=0, atol=1e-15)


def test_jit_reuses_executable_across_chains_of_one_structure():
    # the canonical, exact and perturbed 8-axis arms share one pytree structure, so a compiled
    # solver runs on all of them without recompiling
    traces = []

    @jax.jit
    def f(chain, q):
        traces.append(1)
        return chain.axes @ q[:3] + chain.shifts.sum() + chain.tool_point.sum()

    q = jnp.zeros(8)
    f(CANONICAL, q)
    f(EXACT, q + 0.1)
    f(perturb(CANONICAL, 0.01 * EIGHT_AXIS_ANGLES, 1.1), q)
    assert len(traces) == 1
    structure = jax.tree_util.tree_structure(CANONICAL)
    assert jax.tree_util.tree_structure(EXACT) == structure


def test_bad_input_messages():
    with pytest.raises(ValueError, match=r"q must have shape \(8,\)"):
        CANONICAL.output(jnp.zeros(7))
    with pytest.raises(ValueError, match=r"axes\[1\].*norm"):
        SerialChain([[0, 0, 1], [0, 0, 2]], np.zeros((2, 3)))
    with pytest.raises(ValueError, match="shifts must have shape"):
        SerialChain([[0, 0, 1]], np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"joint_types\[0\].*'spherical'"):
        SerialChain([[0, 0, 1]], np.zeros((1, 3)), joint_types=("spherical",))
    with pytest.raises(ValueError, match="tool_rotation must be a rotation"):
        SerialChain([[0, 0, 1]], np.zeros((1, 3)), tool_rotation=2 * np.eye(3))
    with pytest.raises(ValueError, match="lower <= upper"):
        SerialChain([[0, 0, 1]], np.zeros((1, 3)), lower=[1.0], upper=[0.0])


def _while_bodies(text):
    """(thunk-like instructions, largest buffer in bytes) of every while-loop body of an optimised
    HLO module's text: fusions, custom calls, dots, copies and nested control flow count as
    kernels; the buffers are the arrays of every instruction's result (tuples element by
    element)."""
    import re

    comps, cur = {}, None
    for line in text.splitlines():
        m = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if m:
            cur = comps.setdefault(m.group(1), [])
        elif cur is not None:
            cur.append(line)
    nbytes = {
        "f64": 8,
        "s64": 8,
        "u64": 8,
        "f32": 4,
        "s32": 4,
        "u32": 4,
        "pred": 1,
        "s8": 1,
        "u8": 1,
    }
    out = []
    for body in re.findall(r"while\(.*?body=%?([\w.\-]+)", text):
        sizes, kernels = [0], 0
        for line in comps[body]:
            if " = " not in line:
                continue
            shape, op = (
                line.split(" = ", 1)[1].split(" ", 1)
                if " " in line.split(" = ", 1)[1]
                else ("", "")
            )
            kernels += bool(re.match(r"(fusion|custom-call|dot|copy|while|conditional)\(", op))
            for dt, dims in re.findall(
                r"\b(f64|s64|u64|f32|s32|u32|pred|s8|u8)\[([\d,]*)\]", shape
            ):
                sizes.append(int(np.prod([int(d) for d in dims.split(",") if d])) * nbytes[dt])
        out.append((kernels, max(sizes)))
    return out


@pytest.mark.skipif(
    jax.default_backend() != "cpu", reason="the CPU strategy's property is one of XLA:CPU"
)
def test_cpu_strategy_keeps_every_busy_loop_body_sequential():
    # XLA:CPU runs a loop body's kernels in sequence when every buffer is <= 512 B or when it has
    # at most 8 kernels; otherwise as a dataflow graph. The CPU strategy's LM track (Panda, J of
    # 12 × 7 = 672 B) meets one of the two in every loop body; the plain strategy (J carried
    # whole) does not — so the check can fail
    from banach.kinematics import ik, panda
    from banach.kinematics.robots import PANDA_READY

    chain = panda()
    q0 = jnp.asarray(PANDA_READY)
    xs = jax.vmap(chain.output)(q0[None] + jnp.linspace(0.0, 0.1, 30)[:, None])

    def bodies(execution):
        lm = ik.LevenbergMarquardt(tol=1e-9, execution=execution)
        text = (
            jax.jit(lambda xs: lm.track(ik.ChainKinematics(chain), q0, xs, 30)[0])
            .lower(xs)
            .compile()
            .as_text()
        )
        return _while_bodies(text)

    cpu = bodies(ik.SequentialCPU())
    assert len(cpu) >= 2 and all(k <= 8 or size <= ik.SMALL_BYTES for k, size in cpu), cpu
    assert any(k > 8 and size > ik.SMALL_BYTES for k, size in bodies(ik.Plain()))
    assert ik.default_execution() == ik.SequentialCPU()
