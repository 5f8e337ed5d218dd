"""Tests for banach.kinematics.urdf (URDF import).

Reference: a plain NumPy URDF forward kinematics written here — the file parsed with the
standard library's ElementTree (not yourdfpy), origins composed as T(xyz)·R(rpy) with scipy's
extrinsic "xyz" Euler angles (URDF's fixed-axis roll-pitch-yaw), joint motions by
scipy's rotation vectors — evaluated on random joint vectors.
"""

import importlib.util
import pathlib
import xml.etree.ElementTree as ET

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import banach  # noqa: F401  (float64)
from banach.kinematics import chain_from_urdf

DATA = pathlib.Path(__file__).resolve().parents[1] / "data"
PANDA = DATA / "panda" / "panda.urdf"
N_SAMPLES = 16
FD_STEP = 1e-6

PANDA_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))


def _evaluate_one(chain, q):
    R, p = chain.forward(q)
    return dict(R=R, p=p, x=chain.output(q), J=chain.jacobian(q), J_ad=chain.jacobian_autodiff(q))


evaluate = jax.jit(jax.vmap(_evaluate_one, in_axes=(None, 0)))
forward_v = jax.jit(jax.vmap(lambda c, q: c.forward(q), in_axes=(None, 0)))


def reference_fk(path, base, tip, q):
    """Pose (4×4) of ``tip`` in ``base`` by plain URDF semantics (independent of yourdfpy)."""
    root = ET.parse(path).getroot()
    by_child = {j.find("child").get("link"): j for j in root.findall("joint")}
    joints, link = [], tip
    while link != base:
        joint = by_child[link]
        joints.append(joint)
        link = joint.find("parent").get("link")
    T, k = np.eye(4), 0
    for joint in reversed(joints):
        origin = joint.find("origin")
        xyz = np.zeros(3) if origin is None else np.fromstring(origin.get("xyz", "0 0 0"), sep=" ")
        rpy = np.zeros(3) if origin is None else np.fromstring(origin.get("rpy", "0 0 0"), sep=" ")
        F = np.eye(4)
        F[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
        F[:3, 3] = xyz
        T = T @ F
        kind = joint.get("type")
        if kind == "fixed":
            continue
        axis_el = joint.find("axis")
        axis = (
            np.array([1.0, 0, 0]) if axis_el is None else np.fromstring(axis_el.get("xyz"), sep=" ")
        )
        axis = axis / np.linalg.norm(axis)
        M = np.eye(4)
        if kind in ("revolute", "continuous"):
            M[:3, :3] = Rotation.from_rotvec(axis * q[k]).as_matrix()
        else:
            M[:3, 3] = axis * q[k]
        T = T @ M
        k += 1
    assert k == len(q)
    return T


def random_within_limits(chain, seed, n=N_SAMPLES):
    lo = np.where(np.isfinite(chain.lower), chain.lower, -np.pi)
    hi = np.where(np.isfinite(chain.upper), chain.upper, np.pi)
    return np.random.default_rng(seed).uniform(lo, hi, (n, chain.n_joints))


@pytest.fixture(scope="module")
def panda():
    return chain_from_urdf(PANDA, "panda_link0", "panda_hand_tcp")


@pytest.fixture(scope="module")
def panda_results(panda):
    qs = random_within_limits(panda, 1)
    return qs, {k: np.asarray(v) for k, v in evaluate(panda, qs).items()}


# ------------------------------------------------------------------------------------------
# The Panda, a real 7-DoF description (fixed joints after the arm, finger branches)
# ------------------------------------------------------------------------------------------


def test_panda_structure_and_limits(panda):
    assert panda.joint_names == PANDA_JOINTS  # the finger joints branch off: not in the chain
    assert panda.joint_types == ("revolute",) * 7
    root = ET.parse(PANDA).getroot()
    limits = {j.get("name"): j.find("limit") for j in root.findall("joint")}
    for i, name in enumerate(PANDA_JOINTS):
        assert float(panda.lower[i]) == float(limits[name].get("lower"))
        assert float(panda.upper[i]) == float(limits[name].get("upper"))
    np.testing.assert_allclose(np.linalg.norm(panda.axes, axis=1), 1.0, atol=1e-15)


def test_panda_forward_matches_reference(panda, panda_results):
    qs, res = panda_results
    for k in range(N_SAMPLES):
        T = reference_fk(PANDA, "panda_link0", "panda_hand_tcp", qs[k])
        np.testing.assert_allclose(res["R"][k], T[:3, :3], rtol=0, atol=1e-12)
        np.testing.assert_allclose(res["p"][k], T[:3, 3], rtol=0, atol=1e-12)
    # the home position by hand: the flange 0.088 m forward and 0.333 + 0.316 + 0.384 − 0.107 m
    # up, pointing down; the TCP 0.1034 m below it
    res0 = evaluate(panda, np.zeros((N_SAMPLES, 7)))  # same executable
    z = 0.333 + 0.316 + 0.384 - 0.107 - 0.1034
    np.testing.assert_allclose(res0["p"][0], [0.088, 0.0, z], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(res0["R"][0])[:, 2], [0, 0, -1], rtol=0, atol=1e-12)


def test_panda_jacobian_analytic_autodiff_fd(panda, panda_results):
    qs, res = panda_results
    J, J_ad = res["J"], res["J_ad"]
    np.testing.assert_allclose(J, J_ad, rtol=0, atol=1e-13)
    # central differences with the same executable (2n = 14 shifted points in one batch)
    for k in range(3):
        batch = np.zeros((N_SAMPLES, 7))
        batch[:14] = np.concatenate([qs[k] + FD_STEP * np.eye(7), qs[k] - FD_STEP * np.eye(7)])
        x = np.asarray(evaluate(panda, batch)["x"])
        J_fd = ((x[:7] - x[7:14]) / (2 * FD_STEP)).T
        np.testing.assert_allclose(J[k], J_fd, rtol=0, atol=1e-8)
    s = np.linalg.svd(J, compute_uv=False)
    assert np.all(s[:, 6] <= 1e-13 * s[:, 0])  # 12 rows, rank ≤ 6


def test_panda_prismatic_finger_chain():
    # link0 → left finger: the 7 arm joints, then the prismatic finger joint (through fixed
    # joints and the hand's −π/4 yaw)
    chain = chain_from_urdf(PANDA, "panda_link0", "panda_leftfinger")
    assert chain.joint_types == ("revolute",) * 7 + ("prismatic",)
    assert chain.joint_names[-1] == "panda_finger_joint1"
    assert (float(chain.lower[-1]), float(chain.upper[-1])) == (0.0, 0.04)
    qs = random_within_limits(chain, 2)
    R, p = (np.asarray(a) for a in forward_v(chain, qs))
    for k in range(N_SAMPLES):
        T = reference_fk(PANDA, "panda_link0", "panda_leftfinger", qs[k])
        np.testing.assert_allclose(R[k], T[:3, :3], rtol=0, atol=1e-12)
        np.testing.assert_allclose(p[k], T[:3, 3], rtol=0, atol=1e-12)


def test_sub_chain_between_inner_links():
    chain = chain_from_urdf(PANDA, "panda_link2", "panda_link5")
    assert chain.joint_names == ("panda_joint3", "panda_joint4", "panda_joint5")
    q = np.array([[0.3, -1.2, 0.7]])
    R, p = (np.asarray(a[0]) for a in jax.jit(jax.vmap(chain.forward))(q))
    T = reference_fk(PANDA, "panda_link2", "panda_link5", q[0])
    np.testing.assert_allclose(R, T[:3, :3], rtol=0, atol=1e-13)
    np.testing.assert_allclose(p, T[:3, 3], rtol=0, atol=1e-13)


# ------------------------------------------------------------------------------------------
# Other robots that example-robot-data ships (when it is installed)
# ------------------------------------------------------------------------------------------


def _example_robot_data():
    spec = importlib.util.find_spec("cmeel")
    if spec is None or not spec.submodule_search_locations:
        return None
    share = pathlib.Path(next(iter(spec.submodule_search_locations))).parent / "cmeel.prefix"
    share = share / "share" / "example-robot-data" / "robots"
    return share if share.is_dir() else None


@pytest.mark.parametrize(
    "relpath, base, tip, n",
    [
        ("ur_description/urdf/ur5_robot.urdf", "base_link", "tool0", 6),
        ("xarm_description/urdf/xarm7.urdf", "link_base", "link_eef", 7),
    ],
)
def test_installed_example_robot_data(relpath, base, tip, n):
    robots = _example_robot_data()
    if robots is None or not (robots / relpath).is_file():
        pytest.skip("example-robot-data is not installed")
    path = robots / relpath
    chain = chain_from_urdf(path, base, tip)
    assert chain.n_joints == n
    q = random_within_limits(chain, 3, 4)
    R, p = (np.asarray(a) for a in jax.jit(jax.vmap(chain.forward))(q))
    for k in range(len(q)):
        T = reference_fk(path, base, tip, q[k])
        np.testing.assert_allclose(R[k], T[:3, :3], rtol=0, atol=1e-12)
        np.testing.assert_allclose(p[k], T[:3, 3], rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------------------
# Small hand-written descriptions: features and bad input
# ------------------------------------------------------------------------------------------

SMALL = """<?xml version="1.0"?>
<robot name="small">
  <link name="base"/><link name="a"/><link name="b"/><link name="c"/><link name="tip"/>
  <link name="side"/>
  <joint name="j_fixed0" type="fixed">
    <parent link="base"/><child link="a"/><origin xyz="0 0 0.1" rpy="0.1 0.2 0.3"/>
  </joint>
  <joint name="j1" type="continuous">
    <parent link="a"/><child link="b"/><origin xyz="0.2 0 0" rpy="0 0.5 0"/>
    <axis xyz="0 0 2"/>
  </joint>
  <joint name="j2" type="prismatic">
    <parent link="b"/><child link="c"/><origin xyz="0 0.3 0" rpy="-0.4 0 1.0"/>
    <axis xyz="1 1 0"/><limit lower="-0.1" upper="0.2" effort="1" velocity="1"/>
  </joint>
  <joint name="j3" type="revolute">
    <parent link="c"/><child link="tip"/>
    <axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
  <joint name="j_side" type="{side_type}">
    <parent link="b"/><child link="side"/>
  </joint>
</robot>
"""


def write(tmp_path, text, name="robot.urdf"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_small_chain_features(tmp_path):
    path = write(tmp_path, SMALL.format(side_type="floating"))  # off the path: ignored
    chain = chain_from_urdf(path, "base", "tip")
    assert chain.joint_names == ("j1", "j2", "j3")
    assert chain.joint_types == ("revolute", "prismatic", "revolute")
    np.testing.assert_array_equal(chain.lower, [-np.inf, -0.1, -1.0])  # continuous: no limits
    np.testing.assert_array_equal(chain.upper, [np.inf, 0.2, 1.0])
    np.testing.assert_allclose(np.linalg.norm(chain.axes, axis=1), 1.0, atol=1e-15)
    q = np.array([[0.7, 0.15, -0.4], [-2.0, -0.05, 0.9]])
    R, p = (np.asarray(a) for a in jax.jit(jax.vmap(chain.forward))(q))
    for k in range(2):
        T = reference_fk(path, "base", "tip", q[k])
        np.testing.assert_allclose(R[k], T[:3, :3], rtol=0, atol=1e-14)
        np.testing.assert_allclose(p[k], T[:3, 3], rtol=0, atol=1e-14)


def _edited(old, new, match):
    """A bad-input case: SMALL (side joint fixed) with ``old`` replaced by ``new``, base to tip."""
    return SMALL.format(side_type="fixed").replace(old, new), "base", "tip", match


@pytest.mark.parametrize(
    "text, base, tip, match",
    [
        (SMALL.format(side_type="fixed"), "base", "nowhere", r"tip_link 'nowhere' is not a link"),
        (SMALL.format(side_type="fixed"), "nowhere", "tip", r"base_link 'nowhere' is not a link"),
        (
            SMALL.format(side_type="fixed"),
            "tip",
            "base",
            r"no serial chain .*'base' is not below 'tip'",
        ),
        (SMALL.format(side_type="fixed"), "side", "tip", r"no serial chain"),
        (SMALL.format(side_type="floating"), "base", "side", r"joint 'j_side' .* type 'floating'"),
        (SMALL.format(side_type="planar"), "a", "side", r"joint 'j_side' .* type 'planar'"),
        (SMALL.format(side_type="fixed"), "base", "a", r"no movable joint"),
        (SMALL.format(side_type="fixed")[:300], "base", "tip", r"malformed URDF.*not well-formed"),
        ("<robt/>", "base", "tip", r"root element is <robt>"),
        (
            SMALL.format(side_type="fixed").replace('child link="side"', 'child link="tip"'),
            "base",
            "tip",
            r"not a tree: link 'tip' is the child of joints 'j3' and 'j_side'",
        ),
        (
            SMALL.format(side_type="fixed").replace('<axis xyz="0 1 0"/>', '<axis xyz="0 1"/>'),
            "base",
            "tip",
            r"joint 'j3' has <axis xyz=\"0 1\">: need 3 finite numbers",
        ),
        (
            SMALL.format(side_type="fixed").replace('<parent link="c"/>', ""),
            "base",
            "tip",
            r"joint 'j3' has no <parent",
        ),
        (
            SMALL.format(side_type="fixed").replace('<axis xyz="0 1 0"/>', '<axis xyz="0 0 0"/>'),
            "base",
            "tip",
            r"joint 'j3' has a zero axis",
        ),
        # a joint pointing at a link that is not declared (issue 19 §2)
        _edited(
            '<child link="side"/>',
            '<child link="ghost"/>',
            r"joint 'j_side' has <child link=\"ghost\"/>: no <link name=\"ghost\"> is declared",
        ),
        _edited(
            '<parent link="c"/>',
            '<parent link="cc"/>',
            r"joint 'j3' has <parent link=\"cc\"/>: no <link name=\"cc\"> is declared",
        ),
        # a NaN or non-numeric limit; crossed limits reach SerialChain: the messages name the joint
        _edited(
            'lower="-1" upper="1"',
            'lower="nan" upper="1"',
            r"joint 'j3' has <limit lower=\"nan\">: need a number \(not NaN\)",
        ),
        _edited(
            'lower="-1" upper="1"',
            'lower="-1" upper="one"',
            r"joint 'j3' has <limit upper=\"one\">: need a number",
        ),
        _edited(
            'lower="-1" upper="1"',
            'lower="1" upper="-1"',
            r"joint 'j3' \(index 2\) has limits lower=1.0, upper=-1.0",
        ),
    ],
)
def test_bad_urdf_input(tmp_path, text, base, tip, match):
    path = write(tmp_path, text)
    with pytest.raises(ValueError, match=match):
        chain_from_urdf(path, base, tip)


def test_mimic_joint_on_path_and_missing_file(tmp_path):
    match = r"'panda_finger_joint2' .* mimics joint 'panda_finger_joint1'"
    with pytest.raises(ValueError, match=match):
        chain_from_urdf(PANDA, "panda_link0", "panda_rightfinger")
    with pytest.raises(ValueError, match="URDF file not found"):
        chain_from_urdf(tmp_path / "missing.urdf", "a", "b")
