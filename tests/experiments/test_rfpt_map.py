"""rfpt-map: the convergence map's claims are computed from its loops, its predictions from the
RFPT's derivative; both are checked here against independent computations.

The quick run (12 x 12 gains x 7 model errors = 1008 closed loops) is part of `make test`.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import xarray as xr

import banach  # noqa: F401  (x64)
from banach.experiments import BadInput, get
from banach.experiments.base import NullProgress
from banach.experiments.rfpt_map import nominal, predict, run_name
from banach.fpt import rfpt_contraction_factor
from banach.results import write_experiment
from banach.sweep import rfpt_lti_tracking

EXPECTED_TO_HOLD = (
    "contraction-predicts-divergence",
    "moving-target-predicts-convergence",
    "repulsive-fixed-point-never-converges",
)


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    exp = get("rfpt-map")
    params = exp.resolve({})
    out = tmp_path_factory.mktemp("rfpt-map") / "quick"
    result = exp.run(params, True, NullProgress())
    summary = write_experiment(out, exp, params, True, result, force=False)
    return exp, params, out, summary, result


def test_every_loop_ran_and_every_claim_was_computed(quick):
    exp, params, out, summary, result = quick
    names = exp.plan(params)
    assert names == [run_name(m) for m in (0.5, 0.67, 0.8, 1.0, 1.25, 1.5, 2.0)]
    assert result.extra["loops"] == 7 * 12 * 12
    for name in names:
        assert summary["runs"][name]["status"] == "ok"
        with xr.open_dataset(out / f"{name}.nc", engine="scipy") as ds:
            assert dict(ds.sizes) == {"K_c": 12, "A_c": 12}
            assert all("units" in ds[v].attrs for v in ds.variables)
    holds = {c["id"]: c["holds"] for c in summary["claims"]}
    for c in summary["claims"]:
        assert c["measured"] is not None and math.isfinite(c["measured"]), c
    for cid in EXPECTED_TO_HOLD:
        assert holds[cid], [c for c in summary["claims"] if c["id"] == cid]
    files = {f["file"] for f in summary["figures"]}
    assert files == {"convergence_map.png", "residual_prediction.png"}
    for f in files:
        assert (out / f).stat().st_size > 10_000


def test_claims_are_the_agreement_counted_from_the_written_maps(quick):
    exp, params, out, summary, _ = quick
    tol = params["residual_tol"]
    agree = {"bounded": 0, "contraction": 0, "moving": 0}
    n = expanding = expanding_converged = 0
    for name in exp.plan(params):
        with xr.open_dataset(out / f"{name}.nc", engine="scipy") as ds:
            diverged = ds["diverged"].values == 1
            converged = ~diverged & (ds["late_residual"].values <= tol)
            np.testing.assert_array_equal(converged, ds["converged"].values == 1)
            contractive = ds["contraction"].values < 1
            agree["bounded"] += np.sum(contractive == ~diverged)
            agree["contraction"] += np.sum(contractive == converged)
            agree["moving"] += np.sum((ds["predicted_converged"].values == 1) == converged)
            n += diverged.size
            expanding += np.sum(~contractive)
            expanding_converged += np.sum(~contractive & converged)
    measured = {c["id"]: c["measured"] for c in summary["claims"]}
    assert measured["contraction-predicts-divergence"] == pytest.approx(agree["bounded"] / n)
    assert measured["contraction-predicts-convergence"] == pytest.approx(agree["contraction"] / n)
    assert measured["moving-target-predicts-convergence"] == pytest.approx(agree["moving"] / n)
    assert measured["repulsive-fixed-point-never-converges"] == pytest.approx(
        expanding_converged / expanding
    )


def test_the_map_holds_the_sweep_targets_own_loops(quick):
    """Grid points rerun one by one through the target: the map's values (vmap) agree to round-off
    where the fixed point attracts; where it repels, the oscillation is chaotic or diverges and
    round-off grows, so there only the diverged flag is compared."""
    exp, params, out, _, _ = quick
    p = {k: params[k] for k in ("dt", "duration", "Lambda", "c", "d", "amp", "omega", "B_c")}
    compared = 0
    for name, me in ((run_name(0.5), 0.5), (run_name(2.0), 2.0)):
        with xr.open_dataset(out / f"{name}.nc", engine="scipy") as ds:
            for i, j in ((0, 0), (5, 7), (7, 5), (11, 11), (3, 10), (8, 2)):
                K, A = float(ds["K_c"][i]), float(ds["A_c"][j])
                point = {"K_c": K, "A_c": A, "model_error": me, "max_error": params["max_error"]}
                one = rfpt_lti_tracking({**p, **point})
                assert float(ds["diverged"].values[i, j]) == one["diverged"], point
                if ds["contraction"].values[i, j] >= 1:
                    continue
                compared += 1
                for m in ("late_residual", "rms_error", "late_error"):
                    v = float(ds[m].values[i, j])
                    if math.isnan(one[m]):
                        assert math.isnan(v)
                    else:
                        assert v == pytest.approx(one[m], rel=1e-10), (m, point)
    assert compared >= 4


def test_the_predicted_contraction_is_the_worst_rfpt_factor_along_the_nominal():
    """predict() takes max |G'| at the extremes of r* (G' is affine in it); here G' at every
    step of the nominal, by banach.fpt.rfpt_contraction_factor."""
    p = get("rfpt-map").resolve({})
    x, xd = nominal(p)
    A, K = np.geomspace(1e-6, 1e-1, 9), np.geomspace(1e1, 1e5, 9)
    for me in (0.5, 1.0, 2.0):
        got = predict(p, me, A[None, :], K[:, None])
        r_star = me * (xd + p["c"] * x[:-1]) - p["c"] * x[:-1]
        full = rfpt_contraction_factor(
            K[:, None, None], p["B_c"], A[None, :, None], 1 / me, r_star[None, None, :]
        )
        np.testing.assert_allclose(got["contraction"], np.abs(full).max(axis=-1), rtol=1e-14)
        assert np.array_equal(got["predicted_contractive"], np.abs(full).max(axis=-1) < 1)
        # the analytic boundary at K_c >> r*: B_c·A_c·K_c/model_error = -2
        far = got["contraction"][-1]  # K_c = 1e5
        np.testing.assert_allclose(far, np.abs(1 - A * 1e5 / me), rtol=1e-3)  # r* ~ 1e-5 K_c
    # h_0 = 0 and no drift for a perfect model: the lag is |G'|·RMS(Δẋ_des)/(1 − G')
    got = predict(p, 1.0, np.array([1e-4]), np.array([1e4]))
    late = xd.shape[0] - xd.shape[0] // 4
    step = np.sqrt(np.mean(np.diff(xd)[late:] ** 2))
    G = got["G"][0]
    assert got["transient"][0] == 0.0
    assert got["lag"][0] == pytest.approx(abs(G) * step / (1 - G), rel=1e-12)


@pytest.mark.parametrize(
    "override, culprit",
    [
        ({"model_errors": "0,1"}, "parameter model_errors='0,1'"),
        ({"model_errors": "1,1"}, "parameter model_errors='1,1'"),
        ({"A_c_high": 1e-7}, "parameter A_c_high=1e-07: must exceed A_c_low=1e-06"),
        ({"duration": 0.01, "dt": 0.005}, "parameter duration=0.01: must be at least 8 steps"),
        ({"n_A": 1}, "parameter n_A=1"),
    ],
)
def test_bad_parameters_are_refused_naming_them(override, culprit):
    with pytest.raises(BadInput, match=culprit.replace("(", r"\(").replace(".", r"\.")):
        get("rfpt-map").resolve(override)


@pytest.mark.parametrize(
    "args, culprit",
    [
        ((0.0, 1e-4, 1e4), "model_error=0.0"),
        ((float("nan"), 1e-4, 1e4), "model_error=nan"),
        ((1.0, -1e-4, 1e4), "A_c="),
        ((1.0, 1e-4, np.inf), "K_c="),
    ],
)
def test_predict_refuses_bad_arguments_naming_them(args, culprit):
    p = get("rfpt-map").resolve({})
    with pytest.raises(ValueError, match=f"predict: {culprit}"):
        predict(p, *args)
