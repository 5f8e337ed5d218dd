"""t1dm-rhc (thesis §2.2): every run, the clinical metrics, the claims, the cohort, bad input.

The quick run (600 min simulated, 8 patients in the cohort) is part of `make test`; the full
run's asserted claims are `make test-full`.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import xarray as xr

import banach  # noqa: F401  (x64)
from banach import clinical
from banach.cli import main
from banach.experiments import BadInput, get
from banach.experiments.base import NullProgress
from banach.integrate import simulate_open_loop
from banach.models.t1dm import STATE_NAMES, T1DM, Meals
from banach.results import write_experiment

RUNS = (
    "scenario1",
    "scenario2",
    "scenario1-unannounced",
    "scenario2-unannounced",
    "scenario1-long",
    "scenario2-long",
    "scenario1-long-unannounced",
    "scenario2-long-unannounced",
    "scenario1-literal",
    "scenario1-literal-dL",
    "scenario2-literal",
    "scenario2-literal-dL",
)
#: the issue's asserted claims (long prediction, announced meals); pre-meal 90 ± 10 of scenario 2
#: does not hold (measured 11.6: the announced controller lowers G to ≈ 78 before each meal)
ASSERTED = (
    "scenario1-long-no-hypoglycaemia",
    "scenario1-long-in-range",
    "scenario1-long-premeal-90",
    "scenario2-long-no-hypoglycaemia",
    "scenario2-long-in-range",
)


def _run(tmp_path_factory, quick, **overrides):
    exp = get("t1dm-rhc")
    params = exp.resolve(overrides)
    out = tmp_path_factory.mktemp("t1dm") / ("quick" if quick else "full")
    result = exp.run(params, quick, NullProgress())
    summary = write_experiment(out, exp, params, quick, result, force=False)
    return out, summary, result, params


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    return _run(tmp_path_factory, True, cohort=8, seed=3)


def _check(out, summary, result, params):
    assert set(summary["runs"]) == set(RUNS)
    for c in summary["claims"]:
        assert c["measured"] is not None and math.isfinite(c["measured"]), c
        assert c["holds"] is not None, c
    for name in RUNS:
        run = summary["runs"][name]
        assert run["status"] == "ok", name
        ds = xr.open_dataset(out / f"{name}.nc")
        for var in (*STATE_NAMES, "u", "d", "G_ref"):
            assert var in ds and "units" in ds[var].attrs, (name, var)
            assert np.all(np.isfinite(ds[var].values)), (name, var)
        assert ds["t"].attrs["units"] == "min"
        # the summary's metrics are the clinical metrics of the file's G and u
        m = run["metrics"]
        ref = clinical.glucose_metrics(ds["G"].values)
        for key in (
            "time_in_range_pct",
            "time_below_70_pct",
            "mean_G",
            "sd_G",
            "lbgi",
            "hbgi",
            "gmi_pct",
        ):
            assert m[key] == pytest.approx(ref[key], rel=1e-12, abs=1e-12), (name, key)
        assert m["total_insulin_U"] == pytest.approx(
            ds["u"].values.sum() * params["dt"] / 1000, rel=1e-12
        )
        # insulin within its bounds, every horizon solved
        assert np.all(ds["u"].values >= m["u_min"] - 1e-9) and np.all(
            ds["u"].values <= m["u_max"] + 1e-9
        )
        assert m["solver_optimal_fraction"] == 1.0, name
        ds.close()
    claims = {c["id"]: c for c in summary["claims"]}
    m = {k: r.metrics for k, r in result.runs.items()}
    assert claims["scenario1-long-no-hypoglycaemia"]["measured"] == m["scenario1-long"]["min_G"]
    assert claims["literal-map-hypoglycaemia"]["measured"] == m["scenario1-literal"]["min_G"]
    assert (
        claims["literal-map-hypoglycaemia-scenario2"]["measured"] == m["scenario2-literal"]["min_G"]
    )
    assert (
        claims["literal-map-dL-in-range-scenario2"]["measured"]
        == m["scenario2-literal-dL"]["time_in_range_pct"]
    )
    # the pre-meal profile recomputed from the files: G at the starts of meals 3-8 and the mean
    # insulin over the hour before each
    for name in ("scenario1-long", "scenario2-long"):
        ds = xr.open_dataset(out / f"{name}.nc")
        G, u, t = ds["G"].values, ds["u"].values, ds["t"].values
        starts = np.arange(params["meal_first"], t[-1], params["meal_period"])[2:8]
        if not len(starts):
            assert math.isnan(m[name]["premeal_G_min"]), name
            continue
        at = np.isin(t, starts)
        assert m[name]["premeal_G_min"] == pytest.approx(G[at].min(), rel=1e-12)
        assert m[name]["premeal_G_max"] == pytest.approx(G[at].max(), rel=1e-12)
        hour = np.any([(t > s - 60) & (t <= s) for s in starts], axis=0)
        assert m[name]["premeal_u_mean"] == pytest.approx(u[hour].mean(), rel=1e-12)
        assert m[name]["u_mean"] == pytest.approx(u.mean(), rel=1e-12)
        ds.close()


def test_quick_run(quick):
    out, summary, result, params = quick
    assert summary["quick"] is True
    _check(out, summary, result, params)
    figs = {f["file"]: f for f in summary["figures"]}
    assert {f["thesis_figure"] for f in figs.values()} >= {f"2.{i}" for i in range(1, 11)}
    for f in figs:
        assert (out / f).stat().st_size > 0


def test_quick_run_simulates_the_patient(quick):
    """The realised G of a run equals an independent open-loop simulation of the patient under
    the recorded insulin (explicit Euler, Δt = 1 min): the loop drives the model it says."""
    out, summary, result, params = quick
    ds = xr.open_dataset(out / "scenario2-long.nc")
    meals = Meals.periodic(
        params["s2_rate"],
        params["meal_duration"],
        params["meal_first"],
        params["meal_period"],
        3000.0,
    )
    patient = T1DM(meals=meals)
    x0, _ = patient.steady_state(np.asarray(params["G_0"]))
    xs = np.asarray(simulate_open_loop(patient, x0, ds["u"].values[:, None], params["dt"]))
    np.testing.assert_allclose(xs[1:, 4], ds["G"].values, rtol=1e-12)
    # the meal input in the file is d(t) over each step: 5 samples of 10 g/min per meal
    d = ds["d"].values
    assert d.sum() * params["dt"] == pytest.approx(
        10.0 * 5 * len(np.arange(60, ds["t"].values[-1], 240))
    )
    ds.close()


def test_quick_literal_map_and_dl_hypothesis(quick):
    """The thesis's literal map u_bias + tanh(v) (2.9) holds insulin in u_bias ± 1, whose resting
    glucose is below 70 (57.98 mg/dL at u = 10); with V_I in dL (×10) the scenarios' u_bias = 10 and
    50 mU/min rest at 100.9 and 75.9 mg/dL (the issue's numbers)."""
    _, summary, result, params = quick
    dl_patient = T1DM(V_I_per_kg=0.12 * params["V_I_factor"])
    assert float(dl_patient.resting_glucose(10.0)) == pytest.approx(100.9, abs=0.05)
    assert float(dl_patient.resting_glucose(50.0)) == pytest.approx(75.9, abs=0.05)
    for k, ub in ((1, 10.0), (2, 50.0)):
        lit = result.runs[f"scenario{k}-literal"].metrics
        dl = result.runs[f"scenario{k}-literal-dL"].metrics
        assert (lit["u_min"], lit["u_max"]) == (dl["u_min"], dl["u_max"]) == (ub - 1, ub + 1)
        assert lit["resting_G_at_lower"] < 70
        assert lit["resting_G_at_upper"] < lit["resting_G_at_lower"]
        assert dl["resting_G_at_lower"] == pytest.approx(
            float(dl_patient.resting_glucose(ub - 1)), rel=1e-12
        )
    # scenario 2, V_I in dL: the loop is inert — insulin held at u_bias - 1 the whole run (the
    # claim's note says what that means for Figs 2.6-2.10)
    dl2 = result.runs["scenario2-literal-dL"]
    np.testing.assert_array_equal(dl2.data["u"].values, 49.0)
    assert dl2.metrics["at_insulin_bound_pct"] == 100.0
    c = {c["id"]: c for c in summary["claims"]}
    assert "inert" in c["literal-map-dL-in-range-scenario2"]["note"]
    assert c["literal-map-hypoglycaemia-scenario2"]["kind"] == "measured"


def test_quick_cohort(quick):
    out, summary, result, params = quick
    block = summary["cohort"]
    assert block["n"] == 8 and block["seed"] == 3 and block["diverged"] == 0
    data = result.extra["cohort"]
    for name, s in block["metrics"].items():
        v = np.asarray(data["metrics"][name], dtype=float)
        assert s["median"] == pytest.approx(np.median(v), rel=1e-12)
        assert s["p5"] <= s["median"] <= s["p95"]
        assert s["worst"] == pytest.approx(
            v.min() if name in ("time_in_range_pct", "min_G") else v.max()
        )
    # the factors are the documented log-uniform draw
    exp = get("t1dm-rhc")
    f = exp.cohort_factors(8, 3)
    np.testing.assert_array_equal(f, data["factors"])
    assert np.all((f >= 0.7) & (f <= 1.3)) and f.shape == (8, 6)
    G = data["G"]
    assert G.shape == (8, 600) and np.all(np.isfinite(G))
    assert not np.allclose(G[0], G[1])  # patients differ
    assert (out / "cohort_glucose.png").exists()


def test_cohort_batch_equals_a_single_run(quick):
    """In the batched (vmap) cohort run the nominal patient (factors 1) gives the scenario1-long
    run, and each patient is independent of the others (the same batch shape: one executable)."""
    _, _, result, params = quick
    exp = get("t1dm-rhc")
    factors = exp.cohort_factors(8, 3)
    factors[0] = 1.0
    block, data = exp.cohort_run(params, 600.0, factors)
    np.testing.assert_allclose(
        data["G"][0], result.runs["scenario1-long"].data["G"].values, rtol=1e-9
    )
    np.testing.assert_allclose(data["G"][1:], result.extra["cohort"]["G"][1:], rtol=1e-12)


@pytest.mark.parametrize(
    "key, value, text",
    [
        ("dt", "-1", "parameter dt=-1"),
        ("s1_u_bias", "0", "parameter s1_u_bias=0"),
        ("cohort", "-3", "parameter cohort=-3"),
        ("cohort", "100000", "parameter cohort=100000"),
        ("meals", '[{"start": 60, "duration": -5, "rate": 5}]', "meal 0"),
        ("meals", '[{"start": 60, "duration": 5, "rate": -5}]', "meal 0"),
        (
            "meals",
            '[{"start": 60, "length": 5, "rate": 5}]',
            "exactly the keys start, duration, rate",
        ),
        ("meals", "[1, 2]", "exactly the keys"),
        ("meals", "not json", "not JSON"),
    ],
)
def test_bad_input(key, value, text, tmp_path, capsys):
    with pytest.raises(BadInput, match=text.replace("[", r"\[").replace("(", r"\(")):
        get("t1dm-rhc").resolve({key: value})
    out = tmp_path / "never"
    assert main(["run", "t1dm-rhc", "--set", f"{key}={value}", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("banach: error:"), err
    assert not out.exists()


@pytest.mark.parametrize(
    "args, text",
    [
        (["--cohort", "0"], "--cohort 0: the cohort size must be a positive integer"),
        (["--cohort", "-2"], "parameter cohort=-2"),
        (["--cohort", "two"], "parameter cohort='two'"),
    ],
)
def test_bad_cohort_option(args, text, tmp_path, capsys):
    out = tmp_path / "never"
    assert main(["run", "t1dm-rhc", *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and text in err[0], err
    assert not out.exists()


def test_user_meals_replace_the_schedule():
    exp = get("t1dm-rhc")
    p = exp.resolve(
        {
            "meals": json.dumps(
                [{"start": 30, "duration": 10, "rate": 2}, {"start": 35, "duration": 10, "rate": 1}]
            )
        }
    )
    plant = exp.patient(p, 1)
    d = [float(plant.meals(t)) for t in (29.0, 30.0, 36.0, 40.0, 44.9, 45.0)]
    assert d == [0.0, 2.0, 3.0, 1.0, 1.0, 0.0]  # half-open windows, overlapping meals add up


@pytest.mark.slow
def test_full_run_claims(tmp_path_factory):
    out, summary, result, params = _run(tmp_path_factory, False)
    _check(out, summary, result, params)
    holds = {c["id"]: c["holds"] for c in summary["claims"]}
    for cid in ASSERTED:
        assert holds[cid], [c for c in summary["claims"] if c["id"] == cid]
    assert holds["literal-map-hypoglycaemia"]
    assert holds["literal-map-hypoglycaemia-scenario2"]
