"""URDF import: the serial chain between two links of a robot description (real robot models, beside
the thesis's 8-axis arm of §4.2).

The file is parsed by `yourdfpy <https://github.com/clemense/yourdfpy>`_ (no meshes are loaded,
nothing is fetched). The joints on the path from ``base_link`` to ``tip_link`` become a
:class:`~banach.kinematics.SerialChain`; branches off the path (a Panda's fingers) are ignored.

A URDF joint j has a fixed origin F_j = [[R_j, t_j], [0ᵀ, 1]] (xyz, rpy) followed by its motion
M_j(q) (rotation about, or translation along, the joint axis a_j in the joint frame), so

    P(q) = F_1 M_1(q_1) F_2 M_2(q_2) ⋯ F_n M_n(q_n) F_tool.

Fixed joints are folded into the origin of the next movable joint (those after the last one into
F_tool). Pushing the origin rotations through to the tool with C_i = R_1⋯R_i,

    F_i M_i(q_i) ⋯ = T(C_{i−1}t_i)·Rot(C_i a_i, q_i) ⋯ · C_n,

gives exactly the thesis's form (4.7) with home-position axes e^(i) = C_i·a_i, shifts
r^(i) = C_{i−1}·t_i, tool point r̃ = C_n·t_tool and tool rotation C_n·R_tool.
"""

from __future__ import annotations

import os

import numpy as np

from banach.kinematics.chain import SerialChain

__all__ = ["chain_from_urdf", "SUPPORTED_JOINT_TYPES"]

#: URDF joint types that may lie on the path ("continuous" is a revolute joint without limits).
SUPPORTED_JOINT_TYPES = ("revolute", "continuous", "prismatic", "fixed")


def _load(path):
    """Parse strictly (malformed XML is an error, not silently "recovered"), then yourdfpy."""
    import yourdfpy
    from lxml import etree

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"URDF file not found: {path!r}")
    try:
        root = etree.parse(path, parser=etree.XMLParser(remove_blank_text=True)).getroot()
    except etree.XMLSyntaxError as exc:
        raise ValueError(f"malformed URDF {path!r}: not well-formed XML ({exc})") from None
    if root.tag != "robot":
        raise ValueError(f"malformed URDF {path!r}: the root element is <{root.tag}>, not <robot>")
    _check_joint_elements(root, path)
    try:
        model = yourdfpy.URDF.load(
            path,
            build_scene_graph=False,
            build_collision_scene_graph=False,
            load_meshes=False,
            load_collision_meshes=False,
        )
    except Exception as exc:  # noqa: BLE001  (yourdfpy raises assorted error types)
        raise ValueError(f"malformed URDF {path!r}: {type(exc).__name__}: {exc}") from None
    return model.robot


def _check_joint_elements(root, path: str) -> None:
    """The parts of every <joint> that the chain needs, with messages naming the joint: name,
    type, parent and child links that are declared <link>s, 3 finite numbers in origin/axis
    attributes, and numeric (not NaN) limit bounds."""
    declared = {link.get("name") for link in root.findall("link")}
    for k, joint in enumerate(root.findall("joint")):
        name = joint.get("name")
        label = f"joint {name!r}" if name else f"joint #{k + 1} (no name)"
        problem = None
        if not name:
            problem = "has no name attribute"
        elif not joint.get("type"):
            problem = "has no type attribute"
        for tag in ("parent", "child"):
            el = joint.find(tag)
            if problem is None and (el is None or not el.get("link")):
                problem = f'has no <{tag} link="..."/>'
            elif problem is None and el.get("link") not in declared:
                problem = (
                    f'has <{tag} link="{el.get("link")}"/>: '
                    f'no <link name="{el.get("link")}"> is declared'
                )
        for tag, attrs in (("origin", ("xyz", "rpy")), ("axis", ("xyz",))):
            el = joint.find(tag)
            for attr in attrs:
                text = None if el is None else el.get(attr)
                if problem is None and text is not None:
                    try:
                        values = [float(v) for v in text.split()]
                    except ValueError:
                        values = []
                    if len(values) != 3 or not all(np.isfinite(values)):
                        problem = f'has <{tag} {attr}="{text}">: need 3 finite numbers'
        limit = joint.find("limit")
        for attr in ("lower", "upper"):
            text = None if limit is None else limit.get(attr)
            if problem is None and text is not None:
                try:
                    value = float(text)
                except ValueError:
                    value = float("nan")
                if np.isnan(value):
                    problem = f'has <limit {attr}="{text}">: need a number (not NaN)'
        if problem is not None:
            raise ValueError(f"malformed URDF {path!r}: {label} {problem}")


def _path_joints(robot, base_link: str, tip_link: str, path: str):
    """The joints from base_link down to tip_link, in order from the base."""
    links = [link.name for link in robot.links]
    for label, link in (("base_link", base_link), ("tip_link", tip_link)):
        if link not in links:
            shown = ", ".join(links[:12]) + (", …" if len(links) > 12 else "")
            raise ValueError(
                f"{label} {link!r} is not a link of URDF {path!r} (robot {robot.name!r}); "
                f"its links are: {shown}"
            )
    parent_joint = {}
    for joint in robot.joints:
        if joint.child in parent_joint:
            raise ValueError(
                f"URDF {path!r} is not a tree: link {joint.child!r} is the child of joints "
                f"{parent_joint[joint.child].name!r} and {joint.name!r}"
            )
        parent_joint[joint.child] = joint
    chain = []
    link, seen = tip_link, {tip_link}
    while link != base_link:
        joint = parent_joint.get(link)
        if joint is None:
            raise ValueError(
                f"no serial chain from base_link {base_link!r} to tip_link {tip_link!r} in "
                f"URDF {path!r}: {tip_link!r} is not below {base_link!r} (going up from "
                f"{tip_link!r} reaches the root {link!r})"
            )
        chain.append(joint)
        link = joint.parent
        if link in seen:
            raise ValueError(f"URDF {path!r} has a kinematic loop through link {link!r}")
        seen.add(link)
    return chain[::-1]


def _origin(joint):
    F = np.eye(4) if joint.origin is None else np.asarray(joint.origin, dtype=np.float64)
    return F[:3, :3], F[:3, 3]


def chain_from_urdf(path, base_link: str, tip_link: str) -> SerialChain:
    """The serial chain of a URDF between ``base_link`` and ``tip_link``.

    Revolute, continuous and prismatic joints on the path become the chain's joints (in order
    from the base, named as in the file; axes normalized), fixed joints are folded into the
    next origin or the tool transform, and joint limits (``lower``/``upper``; ±inf for
    continuous joints) are kept. The chain's output is the pose of ``tip_link``'s frame in
    ``base_link``'s frame.

    Raises ``ValueError`` naming the problem for: a missing file, malformed XML, a link that
    is not in the file, a tip that is not below the base (no serial chain between them), a
    non-tree description, a joint on the path of another type (floating, planar, …), a mimic
    joint on the path, a zero axis, or a path without movable joints.
    """
    path = os.fspath(path)
    for label, link in (("base_link", base_link), ("tip_link", tip_link)):
        if not isinstance(link, str):
            raise TypeError(f"chain_from_urdf: {label}={link!r}: must be a link name (str)")
    robot = _load(path)
    joints = _path_joints(robot, base_link, tip_link, path)

    C = np.eye(3)  # accumulated home-position rotation C_{i-1}
    pending_R, pending_t = np.eye(3), np.zeros(3)  # fixed transform since the last joint
    axes, shifts, kinds, names, lower, upper = [], [], [], [], [], []
    for joint in joints:
        if joint.type not in SUPPORTED_JOINT_TYPES:
            raise ValueError(
                f"joint {joint.name!r} on the path from {base_link!r} to {tip_link!r} has "
                f"type {joint.type!r}; supported types: {', '.join(SUPPORTED_JOINT_TYPES)}"
            )
        R_j, t_j = _origin(joint)
        # compose with the pending fixed transform: F = K·F_j
        R_F, t_F = pending_R @ R_j, pending_R @ t_j + pending_t
        if joint.type == "fixed":
            pending_R, pending_t = R_F, t_F
            continue
        if joint.mimic is not None:
            raise ValueError(
                f"joint {joint.name!r} on the path from {base_link!r} to {tip_link!r} mimics "
                f"joint {joint.mimic.joint!r}; mimic joints are not supported in a chain"
            )
        a = np.asarray(joint.axis if joint.axis is not None else (1.0, 0.0, 0.0), float)
        na = np.linalg.norm(a)
        if not np.isfinite(na) or na < 1e-12:
            raise ValueError(f"joint {joint.name!r} has a zero axis {a.tolist()}")
        shifts.append(C @ t_F)
        C = C @ R_F
        axes.append(C @ (a / na))
        kinds.append("prismatic" if joint.type == "prismatic" else "revolute")
        names.append(joint.name)
        lim = joint.limit
        if joint.type == "continuous" or lim is None:
            lower.append(-np.inf)
            upper.append(np.inf)
        else:
            lower.append(-np.inf if lim.lower is None else float(lim.lower))
            upper.append(np.inf if lim.upper is None else float(lim.upper))
        pending_R, pending_t = np.eye(3), np.zeros(3)

    if not kinds:
        raise ValueError(
            f"the path from {base_link!r} to {tip_link!r} in URDF {path!r} has no movable "
            f"joint (only fixed ones)"
        )
    # Re-orthonormalize the pushed-through rotation (round-off of long products).
    U, _, Vt = np.linalg.svd(C @ pending_R)
    tool_rotation = U @ Vt
    return SerialChain(
        np.asarray(axes),
        np.asarray(shifts),
        C @ pending_t,
        tuple(kinds),
        tool_rotation=tool_rotation,
        lower=np.asarray(lower),
        upper=np.asarray(upper),
        joint_names=tuple(names),
    )
