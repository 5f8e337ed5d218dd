"""ik-compare (beyond the thesis, issue 5): every claim computed from a run, never typed in.

The quick run (the Panda only, 101 points, sweep 1, 5, 20) is part of `make test`; the full run
(8-axis arm and Panda, 401 points, sweep 1, 2, 3, 5, 10, 20) is `@pytest.mark.slow`. The measured
values are re-derived here from the written netCDF files (not from the experiment's own
metrics), and the bad-input paths of the command line are checked to exit 2 with one line.
"""

from __future__ import annotations

import csv
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import xarray as xr
from click.testing import CliRunner

import banach  # noqa: F401  (x64)
from banach.experiments import get
from banach.experiments.base import BadInput, NullProgress
from banach.experiments.ik_compare import (
    EXPERIMENT,
    FPT_SOLVERS,
    LOOPS,
    REACH_FRACTION,
    SOLVERS,
    SWEEP_SOLVERS,
    chain_mismatch,
    nominal_path,
    sigma_min,
    singular_end,
    step_bound,
)
from banach.kinematics import panda
from banach.results import write_experiment

#: the claims that the issue states as facts (asserted to hold); the rest are reported
ASSERTED = (
    "open-loop-misses-by-model-error",
    "pinv-step-grows-near-singularity",
    "fpt-inner-steps-bounded",
)


def _run(tmp_path_factory, quick):
    exp = get("ik-compare")  # through the registry (module ik_compare)
    params = exp.resolve({})
    out = tmp_path_factory.mktemp("ikc") / ("quick" if quick else "full")
    result = exp.run(params, quick, NullProgress())
    summary = write_experiment(out, exp, params, quick, result, force=False)
    return out, summary, result, params


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    return _run(tmp_path_factory, True)


def _claims(summary):
    return {c["id"]: c for c in summary["claims"]}


def _check(out, summary, result, params, arms):
    assert summary["experiment"] == "ik-compare"
    claims = _claims(summary)
    expected = set(ASSERTED) | {"closed-loop-final-errors"}
    expected |= {f"fpt-jt-failure-mismatch-{a}" for a in arms}
    expected |= {f"adaptive-at-failure-mismatch-{a}" for a in arms}
    assert set(claims) == expected
    for cid in ASSERTED:
        c = claims[cid]
        assert c["measured"] is not None and math.isfinite(c["measured"]), c
        assert c["holds"] is True, c
    c = claims["closed-loop-final-errors"]
    assert c["measured"] is not None and c["holds"] is not None
    for a in arms:  # reported as measured: computed, or None with a note saying why
        for cid in (f"fpt-jt-failure-mismatch-{a}", f"adaptive-at-failure-mismatch-{a}"):
            c = claims[cid]
            assert (c["measured"] is not None) or c["note"], c
    ds = {
        (a, sv, lp): xr.open_dataset(out / f"{a}-{sv}-{lp}.nc")
        for a in arms
        for sv in SOLVERS
        for lp in LOOPS
    }
    for d in ds.values():
        for name in list(d.data_vars) + list(d.coords):
            assert "units" in d[name].attrs, name
        for var in (
            "q",
            "x_nom",
            "x",
            "pos_err",
            "ori_err",
            "joint_step",
            "inner_iterations",
            "sigma_changes",
            "rotation_angle",
            "sigma_min",
            "model_err",
        ):
            assert var in d, var
            assert np.all(np.isfinite(d[var].values)), var
        assert d["x"].dims == ("s", "row") and d.sizes["row"] == 12
    # re-derive the asserted measurements from the files
    worst = 0.0
    for (a, sv, lp), d in ds.items():
        if lp == "open":
            r = np.median(d["pos_err"].values) / np.median(d["model_err"].values)
            worst = max(worst, r, 1 / r)
    assert claims["open-loop-misses-by-model-error"]["measured"] == pytest.approx(worst, rel=1e-9)
    ratios = []
    singular = [
        a
        for a in arms
        if result.extra["paths"][a]["sigma_min_q_b"]
        < 1e-3 * result.extra["paths"][a]["sigma_min_q_a"]
    ]
    assert "panda" in singular
    for a in singular:
        d = ds[a, "pinv", "open"]
        sig, step = d["sigma_min"].values[1:], d["joint_step"].values[1:]
        k = max(1, math.ceil(0.1 * sig.size))
        near = np.argsort(sig)[:k]
        ratios.append(step[near].max() / np.median(step))
    assert claims["pinv-step-grows-near-singularity"]["measured"] == pytest.approx(
        min(ratios), rel=1e-9
    )
    norm = max(
        float(ds[a, sv, lp]["inner_step_norm_max"].max())
        for a in arms
        for sv in FPT_SOLVERS
        for lp in LOOPS
    )
    assert norm <= claims["fpt-inner-steps-bounded"]["measured"] <= step_bound() + 1e-12
    # the pseudo-inverse's open-loop step is far larger than every FPT step near the singularity
    for a in singular:
        assert float(ds[a, "pinv", "open"]["joint_step"][1:].max()) > 10 * max(
            float(ds[a, sv, "open"]["joint_step"][1:].max()) for sv in FPT_SOLVERS
        )
    # closed loop with LM removes the model error (to 1e-4 of it) in the second half
    for a in arms:
        d = ds[a, "lm", "closed"]
        half = d.sizes["s"] // 2
        assert np.median(d["pos_err"].values[half:]) < 1e-4 * np.median(d["model_err"].values)
    # the comparison table: one row per (arm, solver, loop), plus the "not applicable" σ row
    with open(out / "comparison.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(arms) * len(SOLVERS) * len(LOOPS) + 1
    assert rows[-1]["arm"] == "sigma" and "not applicable" in rows[-1]["status"]
    # the sweep: every (arm, solver, scale) is a run with its failure flag, judged against the
    # exact-Jacobian optimum (LM with the exact arm's Jacobian), itself a run
    sweep = result.extra["sweep"]
    for a in arms:
        for k in sweep:
            opt = summary["runs"][f"sweep-{a}-lm-exact-k{k:g}"]["metrics"]
            assert opt["pos_err_excess_median_second_half"] == 0.0 and opt["failed"] == 0.0
            assert opt["exact_optimum_err_median_second_half"] == opt["pos_err_median_second_half"]
            reached = (
                opt["pos_err_median_second_half"]
                <= REACH_FRACTION * (opt["model_err_median_second_half"])
            )
            assert opt["exact_reaches_path"] == float(reached)
            for sv in SWEEP_SOLVERS:
                r = summary["runs"][f"sweep-{a}-{sv}-k{k:g}"]["metrics"]
                assert r["failed"] in (0.0, 1.0)
                assert r["failure_limit"] == pytest.approx(
                    params["fail_fraction"] * r["model_err_median_second_half"], rel=1e-12
                )
                assert r["failed"] == float(
                    r["pos_err_excess_median_second_half"] > r["failure_limit"]
                    or summary["runs"][f"sweep-{a}-{sv}-k{k:g}"]["status"] == "diverged"
                )
                for key in ("exact_reaches_path", "min_re_eig_JtJ_reached"):
                    assert r[key] == opt[key], (a, sv, k, key)
            # the sign diagnostic at the optimum's joints, recomputed with numpy
            model, exact = result.extra["paths"][a]["model"], result.extra["paths"][a]["exact"](k)
            q = result.extra["optimum_q"][a, k]
            lam = [
                np.linalg.eigvals(np.asarray(model.jacobian(qi)).T @ np.asarray(exact.jacobian(qi)))
                for qi in q
            ]
            ref = min(np.min(v.real) / np.max(np.abs(v)) for v in lam)
            assert opt["min_re_eig_JtJ_reached"] == pytest.approx(ref, rel=1e-6, abs=1e-12)
        # at the thesis's mismatch the exact arm follows the whole path (the optimum is exact)
        assert summary["runs"][f"sweep-{a}-lm-exact-k1"]["metrics"]["pos_err_max"] < 1e-6
        # the adaptive claim's test point: the smallest scale where the exact arm reaches the
        # path and plain FPT-Jᵀ fails
        m = {name: r["metrics"] for name, r in summary["runs"].items()}
        test = [
            k
            for k in sweep
            if m[f"sweep-{a}-lm-exact-k{k:g}"]["exact_reaches_path"]
            and m[f"sweep-{a}-fpt-jt-k{k:g}"]["failed"]
        ]
        c = claims[f"adaptive-at-failure-mismatch-{a}"]
        if not test:
            assert c["measured"] is None and "fails at no sweep scale" in c["note"]
        else:
            kt = test[0]
            best = min(
                m[f"sweep-{a}-{sv}-k{kt:g}"]["pos_err_excess_median_second_half"]
                for sv in ("adaptive", "adaptive-R3")
            )
            limit = m[f"sweep-{a}-fpt-jt-k{kt:g}"]["failure_limit"]
            assert c["measured"] == pytest.approx(best / limit, rel=1e-12)
            assert f"test point k={kt:g}" in c["note"]
    for fig in summary["figures"]:
        assert (out / fig["file"]).stat().st_size > 0


def test_quick_run_computes_every_claim(quick):
    out, summary, result, params = quick
    assert summary["quick"] is True
    assert len(result.extra["s"]) == 101
    assert list(result.extra["paths"]) == ["panda"]
    _check(out, summary, result, params, ["panda"])


def test_path_ends_at_a_singular_configuration(quick):
    """singular_end finds σ_min(J̌) ≈ 0 on the Panda (the stretched elbow, joint 4), and the
    nominal line passes through the model's pose there (independent: FK of the model)."""
    _, _, result, _ = quick
    path = result.extra["paths"]["panda"]
    start = sigma_min(panda(), path["q_a"])[0]
    assert path["sigma_min_q_b"] < 1e-6 * start
    assert path["singular_joint"] == 3
    P = panda()
    x = nominal_path(P, path["q_a"], path["q_b"], np.array([0.0, 1.0 / 1.05]), 0.05)
    np.testing.assert_allclose(x[0], np.asarray(P.output(path["q_a"])), atol=1e-12)
    np.testing.assert_allclose(x[1], np.asarray(P.output(path["q_b"])), atol=1e-12)


def test_singular_end_on_a_planar_arm():
    """Independent reference: a planar 2-link arm (L1 = L2 = 1) written as a 12-row chain is
    singular at q2 = 0 (det J = L1·L2·sin q2); from q = (0.3, 1.2) the rule finds q2 ≈ 0."""
    from banach.kinematics import planar_2dof

    q_b, j = singular_end(planar_2dof(1.0, 1.0), np.array([0.3, 1.2]))
    assert j == 1 and abs(q_b[1]) < 1e-6 and q_b[0] == 0.3


def test_mismatch_scales_the_calibration_error():
    """k = 0 is the model itself; the error grows with k (axes rotated by k × Table 4.1)."""
    P = panda()
    q = np.array([0.1, -0.5, 0.2, -2.0, 0.3, 1.4, 0.6])
    p0 = np.asarray(P.position(q))
    np.testing.assert_allclose(np.asarray(chain_mismatch(P, 0.0).position(q)), p0, atol=1e-15)
    e = [np.linalg.norm(np.asarray(chain_mismatch(P, k).position(q)) - p0) for k in (0.5, 1, 2)]
    assert 0 < e[0] < e[1] < e[2]


# ------------------------------------------------------------------------------------------
# bad input: exit 2 with a one-line message naming the problem
# ------------------------------------------------------------------------------------------

FLOATING = """<?xml version="1.0"?>
<robot name="floaty">
  <link name="base"/><link name="a"/><link name="b"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="a"/>
    <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <joint name="j2" type="floating"><parent link="a"/><child link="b"/></joint>
</robot>
"""


def _cli(tmp_path, *sets):
    from banach.cli import cli

    args = ["run", "ik-compare", "--quick", "--out", str(tmp_path / "out")]
    for s in sets:
        args += ["--set", s]
    return CliRunner().invoke(cli, args, catch_exceptions=False)


@pytest.mark.parametrize(
    "case",
    [
        "malformed",
        "unsupported",
        "not-serial",
        "missing-file",
        "q_end",
        "F_pose",
        "W_joint",
        "R_a",
    ],
)
def test_bad_input_exit_2(tmp_path, case):
    f = tmp_path / "robot.urdf"
    if case == "malformed":
        f.write_text("<robot name='x'><link name='a'>")
        sets, words = (f"urdf={f}", "base=a", "tip=a"), ("malformed", "robot.urdf")
    elif case == "unsupported":
        f.write_text(FLOATING)
        sets, words = (f"urdf={f}", "base=base", "tip=b"), ("floating", "j2")
    elif case == "not-serial":  # the tip is on another branch than the base
        sets, words = ("base=panda_leftfinger", "tip=panda_link8"), ("no serial chain",)
    elif case == "missing-file":
        sets, words = (f"urdf={tmp_path / 'nope.urdf'}",), ("not found",)
    elif case == "q_end":  # a target (path end) of the wrong shape
        sets, words = ("q_end=0.1,0.2",), ("q_end", "7 finite joint values")
    elif case == "F_pose":
        sets, words = ("F_pose=0",), ("F_pose", "(0, 1]")
    elif case == "W_joint":
        sets, words = ("W_joint=1.5",), ("W_joint", "(0, 1]")
    else:
        sets, words = ("R_a=1",), ("R_a", "> 1")
    r = _cli(tmp_path, *sets)
    assert r.exit_code == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "out").exists()


def test_bad_input_through_the_real_command_line(tmp_path):
    """The console script itself (a subprocess): a wrong-shape target exits 2, one line."""
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "banach",
            "run",
            "ik-compare",
            "--quick",
            "--out",
            str(tmp_path / "o"),
            "--set",
            "q_start=1,2,3",
        ],
        check=False,
        capture_output=True,
        text=True,
        env=dict(os.environ),
    )
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "q_start" in r.stderr


def test_halve_dt_halves_the_s_step():
    """The Δt/2 check (thesis §1.3): for IK the s step halves; n_first doubles (same s stretch),
    nothing else moves."""
    p = EXPERIMENT.defaults()
    half = EXPERIMENT.halve_dt(p)
    changed = {k: half[k] for k in half if half[k] != p[k]}
    assert changed == {"points": 801, "n_first": 20}
    assert EXPERIMENT.step_size(half) == pytest.approx(EXPERIMENT.step_size(p) / 2)
    # quick mode keeps a quarter of the intervals, so it halves too (101 -> 201 points)
    assert (half["points"] - 1) // 4 + 1 == 201


def test_resolve_rejects_bad_sweep():
    with pytest.raises(BadInput, match="sweep"):
        EXPERIMENT.resolve({"sweep": "1,x"})


@pytest.mark.slow
def test_full_run_claims(tmp_path_factory):
    out, summary, result, params = _run(tmp_path_factory, False)
    assert summary["quick"] is False
    assert len(result.extra["s"]) == 401
    assert list(result.extra["paths"]) == ["8axis", "panda"]
    _check(out, summary, result, params, ["8axis", "panda"])


def test_step_bound_against_phi_atanh():
    """Independent: the sup of |φ_atanh(ξ) − ξ*| over a wide grid is atanh(1/2) + ξ* < 0.81."""
    from banach.fpt import phi_atanh

    xi = np.linspace(-40.0, 40.0, 200001)
    d = np.abs(np.asarray(phi_atanh(xi)) - phi_atanh.xi_star)
    assert step_bound() == pytest.approx(d.max(), abs=1e-12)
    assert step_bound() < 0.81
