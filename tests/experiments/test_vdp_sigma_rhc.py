"""vdp-sigma-rhc (thesis §3.7, Figs 3.14–3.19): every claim computed from a run, never typed in.

The quick run (1 s simulated) is part of `make test`; the full run (10 s) is `make test-full`.
Claims that do not reproduce here (docs/decisions.md) are only asserted to be computed.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import xarray as xr

import banach  # noqa: F401  (x64)
from banach.experiments.base import NullProgress
from banach.experiments.vdp_sigma_rhc import EXPERIMENT
from banach.results import write_experiment

RUNS = (
    "sigma-ax1.01",
    "sigma-ax1.8",
    "sigma-ax2",
    "sigma-ax6",
    "sigma-ax6-G24",
    "jt-ax2",
    "sigma-ax6-model-derivative",
)
EXPECTED_TO_HOLD = (
    "ax6-within-A_x",
    "ax6-no-sigma-changes",
    "G24-reduces-grad-more",
    "jt-lower-final-grad-than-sigma-ax2",
    "jt-lower-rms-than-sigma-ax2",
)
#: computed, not reached: x_opt stays below A_x, where a smaller alpha_x pulls harder
MEASURED_ONLY = (
    "max-deviation-nonincreasing-in-alpha",
    "ax-below-6-exceed-A_x",
    "G24-per-component-rms-not-larger",
)


def _run(tmp_path_factory, quick):
    params = EXPERIMENT.resolve({})
    out = tmp_path_factory.mktemp("vdp-sigma") / ("quick" if quick else "full")
    result = EXPERIMENT.run(params, quick, NullProgress())
    summary = write_experiment(out, EXPERIMENT, params, quick, result, force=False)
    return out, summary, result


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    return _run(tmp_path_factory, True)


def _check(out, summary, result):
    runs = summary["runs"]
    assert set(runs) == set(RUNS)
    for name in RUNS:
        assert runs[name]["status"] == "ok", (name, runs[name])
        assert (out / f"{name}.nc").exists()
    ids = [c["id"] for c in summary["claims"]]
    assert sorted(ids) == sorted(EXPECTED_TO_HOLD + MEASURED_ONLY)
    for c in summary["claims"]:
        assert c["measured"] is not None and math.isfinite(c["measured"]), c
        assert c["holds"] is not None, c
    holds = {c["id"]: c["holds"] for c in summary["claims"]}
    for cid in EXPECTED_TO_HOLD:
        assert holds[cid], [c for c in summary["claims"] if c["id"] == cid]
    m = {k: r.metrics for k, r in result.runs.items()}
    c = {c["id"]: c for c in summary["claims"]}
    assert c["jt-lower-rms-than-sigma-ax2"]["measured"] == pytest.approx(
        m["sigma-ax2"]["nominal_opt_rms"] / m["jt-ax2"]["nominal_opt_rms"], rel=1e-12
    )
    assert c["ax6-within-A_x"]["measured"] == m["sigma-ax6"]["nominal_opt_max"]
    # the sigma runs count their sign changes; the J^T run has none by construction
    assert m["jt-ax2"]["sigma_changes_total"] == 0
    assert m["sigma-ax6-model-derivative"]["sigma_changes_total"] > 0
    # the G = 24 run has about twice the horizon's variables and fewer horizons
    assert m["sigma-ax6-G24"]["horizons"] < m["sigma-ax6"]["horizons"]
    for name in RUNS:
        assert m[name]["reference_optimal_fraction"] == 1.0
    for fig in summary["figures"]:
        assert (out / fig["file"]).stat().st_size > 10_000
    assert {f["thesis_figure"] for f in summary["figures"]} >= set(EXPERIMENT.thesis_figures)


def test_quick_run_computes_every_claim(quick):
    out, summary, result = quick
    assert summary["quick"] is True
    _check(out, summary, result)


def test_netcdf_contract(quick):
    out, _, _ = quick
    for name in RUNS:
        ds = xr.open_dataset(out / f"{name}.nc")
        for var in (
            "x_ref",
            "x_opt",
            "x",
            "u",
            "xd2_des",
            "xd2_def",
            "xd2_real",
            "grad_norm",
            "constraint_residual",
            "cost",
            "sigma_changes",
            "eig_min",
            "eig_max",
        ):
            assert var in ds and "units" in ds[var].attrs, (name, var)
        assert ds.sizes["iteration"] == 13
        assert ds.sizes["node"] == (22 if name.endswith("G24") else 10)
        for var in ds.data_vars:
            assert not np.isnan(ds[var].values).any(), (name, var)
        # the Hessian of the auxiliary function is indefinite (a saddle in the multipliers)
        assert (ds["eig_min"] < 0).all() and (ds["eig_max"] > 0).all()


@pytest.mark.slow
def test_full_run_claims(tmp_path_factory):
    out, summary, result = _run(tmp_path_factory, False)
    assert summary["quick"] is False
    _check(out, summary, result)
    print(json.dumps([(c["id"], c["measured"], c["holds"]) for c in summary["claims"]], indent=1))
