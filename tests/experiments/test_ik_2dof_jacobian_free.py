"""ik-2dof-jacobian-free (thesis §4.4–4.5, Figs 4.11–4.16): claims computed from a run.

The quick run (s in [0, 0.1], 1001 points on the full grid step) is part of `make test`; the full
run (10⁴ points) is `make test-full`. Asserted claims (both hold, quick and full, measured):
per-point smoothing bounds every joint step by Δq_max; 200 inner steps lower the median error.
Measured and reported only: failure fractions, their distance from the critical set, σ changes.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import xarray as xr

import banach  # noqa: F401  (x64)
from banach.experiments import get, register, unregister
from banach.experiments.base import NullProgress
from banach.experiments.ik_2dof_jacobian_free import EXPERIMENT, RUNS, nominal
from banach.results import write_experiment

EXPECTED_TO_HOLD = ("smoothing-bounds-joint-step", "more-inner-steps-lower-median-error")
REPORTED = (
    "frac_err_gt_1cm",
    "crit_dist_of_failures_median",
    "sigma_changes_max",
    "sigma_changes_mean",
    "pos_err_median",
)


def _run(tmp_path_factory, quick):
    register(EXPERIMENT)
    try:
        exp = get("ik-2dof-jacobian-free")
    finally:
        unregister("ik-2dof-jacobian-free")
    params = exp.resolve({})
    out = tmp_path_factory.mktemp("ik2") / ("quick" if quick else "full")
    result = exp.run(params, quick, NullProgress())
    summary = write_experiment(out, exp, params, quick, result, force=False)
    return out, summary, result


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    return _run(tmp_path_factory, True)


def _check(out, summary, result, params):
    for name in RUNS:
        assert summary["runs"][name]["status"] == "ok"
        assert (out / f"{name}.nc").exists()
    for c in summary["claims"]:
        assert c["measured"] is not None and math.isfinite(c["measured"]), c
    holds = {c["id"]: c["holds"] for c in summary["claims"]}
    assert set(holds) == set(EXPECTED_TO_HOLD)
    for cid in EXPECTED_TO_HOLD:
        assert holds[cid], [c for c in summary["claims"] if c["id"] == cid]
    m = {k: r.metrics for k, r in result.runs.items()}
    for name in RUNS:
        for key in REPORTED:
            assert key in m[name]
        assert 0.0 <= m[name]["frac_err_gt_1cm"] <= 1.0
        assert m[name]["sigma_changes_max"] <= m[name]["n_iter"]
    # where failures exist, their critical distance was computed
    assert math.isfinite(m["L1.0-raw"]["crit_dist_of_failures_median"])
    # smoothing: every per-point step ≤ Δq_max; without it the jumps are large
    dq = params["dq_max"]
    for name in RUNS:
        js = result.extra["raw"][name]["joint_step"]
        if "smooth" in name:
            assert np.max(js) <= dq * (1 + 1e-9), name
    assert m["L1.0-raw"]["joint_step_max"] > 10 * dq
    # the Jacobian solution has no σ
    assert m["L1.0-jacobian"]["sigma_changes_max"] == 0
    c = next(c for c in summary["claims"] if c["id"] == "more-inner-steps-lower-median-error")
    assert c["measured"] == pytest.approx(
        m["L0.5-smooth-200"]["pos_err_median"] / m["L0.5-smooth"]["pos_err_median"], rel=1e-12
    )
    for fig in summary["figures"]:
        assert (out / fig["file"]).stat().st_size > 0
    assert {f["thesis_figure"] for f in summary["figures"]} >= {
        "4.11",
        "4.12",
        "4.13",
        "4.14",
        "4.15",
        "4.16",
    }


def test_quick_run_computes_every_claim(quick):
    out, summary, result = quick
    assert summary["quick"] is True
    assert len(result.extra["s"]) == 1001
    _check(out, summary, result, EXPERIMENT.resolve({}))


def test_netcdf_contract(quick):
    out, _, _ = quick
    for name in ("L1.0-raw", "L0.5-smooth-200", "L1.0-jacobian"):
        ds = xr.open_dataset(out / f"{name}.nc")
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
            "critical_distance",
        ):
            assert var in ds, (name, var)
        for v in list(ds.data_vars) + list(ds.coords):
            assert "units" in ds[v].attrs, (name, v)
        assert ds["pos_err"].attrs["units"] == "m"
        assert not np.isnan(ds["x"]).any()
    ds = xr.open_dataset(out / "L0.5-smooth-200.nc")
    assert ds["inner_iterations"].max() <= 200 and ds["inner_iterations"].max() > 15


def test_nominal_is_spec_5_3():
    s = np.array([0.0, 0.25, 0.75])
    q = nominal(s)
    np.testing.assert_allclose(q, [[0, 0], [np.pi / 2, np.pi], [-np.pi / 2, -np.pi]], atol=1e-15)


@pytest.mark.slow
def test_full_run_claims(tmp_path_factory):
    out, summary, result = _run(tmp_path_factory, False)
    assert summary["quick"] is False
    assert len(result.extra["s"]) == 10001
    _check(out, summary, result, EXPERIMENT.resolve({}))


def test_fill_envelope_draws_each_blocks_range():
    """The envelope helper of the end-point (and the vdP derivative) figures shades, per block of
    consecutive points, exactly its min to max, from the block's first point to the next block's
    (independent: numpy per block, on what it hands to matplotlib)."""
    from banach.experiments.common import _excerpt, fill_envelope
    from banach.experiments.ik_2dof_jacobian_free import _blocks, _excerpt_window

    class Axes:  # records the call instead of drawing
        def fill_between(self, x, y1, y2, **kw):
            self.args = (np.asarray(x), np.asarray(y1), np.asarray(y2), kw)

    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 1.0, 1001)
    v = np.sin(7 * t) + rng.normal(0, 0.3, t.size)  # a signal that chatters point to point
    g = _blocks(t.size)
    assert g[-1] == 200 and np.all(np.diff(g) >= 0)  # 200 blocks of 5 points, then the last one
    ax = Axes()
    fill_envelope(ax, t, v, g, "tab:red", "x")
    x, lo, hi, kw = ax.args
    assert kw["step"] == "post" and kw["label"] == "x"
    blocks = np.unique(g)
    assert x.size == lo.size == hi.size == blocks.size + 1
    for i, b in enumerate(blocks):
        idx = np.flatnonzero(g == b)
        assert x[i] == t[idx[0]]
        assert lo[i] == v[idx].min() and hi[i] == v[idx].max()
    assert (
        x[-1] == t[-1] and lo[-1] == lo[-2] and hi[-1] == hi[-2]
    )  # the last block reaches the end
    ax = Axes()
    fill_envelope(ax, [], [], [], "k", None)  # nothing to draw
    assert not hasattr(ax, "args")
    # the excerpt: 40 consecutive points around the largest joint step, kept inside the run
    js = np.zeros(500)
    js[3] = 1.0
    assert _excerpt_window(js) == slice(0, 40)
    js[:] = 0.0
    js[250] = 1.0
    assert _excerpt_window(js) == slice(230, 270)
    assert _excerpt(np.repeat(np.arange(10), 4), 3) == slice(20, 32)  # 3 horizons mid-run
