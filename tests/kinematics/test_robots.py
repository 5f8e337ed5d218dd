"""Robots shipped as package data (banach.kinematics.robots): the Panda loader, its licence
files, and that a built (non-editable) wheel carries and loads them."""

from __future__ import annotations

import importlib.resources
import os
import pathlib
import subprocess
import sys
import zipfile

import numpy as np
import pytest

import banach  # noqa: F401  (x64)
from banach.kinematics import chain_from_urdf, panda
from banach.kinematics.robots import ROBOTS, urdf_path

DATA = pathlib.Path(__file__).parent.parent / "data" / "panda"
ROOT = pathlib.Path(__file__).parent.parent.parent


def test_panda_files_ship_with_licence():
    files = importlib.resources.files("banach.kinematics.robots") / "panda"
    for name in ("panda.urdf", "LICENSE", "NOTICE"):
        assert (files / name).is_file(), name
    assert "Apache License" in (files / "LICENSE").read_text()
    # an unmodified copy of the test-data file (whose provenance tests/data/panda/README states)
    assert (files / "panda.urdf").read_bytes() == (DATA / "panda.urdf").read_bytes()
    assert (files / "LICENSE").read_bytes() == (DATA / "LICENSE").read_bytes()


def test_panda_loader_chain():
    c = panda()
    assert c.n_joints == 7
    assert c.joint_names == tuple(f"panda_joint{i}" for i in range(1, 8))
    assert c.joint_types == ("revolute",) * 7
    # the Panda's published limits of joint 4 (rad), kept as data
    assert float(c.lower[3]) == pytest.approx(-3.0718) and float(c.upper[3]) == pytest.approx(
        -0.0698
    )
    ref = chain_from_urdf(DATA / "panda.urdf", "panda_link0", "panda_hand_tcp")
    q = np.random.default_rng(3).uniform(-1, 1, (5, 7))
    for qi in q:
        np.testing.assert_array_equal(np.asarray(c.output(qi)), np.asarray(ref.output(qi)))
    # at q = 0 the flange frame panda_link8 is 0.107 m above link 7, which is 0.088 m in x from
    # the axis of joint 1 and 0.333 + 0.316 + 0.384 = 1.033 m high (franka's DH table);
    # the TCP is 0.1034 m further along the (downward-pointing) flange z
    R8, p8 = panda(tip="panda_link8").forward(np.zeros(7))
    np.testing.assert_allclose(np.asarray(p8), [0.088, 0.0, 1.033 - 0.107], atol=1e-12)
    _, p = c.forward(np.zeros(7))
    np.testing.assert_allclose(
        np.asarray(p), np.asarray(p8) + 0.1034 * np.asarray(R8)[:, 2], atol=1e-12
    )


def test_unknown_robot_and_links():
    with pytest.raises(ValueError, match="unknown robot"), urdf_path("ur5"):
        pass
    with pytest.raises(ValueError, match="not a link"):
        panda(tip="panda_link9")
    assert set(ROBOTS) == {"panda"}


def test_loads_from_an_installed_wheel(tmp_path):
    """Build the wheel (hatchling, as pip would), unpack it and import banach from there alone."""
    pytest.importorskip("hatchling")
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path / "dist"),
            str(ROOT),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    if r.returncode != 0:
        pytest.skip(f"cannot build a wheel here: {r.stderr.strip()[-200:]}")
    (whl,) = (tmp_path / "dist").glob("banach-*.whl")
    site = tmp_path / "site"
    with zipfile.ZipFile(whl) as z:
        names = z.namelist()
        assert "banach/kinematics/robots/panda/panda.urdf" in names
        assert "banach/kinematics/robots/panda/LICENSE" in names
        assert "banach/kinematics/robots/panda/NOTICE" in names
        assert "banach/summary.schema.json" in names  # banach report validates with it
        z.extractall(site)
    code = (
        "import banach, banach.kinematics.robots as r; "
        "print(banach.__file__); c = r.panda(); print(c.n_joints)"
    )
    env = dict(os.environ, PYTHONPATH=str(site), PYTHONNOUSERSITE="1")
    out = subprocess.run(
        [sys.executable, "-I", "-c", f"import sys; sys.path.insert(0, {str(site)!r}); {code}"],
        capture_output=True,
        text=True,
        check=False,
        env=env,
    )
    assert out.returncode == 0, out.stderr
    file, n = out.stdout.split()
    assert file.startswith(str(site)) and n == "7"
