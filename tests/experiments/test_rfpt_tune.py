"""rfpt-tune: the quick run computes every claim from its runs; the claims are recomputed here
from the written data (histories and held-out scores).

The quick run (8 training and 16 held-out scenarios, 25 evaluations per optimiser) is part of
`make test`.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import xarray as xr

import banach  # noqa: F401  (x64)
from banach.experiments import BadInput, get
from banach.experiments.base import NullProgress
from banach.experiments.rfpt_tune import FRACTION, RUNS
from banach.results import write_experiment
from banach.tune import THESIS, sample_scenarios

pytest.importorskip("optuna")


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    exp = get("rfpt-tune")
    params = exp.resolve({})
    out = tmp_path_factory.mktemp("rfpt-tune") / "quick"
    result = exp.run(params, True, NullProgress())
    summary = write_experiment(out, exp, params, True, result, force=False)
    return exp, params, out, summary, result


def test_every_run_and_claim_was_computed(quick):
    exp, params, out, summary, _ = quick
    assert exp.plan(params) == list(RUNS)
    for name in RUNS:
        assert summary["runs"][name]["status"] == "ok"
        with xr.open_dataset(out / f"{name}.nc", engine="scipy") as ds:
            assert ds.sizes["scenario"] == 16
            assert all("units" in ds[v].attrs for v in ds.variables)
            if name != "thesis":
                assert ds.sizes["evaluation"] == 25
    assert {c["id"] for c in summary["claims"]} == {
        "gradient-reaches-blackbox-best-in-a-fifth",
        "tuned-beats-thesis-heldout",
        "gradient-matches-central-differences",
    }
    for c in summary["claims"]:
        assert c["kind"] == "check"
        assert c["measured"] is not None and math.isfinite(c["measured"]), c
    assert [f["file"] for f in summary["figures"]] == ["tuning.png"]
    assert (out / "tuning.png").stat().st_size > 10_000


def test_claims_are_recomputed_from_the_written_data(quick):
    exp, params, out, summary, _ = quick
    data = {n: xr.load_dataset(out / f"{n}.nc", engine="scipy") for n in RUNS}
    measured = {c["id"]: c["measured"] for c in summary["claims"]}
    box_best = float(data["blackbox"]["train_loss"].min())
    grad_best = np.minimum.accumulate(data["gradient"]["train_loss"].values)
    hit = np.flatnonzero(grad_best <= box_best)
    fraction = (hit[0] + 1) / 25 if hit.size else 1.0
    assert measured["gradient-reaches-blackbox-best-in-a-fifth"] == pytest.approx(fraction)
    ratio = float(data["gradient"]["heldout_loss"].mean() / data["thesis"]["heldout_loss"].mean())
    assert measured["tuned-beats-thesis-heldout"] == pytest.approx(ratio)
    holds = {c["id"]: c["holds"] for c in summary["claims"]}
    assert holds["gradient-reaches-blackbox-best-in-a-fifth"] == (fraction <= FRACTION)
    assert holds["gradient-matches-central-differences"]


def test_both_optimisers_start_at_the_thesis_and_score_the_same_scenarios(quick):
    _, params, out, _, result = quick
    for name in ("gradient", "blackbox"):
        ds = xr.load_dataset(out / f"{name}.nc", engine="scipy")
        assert float(ds["A_c_tried"][0]) == pytest.approx(THESIS["A_c"], rel=1e-12)
        assert float(ds["Lambda_tried"][0]) == pytest.approx(THESIS["Lambda"], rel=1e-12)
        lo, hi = params["Lambda_low"], params["Lambda_high"]
        assert np.all((ds["Lambda_tried"] >= lo * (1 - 1e-12)) & (ds["Lambda_tried"] <= hi * 1.001))
    heldout = sample_scenarios(16, params["heldout_seed"])
    ds = xr.load_dataset(out / "thesis.nc", engine="scipy")
    np.testing.assert_allclose(ds["d_ratio"], heldout.d_ratio)
    # the training set is not the held-out set
    assert not np.allclose(sample_scenarios(8, params["train_seed"]).d_ratio, heldout.d_ratio[:8])
    assert result.runs["thesis"].metrics["heldout_ratio"] == 1.0


@pytest.mark.parametrize(
    "overrides, words",
    [
        ({"A_c_low": 1e-3}, "A_c_high"),
        ({"Lambda_high": 10.0}, "thesis's Lambda"),
        ({"sampler": "grid"}, "sampler"),
        ({"max_error": 0.5}, "max_error"),
        ({"evaluations": 2}, "evaluations"),
    ],
)
def test_bad_parameters(overrides, words):
    with pytest.raises(BadInput, match=words):
        get("rfpt-tune").resolve(overrides)
