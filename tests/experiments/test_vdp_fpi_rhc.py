"""vdp-fpi-rhc (thesis §3.4, Figs 3.1–3.5): every claim computed from a run, never typed in.

The quick run (1 s simulated) is part of `make test`; the full run (10 s) is `make test-full`.
Claims that the thesis's parameters do not reach here (see docs/decisions.md) are
only asserted to be computed.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import xarray as xr
from click.testing import CliRunner

import banach  # noqa: F401  (x64)
from banach.experiments.base import NullProgress
from banach.experiments.vdp_fpi_rhc import EXPERIMENT
from banach.results import write_experiment

RUNS = ("aopt-1e-5", "aopt-1e-2", "aopt-1e-2-nonadaptive", "aopt-1e-2-model-derivative")
#: reached with the thesis's parameters (quick and full mode)
EXPECTED_TO_HOLD = (
    "aopt-1e-2-reaches-stagnation-floor",
    "aopt-1e-2-reduces-5x-more-than-1e-5",
    "aopt-1e-5-barely-moves",
    "jtj-ill-conditioned",
    "adaptive-beats-nonadaptive",
    "aopt-1e-2-x-opt-within-A_x",
)
#: computed, but not reached: the closed loops compare different horizons; the thesis's 15 -> 0.13
#: needs errors the A_opt = -1e-2 iteration diverges on
MEASURED_ONLY = ("aopt-1e-2-reduces-5x-more-than-1e-5-closed-loop", "aopt-1e-2-from-15-to-0.13")


def _run(tmp_path_factory, quick):
    params = EXPERIMENT.resolve({})
    out = tmp_path_factory.mktemp("vdp-fpi") / ("quick" if quick else "full")
    result = EXPERIMENT.run(params, quick, NullProgress())
    summary = write_experiment(out, EXPERIMENT, params, quick, result, force=False)
    return out, summary, result


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    return _run(tmp_path_factory, True)


def _check(out, summary, result):
    runs = summary["runs"]
    assert set(runs) == set(RUNS)
    for name in RUNS[:3]:
        assert runs[name]["status"] == "ok", (name, runs[name])
    # the approximate model's f(x_opt, u_opt) as the tracked derivative: the loop drifts off and the
    # A_opt = -1e-2 iteration diverges; caught and reported with horizon and iteration
    bad = runs["aopt-1e-2-model-derivative"]
    assert bad["status"] == "diverged"
    assert bad["diverged_at"]["horizon"] >= 1 and bad["diverged_at"]["iteration"] >= 1
    for name in RUNS:
        assert (out / f"{name}.nc").exists()
    ids = [c["id"] for c in summary["claims"]]
    assert sorted(ids) == sorted(EXPECTED_TO_HOLD + MEASURED_ONLY)
    for c in summary["claims"]:
        assert c["measured"] is not None and math.isfinite(c["measured"]), c
        assert c["holds"] is not None, c
    holds = {c["id"]: c["holds"] for c in summary["claims"]}
    for cid in EXPECTED_TO_HOLD:
        assert holds[cid], [c for c in summary["claims"] if c["id"] == cid]
    # measured values are the run metrics they claim to be
    m = {k: r.metrics for k, r in result.runs.items()}
    c = {c["id"]: c for c in summary["claims"]}
    assert c["adaptive-beats-nonadaptive"]["measured"] == pytest.approx(
        m["aopt-1e-2-nonadaptive"]["opt_tracking_rms"] / m["aopt-1e-2"]["opt_tracking_rms"],
        rel=1e-12,
    )
    assert c["aopt-1e-2-reduces-5x-more-than-1e-5-closed-loop"]["measured"] == pytest.approx(
        m["aopt-1e-2"]["grad_reduction"] / m["aopt-1e-5"]["grad_reduction"], rel=1e-12
    )
    assert c["aopt-1e-2-reduces-5x-more-than-1e-5-closed-loop"]["kind"] == "measured"
    _check_paired(result, c)
    # x_opt's distance from the nominal is reported with the residual and the optimum's distance
    note = c["aopt-1e-2-x-opt-within-A_x"]["note"]
    assert "constraint residual" in note and "infeasible" in note and "reference optimum" in note
    # every metric of issue 4, for every run
    for name in RUNS:
        for key in (
            "grad_norm_first",
            "grad_norm_last",
            "stagnation_floor",
            "constraint_residual_max",
            "tracking_rms",
            "opt_tracking_rms",
            "nominal_opt_max",
            "cost_gap_vs_reference",
        ):
            assert runs[name]["metrics"][key] is not None, (name, key)
    # the reference solver reached the feasible optimum of every horizon
    for name in RUNS[:3]:
        assert m[name]["reference_optimal_fraction"] == 1.0
    # A_opt = -1e-5 hardly moves from its start: the FPI point stays feasible-ish and far
    assert m["aopt-1e-5"]["tracking_rms"] > 1.5 * m["aopt-1e-2"]["tracking_rms"]
    for fig in summary["figures"]:
        assert (out / fig["file"]).stat().st_size > 10_000
    assert {f["thesis_figure"] for f in summary["figures"]} >= {"3.1", "3.2", "3.3", "3.4", "3.5"}


def _check_paired(result, c):
    """The paired claim from the re-solved horizons themselves; a re-solve with a run's own A_opt
    from its recorded start repeats the run's solve; the displaced starts' numbers."""
    items = result.extra["paired"]["items"]
    raw = result.extra["raw"]
    p = EXPERIMENT.resolve({})
    med = {}
    for run in ("aopt-1e-5", "aopt-1e-2"):
        rep = raw[run].reports
        for a in ("A_opt", "A_opt_small"):
            sel = (items["set"] == run) & (items["A"] == a)
            assert sel.sum() == len(rep["grad_norm"])  # every horizon (none diverged)
            first, last = items["grad_first"][sel], items["grad_last"][sel]
            np.testing.assert_allclose(first, rep["grad_norm_first"], rtol=1e-12)
            med[run, a] = np.median(first / last)
            own = (run == "aopt-1e-2") == (a == "A_opt")
            if own:  # the same solve again: the run's final ||grad Phi||
                np.testing.assert_allclose(last, rep["grad_norm"], rtol=1e-9)
    assert c["aopt-1e-2-reduces-5x-more-than-1e-5"]["measured"] == pytest.approx(
        med["aopt-1e-5", "A_opt"] / med["aopt-1e-5", "A_opt_small"], rel=1e-12
    )
    assert c["aopt-1e-2-reduces-5x-more-than-1e-5"]["kind"] == "thesis"
    # displaced starts: ||grad Phi||_0 grows with the offset at every horizon; the finite ones and
    # the diverged ones are what the metrics say, and every diverged start is beyond the linear
    # stability limit |A| phi' lambda_max(J^T J) < 2
    d = items["set"] == "displaced"
    e, g0, st = items["offset"][d], items["grad_first"][d], items["status"][d]
    offsets = np.unique(e)
    np.testing.assert_allclose(offsets, np.arange(61) * 0.01, atol=1e-12)
    per_e = g0.reshape(offsets.size, -1)  # (offset, horizon), offsets in increasing order
    assert np.all(e.reshape(offsets.size, -1) == offsets[:, None])
    assert np.all(np.diff(per_e[30:], axis=0) > 0)  # from e = 0.3 m on, the tracking term rules
    div = st == 3
    fast = result.runs["aopt-1e-2"].metrics
    assert div.any() and (~div).any()
    assert fast["displaced_grad_first_max_finite"] == pytest.approx(g0[~div].max(), rel=1e-12)
    assert fast["displaced_grad_first_min_diverged"] == pytest.approx(g0[div].min(), rel=1e-12)
    assert np.all(items["stability"][d][div] > 2.0)
    assert fast["displaced_diverged_fraction"] == pytest.approx(div.mean())
    assert p["A_opt"] == -1e-2  # the claim's threshold 15 is the thesis's number for this A_opt
    assert c["aopt-1e-2-from-15-to-0.13"]["measured"] == fast["displaced_grad_first_max_finite"]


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
            "jtj_eig_min",
            "jtj_eig_max",
            "stagnation_floor",
            "reference_cost",
            "cost_gap",
            "position_distance",
        ):
            assert var in ds and "units" in ds[var].attrs, (name, var)
        for coord in ("t", "horizon", "iteration", "node"):
            assert "units" in ds[coord].attrs
        assert ds["t"].attrs["units"] == "s" and ds["x"].attrs["units"] == "m"
        assert ds.sizes["iteration"] == 101
        for var in ds.data_vars:
            assert not np.isnan(ds[var].values).any(), (
                name,
                var,
            )  # no NaN, also after a divergence
        assert (ds["grad_norm"].values[:, 0] > 0).all()


@pytest.mark.parametrize(
    "setting, words",
    [
        ("horizon=0", "horizon=0"),
        ("n_iter=0", "n_iter=0"),
        ("A_opt=nan", "A_opt=nan"),
        ("A_opt=0", "A_opt=0.0"),
        ("t_end=0.001", "t_end=0.001"),
        ("alpha_x=abc", "alpha_x='abc'"),
        ("tol=-1", "tol=-1"),
        ("init=warm", "init='warm'"),
        ("cost_eps=0 alpha_x=1.5", "cost_eps=0.0"),
    ],
)
def test_bad_input_exit_2(setting, words, tmp_path, monkeypatch):
    from banach import experiments
    from banach.cli import cli

    monkeypatch.setattr(experiments, "BUILTIN", ())
    experiments.register(EXPERIMENT)
    try:
        args = [a for kv in setting.split(" ") for a in ("--set", kv)]
        r = CliRunner().invoke(
            cli,
            ["run", EXPERIMENT.name, *args, "--out", str(tmp_path / "o")],
            catch_exceptions=False,
        )
    finally:
        experiments.unregister(EXPERIMENT.name)
    assert r.exit_code == 2, (r.stdout, r.stderr)
    assert (
        r.stderr.startswith("banach: error: ")
        and words in r.stderr
        and len(r.stderr.splitlines()) == 1
    )
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_full_run_claims(tmp_path_factory):
    out, summary, result = _run(tmp_path_factory, False)
    assert summary["quick"] is False
    _check(out, summary, result)
    print(json.dumps([(c["id"], c["measured"], c["holds"]) for c in summary["claims"]], indent=1))


def test_a_diverged_run_says_so_on_its_plot():
    from types import SimpleNamespace

    import matplotlib.pyplot as plt

    from banach.experiments.common import _mark_divergence

    fig, ax = plt.subplots()
    r = SimpleNamespace(
        diverged_at={"horizon": 2, "step": 3, "iteration": None},
        step_in_horizon=np.tile(np.arange(1, 9), 5),
        t=1e-3 * np.arange(1, 41),
    )
    _mark_divergence(ax, r)
    texts = [t.get_text() for t in ax.texts]
    assert texts == ["DIVERGED at t = 0.02 s\n(horizon 2, step 3)"]
    assert ax.lines[0].get_xdata()[0] == r.t[2 * 8 + 3]
    _mark_divergence(ax, SimpleNamespace(diverged_at=None))
    assert len(ax.texts) == 1
    plt.close(fig)
