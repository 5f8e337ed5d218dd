"""duffing-fpi-rhc (thesis §3.5, Figs 3.6–3.13): every claim computed from a run, never typed in.

The quick run (1 s simulated) is part of `make test`; the full run (10 s) is `make test-full`.
The 8 runs differ only in data, so they share one compiled loop and one compiled comparison.
What does not reproduce with the thesis's parameters (docs/decisions.md, "duffing-fpi-rhc") is
only asserted to be computed; its explanation — the acceleration form's multiplier rows make
λ_max(JᵀJ) ≈ 1e13, so a stable A_opt cannot move the controls — is tested directly.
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
from banach.experiments.duffing_fpi_rhc import EXPERIMENT, PROBE_SETTINGS, PROBES, RUNS
from banach.results import write_experiment

CLAIMS = ("grad-decreases-within-horizons", "opt-approaches-nominal", "real-approaches-nominal")
#: the claim that holds (quick and full mode): ||grad Phi|| falls at every inner iteration
EXPECTED_TO_HOLD = ("grad-decreases-within-horizons",)


def _run(tmp_path_factory, quick):
    params = EXPERIMENT.resolve({})
    out = tmp_path_factory.mktemp("duffing") / ("quick" if quick else "full")
    result = EXPERIMENT.run(params, quick, NullProgress())
    summary = write_experiment(out, EXPERIMENT, params, quick, result, force=False)
    return out, summary, result, params


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    return _run(tmp_path_factory, True)


def _ratio_from_file(ds, est):
    """The approach ratio recomputed from the netCDF file (independent of the experiment's code)."""
    e = (ds["x_ref"] - ds[est]).values
    T = e.size
    first = np.sqrt(np.mean(e[: max(T // 10, 1)] ** 2))
    last = np.sqrt(np.mean(e[T // 2 :] ** 2))
    return last / first


def _check(out, summary, result, params):
    runs = summary["runs"]
    assert tuple(runs) == RUNS + PROBES
    for name in RUNS:
        assert runs[name]["status"] == "ok", (name, runs[name])
        assert (out / f"{name}.nc").exists()
    for name in PROBES:  # horizon probes: metrics only
        assert runs[name]["status"] == "ok" and not (out / f"{name}.nc").exists()
    assert [c["id"] for c in summary["claims"]] == list(CLAIMS)
    for c in summary["claims"]:
        assert c["measured"] is not None and math.isfinite(c["measured"]), c
        assert c["holds"] is not None, c
    c = {c["id"]: c for c in summary["claims"]}
    for cid in EXPECTED_TO_HOLD:
        assert c[cid]["holds"], c[cid]
    m = {k: r.metrics for k, r in result.runs.items()}
    # every metric of issue 4, for every run, and the run's own settings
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
            "opt_approach_ratio",
            "real_approach_ratio",
            "control_move_max",
            "control_step_max",
            "grad_monotone_fraction",
        ):
            assert runs[name]["metrics"][key] is not None and math.isfinite(
                runs[name]["metrics"][key]
            ), (name, key)
        fast, loose, sharp = (w in name for w in ("fast", "loose", "sharp"))
        assert m[name]["A_track"] == params["A_track_fast" if fast else "A_track_slow"]
        assert m[name]["A_x"] == params["A_x_loose" if loose else "A_x_strict"]
        assert m[name]["alpha_x"] == params["alpha_x_sharp" if sharp else "alpha_x_soft"]
    # the claims' measured values: the worst run, recomputed from the files
    for key, est in (("opt", "x_opt"), ("real", "x")):
        from_files = [_ratio_from_file(xr.open_dataset(out / f"{n}.nc"), est) for n in RUNS]
        assert c[f"{key}-approaches-nominal"]["measured"] == pytest.approx(
            max(from_files), rel=1e-9
        )
    per_run = []
    for n in RUNS:
        ds = xr.open_dataset(out / f"{n}.nc")
        g = ds["grad_norm"].values  # every iteration was used (tol = 0): no -1 entries
        assert (g > 0).all()
        per_run.append(np.mean(np.all(np.diff(g, axis=1) <= 0, axis=1) & (g[:, -1] < g[:, 0])))
        # the control movement, from the file
        move = np.max(np.abs(ds["u_opt_horizon"].values - params["u_ini"]))
        assert m[n]["control_move_max"] == pytest.approx(move, rel=1e-12, abs=1e-300)
    assert c["grad-decreases-within-horizons"]["measured"] == pytest.approx(min(per_run), rel=1e-12)
    # the reference solver reached the feasible optimum of every horizon
    for name in RUNS:
        assert m[name]["reference_optimal_fraction"] == 1.0
    for fig in summary["figures"]:
        assert (out / fig["file"]).stat().st_size > 10_000
    assert {f["thesis_figure"] for f in summary["figures"]} >= {f"3.{i}" for i in range(6, 14)}


def test_quick_run_computes_every_claim(quick):
    out, summary, result, params = quick
    assert summary["quick"] is True
    _check(out, summary, result, params)


def test_the_eight_runs_share_one_executable(quick):
    _, _, result, _ = quick
    compile_s = [result.runs[n].metrics["compile_s"] for n in RUNS]
    # the first run compiled (or loaded its executable from the persistent compilation cache); the
    # other seven found it: a recompile would cost about as much as the first (relative, so that
    # neither a loaded machine nor the cache fails the test)
    assert compile_s[0] > 0.0
    assert max(compile_s[1:]) < 0.2 * compile_s[0], compile_s


def test_acceleration_form_stability_and_stagnation(quick):
    """Why the controls never leave u_ini: A_opt is inside the stability bound set by the 1/Δt²
    multiplier rows, and the controls' own eigenvalues of JᵀJ are ~1e-3, so n_iter·|A_opt|·φ'·μ ≪
    1."""
    out, _, _, params = quick
    for name in RUNS:
        ds = xr.open_dataset(out / f"{name}.nc")
        lam = ds["jtj_eig_max"].values
        # the multiplier rows scale 1/dt^2: lambda_max(J^T J) within a factor 100 of 1/dt^4
        assert np.all((lam > 1e-2 / params["dt"] ** 4) & (lam < 1e2 / params["dt"] ** 4)), name
        assert np.all(abs(params["A_opt"]) * 0.5 * lam < 2.0), name  # stable (phi' = 0.5)
        assert np.all(ds["solver_status"].values == 1)  # budget used, never diverged
        # the controls stay at u_ini (within 1e-6 N): the iteration cannot move them
        np.testing.assert_allclose(ds["u_opt_horizon"].values, params["u_ini"], rtol=0, atol=1e-6)
        # ... and the FPI point is feasible to 1e-6 m: the (q, lambda) block converged
        assert float(ds["constraint_residual"].max()) < 1e-6


def test_probes_say_which_form_lets_the_controls_move(quick):
    """The probes (horizons from the nominal with u = u_ini): in the acceleration form (3.7) no
    stable A_opt moves a control by more than 1e-6 N at dt or at 10 dt, and A_opt at 1.5 x the
    bound diverges; in the position form (3.5) the sharp (alpha_x = 6) settings allow A_opt ~ 0.3
    and move the controls by more than 0.01 N per horizon."""
    _, summary, result, params = quick
    m = {n: result.runs[n].metrics for n in PROBES}
    for n in PROBES:
        assert m[n]["horizons"] == 25
        assert m[n]["dt"] == pytest.approx(params["dt"] * (10.0 if n.endswith("10dt") else 1.0))
        for s in PROBE_SETTINGS:
            assert m[n][f"{s}_diverged_fraction_stable"] == 0.0, (n, s)
            # the run's A_opt: the controls do not move (the closed loops' finding)
            assert m[n][f"{s}_control_move_at_run_A_opt"] < 1e-9, (n, s)
        assert m[n]["control_move_max_stable"] == max(
            m[n][f"{s}_control_move_stable"] for s in PROBE_SETTINGS
        )
    for n in ("probe-acceleration-dt", "probe-acceleration-10dt"):
        assert m[n]["control_move_max_stable"] < 1e-6, n
        for s in PROBE_SETTINGS:
            assert m[n][f"{s}_diverged_fraction_beyond"] == 1.0, (n, s)
    # the acceleration form's bound at dt is the one A_opt was chosen inside (decisions)
    bound = m["probe-acceleration-dt"]["loose-sharp_A_opt_bound"]
    assert bound > abs(params["A_opt"]) and bound == pytest.approx(3.3e-13, rel=0.05)
    # and scales with dt^4
    ratio = m["probe-acceleration-10dt"]["loose-sharp_A_opt_bound"] / bound
    assert ratio == pytest.approx(1e4, rel=0.05)
    for n in ("probe-position-dt", "probe-position-10dt"):
        assert m[n]["loose-sharp_A_opt_bound"] > 0.1
        assert m[n]["control_move_max_stable"] > 1e-2, n
    note = next(c for c in summary["claims"] if c["id"] == "grad-decreases-within-horizons")["note"]
    assert "position-dt" in note and "acceleration-10dt" in note


def test_netcdf_contract(quick):
    out, _, _, _ = quick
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
        assert ds.sizes["iteration"] == 101 and ds.sizes["node"] == 4  # G = 6: 4 controls
        for var in ds.data_vars:
            assert not np.isnan(ds[var].values).any(), (name, var)
        assert (ds["grad_norm"].values[:, 0] > 0).all()


@pytest.mark.parametrize(
    "setting, words",
    [
        ("horizon=0", "horizon=0"),
        ("n_iter=0", "n_iter=0"),
        ("n_iter=-5", "n_iter=-5"),
        ("A_opt=nan", "A_opt=nan"),
        ("A_x_loose=inf", "A_x_loose=inf"),
        ("alpha_x_soft=0.5", "alpha_x_soft=0.5"),
        ("W=-1", "W=-1"),
        ("alpha_T=0.5", "alpha_T=0.5"),
        ("t_end=0.001", "t_end=0.001"),
        ("A_track_fast=abc", "A_track_fast='abc'"),
        ("constraint_form=derivative", "constraint_form='derivative'"),
    ],
)
def test_bad_input_exit_2(setting, words, tmp_path):
    """`banach run duffing-fpi-rhc --set ...`: a one-line message naming the key and value, exit 2,
    nothing written."""
    from banach.cli import cli

    args = [a for kv in setting.split(" ") for a in ("--set", kv)]
    r = CliRunner().invoke(
        cli, ["run", EXPERIMENT.name, *args, "--out", str(tmp_path / "o")], catch_exceptions=False
    )
    assert r.exit_code == 2, (r.stdout, r.stderr)
    assert (
        r.stderr.startswith("banach: error: ")
        and words in r.stderr
        and len(r.stderr.splitlines()) == 1
    )
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_full_run_claims(tmp_path_factory):
    out, summary, result, params = _run(tmp_path_factory, False)
    assert summary["quick"] is False
    _check(out, summary, result, params)
    # ||grad Phi|| falls at every inner iteration of every horizon, while the controls stay at
    # u_ini (the acceleration form's control directions do not move in the budget)
    for name in RUNS:
        assert result.runs[name].metrics["grad_monotone_fraction"] == 1.0, name
        assert result.runs[name].metrics["control_move_max"] < 1e-9, name
    print(json.dumps([(c["id"], c["measured"], c["holds"]) for c in summary["claims"]], indent=1))


def test_a_diverging_A_opt_is_reported_not_propagated(quick, tmp_path):
    """A_opt = -1e-11 is 30x beyond the acceleration form's stability bound: every run diverges in
    its first horizon; the runs say where, the files hold no NaN, the claims are not evaluated and
    say why. (Same shapes as the quick run: its compiled executables are reused.)"""
    params = EXPERIMENT.resolve({"A_opt": -1e-11})
    result = EXPERIMENT.run(params, True, NullProgress())
    summary = write_experiment(tmp_path / "o", EXPERIMENT, params, True, result, force=False)
    for name in RUNS:
        run = summary["runs"][name]
        assert run["status"] == "diverged", (name, run)
        assert run["diverged_at"]["horizon"] == 0 and run["diverged_at"]["iteration"] >= 1
        ds = xr.open_dataset(tmp_path / "o" / f"{name}.nc")
        for var in ds.data_vars:
            assert not np.isnan(ds[var].values).any(), (name, var)
    for c in summary["claims"]:
        assert c["holds"] is None and "diverged" in c["note"], c
