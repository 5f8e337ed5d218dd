"""ik-8axis (thesis §4.2, Figs 4.3–4.10): every claim computed from a run, never typed in.

The quick run (s in [0, 0.25], 251 points) is part of `make test`; the full run is `make test-full`.
The three claims hold with the thesis's R_a = 100, λ_a = 5e-4 in quick and full mode (measured).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np
import pytest
import xarray as xr

import banach  # noqa: F401  (x64)
from banach.experiments import get, register, unregister
from banach.experiments.base import BadInput, NullProgress
from banach.experiments.ik_8axis import EXPERIMENT, RUNS
from banach.results import write_experiment

EXPECTED_TO_HOLD = (
    "initial-error-relaxes",
    "pose-half-degrades-orientation",
    "small-W-blocks-q7-q8",
)


def _run(tmp_path_factory, quick):
    register(EXPERIMENT)
    try:
        exp = get("ik-8axis")  # through the registry
    finally:
        unregister("ik-8axis")
    params = exp.resolve({})
    out = tmp_path_factory.mktemp("ik8") / ("quick" if quick else "full")
    result = exp.run(params, quick, NullProgress())
    summary = write_experiment(out, exp, params, quick, result, force=False)
    return out, summary, result


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    return _run(tmp_path_factory, True)


def _check(out, summary, result):
    assert summary["experiment"] == "ik-8axis"
    for name in RUNS:
        assert summary["runs"][name]["status"] == "ok"
        assert (out / f"{name}.nc").exists()
    for c in summary["claims"]:
        assert c["measured"] is not None and math.isfinite(c["measured"]), c
        assert c["holds"] is not None, c
    holds = {c["id"]: c["holds"] for c in summary["claims"]}
    assert set(holds) == set(EXPECTED_TO_HOLD)
    for cid in EXPECTED_TO_HOLD:
        assert holds[cid], [c for c in summary["claims"] if c["id"] == cid]
    # the measured value is what the claim says it is
    m = {k: r.metrics for k, r in result.runs.items()}
    c = next(c for c in summary["claims"] if c["id"] == "initial-error-relaxes")
    assert c["measured"] == pytest.approx(
        m["identity"]["pos_err_at_s_relax"] / m["identity"]["pos_err_s0"], rel=1e-12
    )
    q_i, q_b = result.extra["raw"]["identity"]["q"], result.extra["raw"]["block-q7q8"]["q"]
    c = next(c for c in summary["claims"] if c["id"] == "small-W-blocks-q7-q8")
    assert c["measured"] == pytest.approx(
        np.max(np.ptp(q_b[:, 6:8], axis=0) / np.ptp(q_i[:, 6:8], axis=0)), rel=1e-12
    )
    # the nominal moves q1 only, so X3 of the nominal tool point is constant
    x_nom = result.extra["x_nom"]
    assert np.ptp(x_nom[:, 11]) < 1e-12
    for fig in summary["figures"]:
        assert (out / fig["file"]).stat().st_size > 0
    assert {f["thesis_figure"] for f in summary["figures"]} >= {
        "4.3",
        "4.4",
        "4.5",
        "4.6",
        "4.7",
        "4.8",
        "4.9",
        "4.10",
    }


def test_quick_run_computes_every_claim(quick):
    out, summary, result = quick
    assert summary["quick"] is True
    assert len(result.extra["s"]) == 251
    _check(out, summary, result)


def test_netcdf_contract(quick):
    out, _, _ = quick
    ds = xr.open_dataset(out / "identity.nc")
    for var in (
        "q",
        "q_nominal",
        "x_nom",
        "x",
        "pos_err",
        "ori_err",
        "joint_step",
        "inner_iterations",
        "sigma_changes",
        "rotation_angle",
    ):
        assert var in ds, var
    for name in list(ds.data_vars) + list(ds.coords):
        assert "units" in ds[name].attrs, name
    assert ds["pos_err"].attrs["units"] == "m" and ds["ori_err"].attrs["units"] == "rad"
    assert ds["q"].dims == ("s", "joint") and ds["x"].dims == ("s", "row")
    assert ds.sizes["row"] == 12 and ds.sizes["joint"] == 8
    assert not np.isnan(ds["x"]).any()
    # thesis schedule: 60 inner steps for the first 10 points, then 10
    it = ds["inner_iterations"].values
    assert (it[:10] == 60).all() and (it[10:] == 10).all()


def test_bad_input_names_the_parameter():
    with pytest.raises(BadInput, match="q_ini"):
        EXPERIMENT.resolve({"q_ini": "1,2,3"})
    with pytest.raises(BadInput, match="W_block"):
        EXPERIMENT.resolve({"W_block": "0"})


def test_cli_through_extra_experiments(tmp_path):
    """The registry route of the brief: BANACH_EXTRA_EXPERIMENTS + `banach run --quick`
    (here with a bad --set, which must exit 2 with a message, not run)."""
    env = dict(os.environ, BANACH_EXTRA_EXPERIMENTS="banach.experiments.ik_8axis")
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "banach",
            "run",
            "ik-8axis",
            "--quick",
            "--out",
            str(tmp_path / "o"),
            "--set",
            "R_a=0.5",
        ],
        check=False,
        env=env,
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2, r.stderr
    assert "R_a" in r.stderr + r.stdout


@pytest.mark.slow
def test_full_run_claims(tmp_path_factory):
    out, summary, result = _run(tmp_path_factory, False)
    assert summary["quick"] is False
    assert len(result.extra["s"]) == 1001
    _check(out, summary, result)
