"""lti-rhc (thesis §2.3.1): the experiment's claims are computed from a run, never typed in.

The quick run (0.5 s simulated) is part of `make test`; the full run is `make test-full`.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import xarray as xr

import banach  # noqa: F401  (x64)
from banach.experiments import get
from banach.experiments.base import NullProgress
from banach.results import write_experiment

#: claims the issue's probes found reachable with the thesis's parameters
EXPECTED_TO_HOLD = (
    "adaptive-beats-classic-under",
    "adaptive-beats-classic-over",
    "classic-error-grows-within-horizon-under",
    "classic-error-grows-within-horizon-over",
    "rfpt-robust-to-Kc-Ac",
)


def _run(tmp_path_factory, quick):
    exp = get("lti-rhc")
    params = exp.resolve({})
    out = tmp_path_factory.mktemp("lti") / ("quick" if quick else "full")
    result = exp.run(params, quick, NullProgress())
    summary = write_experiment(out, exp, params, quick, result, force=False)
    return out, summary, result


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    return _run(tmp_path_factory, True)


def _check(out, summary, result):
    assert summary["experiment"] == "lti-rhc"
    runs = summary["runs"]
    for name in (
        "classic-under",
        "adaptive-under",
        "classic-over",
        "adaptive-over",
        "adaptive-under-Kc1e2",
        "adaptive-under-Kc1e3",
    ):
        assert runs[name]["status"] == "ok"
        assert (out / f"{name}.nc").exists()
    # every claim was computed
    for c in summary["claims"]:
        assert c["measured"] is not None and math.isfinite(c["measured"]), c
        assert c["holds"] is not None, c
    holds = {c["id"]: c["holds"] for c in summary["claims"]}
    for cid in EXPECTED_TO_HOLD:
        assert holds[cid], (cid, [c for c in summary["claims"] if c["id"] == cid])
    # the measured value is the ratio of the run metrics it claims to be
    m = {k: r.metrics for k, r in result.runs.items()}
    ratio = m["classic-under"]["rms_opt"] / m["adaptive-under"]["rms_opt"]
    claim = next(c for c in summary["claims"] if c["id"] == "adaptive-beats-classic-under")
    assert claim["measured"] == pytest.approx(ratio, rel=1e-12)
    # the optimiser really optimised every horizon
    for name, r in m.items():
        assert r["solver_optimal_fraction"] == 1.0, name
        assert r["solver_constraint_residual_max"] < 1e-12, name
    for fig in summary["figures"]:
        assert (out / fig["file"]).stat().st_size > 10_000
    assert {f["thesis_figure"] for f in summary["figures"]} >= {
        "2.11",
        "2.12",
        "2.13",
        "2.14",
        "2.15",
    }


def test_quick_run_computes_every_claim(quick):
    out, summary, result = quick
    assert summary["quick"] is True
    _check(out, summary, result)


def test_netcdf_contract(quick):
    out, _, _ = quick
    ds = xr.open_dataset(out / "adaptive-under.nc")
    for var in ("x_ref", "x_opt", "x", "u", "xd1_des", "xd1_def", "xd1_real", "grad_norm"):
        assert var in ds and "units" in ds[var].attrs
    assert ds["t"].attrs["units"] == "s"
    assert not np.isnan(ds["x"]).any()
    classic = xr.open_dataset(out / "classic-under.nc")
    assert "xd1_des" not in classic
    # the realised derivative tracks the desired one better than the deformed value does
    late = ds["t"] > ds["t"][len(ds["t"]) // 4]
    err_real = np.abs(ds["xd1_real"] - ds["xd1_des"])[late].median()
    err_def = np.abs(ds["xd1_def"] - ds["xd1_des"])[late].median()
    assert err_real < 0.2 * err_def


@pytest.mark.slow
def test_full_run_claims(tmp_path_factory):
    out, summary, result = _run(tmp_path_factory, False)
    assert summary["quick"] is False
    _check(out, summary, result)
    print(json.dumps([(c["id"], c["measured"], c["holds"]) for c in summary["claims"]], indent=1))
