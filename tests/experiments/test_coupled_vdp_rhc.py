"""coupled-vdp-rhc (thesis §3.6, its ref [A.6]): the σ FPI horizon optimiser on two coupled van der
Pol oscillators against the single one; every claim computed from a run, never typed in.

The quick run (1 s simulated) is part of `make test`; the full run (10 s) is `make test-full`.
The thesis's outcome ("less successful") is a measured claim: its result is reported as it came
out (docs/decisions.md, "coupled-vdp-rhc"); only that it was computed is asserted everywhere.
"""

from __future__ import annotations

import json
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr
from click.testing import CliRunner

import banach  # noqa: F401  (x64)
from banach.control.horizon import HorizonContext
from banach.experiments.base import NullProgress
from banach.experiments.coupled_vdp_rhc import (
    COUPLING_SCALES,
    EXPERIMENT,
    RUNS,
    coupled_plant,
)
from banach.models.vanderpol import VDP_APPROX
from banach.results import write_experiment

CLAIMS = (
    "coupled-sigma-less-successful",
    "coupled-spectrum-richer",
    "coupling-negligible-in-hessian",
    "coupled-sigma-x-opt-within-A_x",
)


def _run(tmp_path_factory, quick):
    params = EXPERIMENT.resolve({})
    out = tmp_path_factory.mktemp("coupled") / ("quick" if quick else "full")
    result = EXPERIMENT.run(params, quick, NullProgress())
    summary = write_experiment(out, EXPERIMENT, params, quick, result, force=False)
    return out, summary, result, params


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    return _run(tmp_path_factory, True)


def _check(out, summary, result, params):
    runs = summary["runs"]
    assert tuple(runs) == RUNS
    assert [c["id"] for c in summary["claims"]] == list(CLAIMS)
    for c in summary["claims"]:
        assert c["measured"] is not None and math.isfinite(c["measured"]), c
        assert c["holds"] is not None, c
    m = {k: r.metrics for k, r in result.runs.items()}
    for name in RUNS:
        assert (out / f"{name}.nc").exists()
        for key in (
            "grad_norm_first",
            "grad_norm_last",
            "stagnation_floor",
            "constraint_residual_max",
            "tracking_rms",
            "opt_tracking_rms",
            "nominal_opt_max",
            "cost_gap_vs_reference",
            "spectrum_spread_log10",
            "spectrum_jt_slow_fraction",
            "spectrum_sigma_expanding_fraction",
        ):
            assert runs[name]["metrics"][key] is not None and math.isfinite(
                runs[name]["metrics"][key]
            ), (name, key)
    # the horizon of the coupled plant has twice the variables: 3 x N x 2 against 3 x N
    N = params["horizon"]
    for name in ("coupled-sigma", "uncoupled-sigma", "strong-coupled-sigma"):
        assert m[name]["spectrum_dim"] == 6 * N, name
    assert m["single-sigma"]["spectrum_dim"] == 3 * N
    c = {c["id"]: c for c in summary["claims"]}
    assert c["coupled-sigma-less-successful"]["measured"] == pytest.approx(
        m["coupled-sigma"]["grad_last_over_first"] / m["single-sigma"]["grad_last_over_first"],
        rel=1e-12,
    )
    # the spread recomputed from the stored eigenvalues
    spread = {}
    for name in RUNS:
        w = np.abs(xr.open_dataset(out / f"{name}.nc")["hess_eigenvalues"].values)
        spread[name] = np.median(np.log10(w.max(axis=1) / w.min(axis=1)))
    assert c["coupled-spectrum-richer"]["measured"] == pytest.approx(
        spread["coupled-sigma"] - spread["single-sigma"], rel=1e-9, abs=1e-12
    )
    # the coupling sweep: its metrics recomputed from the probe's eigenvalues
    sweep = result.extra["spectra"]["coupling-sweep"]
    assert tuple(sweep) == COUPLING_SCALES
    cs = m["coupled-sigma"]
    zero = np.median(np.log10(np.abs(sweep[0.0][0]).max(1) / np.abs(sweep[0.0][0]).min(1)))
    for scale, (w, share, cross) in sweep.items():
        key = f"x{scale:g}"
        spread = np.median(np.log10(np.abs(w).max(1) / np.abs(w).min(1)))
        assert cs[f"coupling_{key}_spread_log10"] == pytest.approx(spread, rel=1e-12)
        assert cs[f"coupling_{key}_spread_gain"] == pytest.approx(spread - zero, abs=1e-12)
        assert cs[f"coupling_{key}_hessian_share"] == pytest.approx(np.median(share), rel=1e-12)
    assert c["coupling-negligible-in-hessian"]["measured"] == pytest.approx(
        abs(cs["coupling_x1_spread_gain"]), rel=1e-12
    )
    for fig in summary["figures"]:
        assert (out / fig["file"]).stat().st_size > 10_000


def test_coupling_probe_against_a_dense_hessian(quick):
    """The coupling sweep's probe at one sampled horizon, against the horizon problem's dense
    Hessian at the FPI's initial iterate built independently (controls kept, positions shot with
    each model): eigenvalues by numpy; with the coupling off the two oscillators' variables do
    not meet (the cross entries vanish); at small scales the coupling's share grows linearly
    (it enters through kappa, the cubic term is of higher order)."""
    out, _, result, params = quick
    ds = xr.open_dataset(out / "coupled-sigma.nc")
    rep = result.extra["raw"]["coupled-sigma"].reports
    sweep = result.extra["spectra"]["coupling-sweep"]
    row = ds.sizes["spectrum_horizon"] // 2
    h = int(ds["spectrum_horizon"].values[row])
    ctx = HorizonContext(
        jnp.asarray(rep["t0"][h]), jnp.asarray(rep["x0"][h]), jnp.asarray(rep["y_nom"][h])
    )
    off = EXPERIMENT.problem(params, coupled_plant(params, "approx", 0.0))
    N = params["horizon"]
    # variables: N x 2 positions, N x 2 controls, N x 2 multipliers, each row (oscillator 1, 2)
    osc = np.tile([0, 1], 3 * N)
    for scale in (0.0, 100.0):
        problem = EXPERIMENT.problem(params, coupled_plant(params, "approx", scale))
        _, v, _ = problem.split(jnp.asarray(rep["z_start"][h]))
        z = problem.join(problem.shoot(v, ctx), v, jnp.zeros((N, 2)))
        H = np.asarray(eqx.filter_jit(type(problem).hessian)(problem, z, ctx))
        H0 = np.asarray(eqx.filter_jit(type(off).hessian)(off, z, ctx))
        w, share, _ = (a[row] for a in sweep[scale])
        np.testing.assert_allclose(w, np.linalg.eigvalsh(H), rtol=1e-9, atol=1e-9 * np.abs(w).max())
        assert share == pytest.approx(np.linalg.norm(H - H0) / np.linalg.norm(H0), rel=1e-9)
        cross = H[osc[:, None] != osc[None, :]]
        if scale == 0.0:
            assert np.all(cross == 0.0) and share == 0.0
        else:
            assert np.abs(cross).max() > 0
    s1, s10 = (np.median(sweep[sc][1]) for sc in (1.0, 10.0))
    assert s10 / s1 == pytest.approx(10.0, rel=0.1)
    ds.close()


def test_quick_run_computes_every_claim(quick):
    out, summary, result, params = quick
    assert summary["quick"] is True
    _check(out, summary, result, params)


def test_stored_spectrum_is_the_hessians(quick):
    """The stored eigenvalues against numpy's eigvalsh of the horizon problem's dense Hessian."""
    out, _, result, params = quick
    for name, model in (
        ("coupled-sigma", coupled_plant(params, "approx")),
        ("uncoupled-sigma", coupled_plant(params, "approx", 0.0)),
        ("strong-coupled-sigma", coupled_plant(params, "approx", params["strong_coupling"])),
        ("single-sigma", VDP_APPROX),
    ):
        ds = xr.open_dataset(out / f"{name}.nc")
        rep = result.extra["raw"][name].reports
        problem = EXPERIMENT.problem(params, model)
        hessian = eqx.filter_jit(type(problem).hessian)
        for row in (0, ds.sizes["spectrum_horizon"] - 1):
            h = int(ds["spectrum_horizon"].values[row])
            ctx = HorizonContext(
                jnp.asarray(rep["t0"][h]), jnp.asarray(rep["x0"][h]), jnp.asarray(rep["y_nom"][h])
            )
            H = np.asarray(hessian(problem, jnp.asarray(rep["z_start"][h]), ctx))
            np.testing.assert_allclose(H, H.T, rtol=0, atol=1e-9 * np.abs(H).max())
            ref = np.linalg.eigvalsh(H)
            np.testing.assert_allclose(
                ds["hess_eigenvalues"].values[row], ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max()
            )


def test_netcdf_contract(quick):
    out, _, _, params = quick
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
            "hess_eigenvalues",
        ):
            assert var in ds and "units" in ds[var].attrs, (name, var)
        for coord in ds.coords:
            assert "units" in ds[coord].attrs, (name, coord)
        assert ds.sizes["iteration"] == params["n_iter"] + 1
        for var in ds.data_vars:
            assert not np.isnan(ds[var].values).any(), (name, var)
    # the coupled run carries the dof dimension (OUTPUTS.md) for states, controls and multipliers
    ds = xr.open_dataset(out / "coupled-sigma.nc")
    for var in ("x_ref", "x_opt", "x", "xdot", "u", "u_opt", "xd2_des", "xd2_def", "xd2_real"):
        assert ds[var].dims == ("t", "dof"), var
    assert ds["lambda_opt"].dims == ("horizon", "node", "dof") and ds.sizes["dof"] == 2
    # the generator's unequal forces make the two oscillators' nominals differ (the coupling is
    # loaded)
    assert float(np.max(np.abs(ds["x_ref"].values[:, 0] - ds["x_ref"].values[:, 1]))) > 0.1
    single = xr.open_dataset(out / "single-sigma.nc")
    assert single["x"].dims == ("t",)


@pytest.mark.parametrize(
    "setting, words",
    [
        ("horizon=0", "horizon=0"),
        ("n_iter=0", "n_iter=0"),
        ("A_opt=inf", "A_opt=inf"),
        ("kappa_exact=nan", "kappa_exact=nan"),
        ("spectrum_horizons=0", "spectrum_horizons=0"),
        ("strong_coupling=-1", "strong_coupling=-1"),
    ],
)
def test_bad_input_exit_2(setting, words, tmp_path):
    from banach.cli import cli

    r = CliRunner().invoke(
        cli,
        ["run", EXPERIMENT.name, "--set", setting, "--out", str(tmp_path / "o")],
        catch_exceptions=False,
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
    print(json.dumps([(c["id"], c["measured"], c["holds"]) for c in summary["claims"]], indent=1))
