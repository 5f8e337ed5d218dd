"""The ``rfpt-map-sweep`` benchmark's pieces run and measure what they say (no timing asserted:
speed is measured by ``python -m benchmarks``)."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # ``benchmarks`` is a top-level package of the repository
    sys.path.insert(0, str(ROOT))

B = importlib.import_module("benchmarks.sweep_map")
run_mod = importlib.import_module("benchmarks.run")


def test_registered():
    assert run_mod.BENCHMARKS["rfpt-map-sweep"] == "benchmarks.sweep_map"


def test_the_map_is_the_experiments_full_mode_sweep():
    from banach.experiments import get

    exp = get("rfpt-map")
    sweep = B.the_map()
    assert sweep.fingerprint() == exp.sweep(exp.resolve({}), quick=False).fingerprint()
    assert sweep.n_points() == 11_200 and B.the_map(4).n_points() == 4 * 11_200
    assert B.the_map(4).points_per_task == sweep.points_per_task


def test_the_plain_loop_is_the_batched_targets_closed_loop():
    """The reference (eager simulate_tracking, one call per loop) computes the target's rms_error:
    a converging loop and a diverging one (rms over the valid steps)."""
    from banach.sweep import rfpt_lti_tracking

    fixed = {**dict(B.the_map().fixed), "duration": 0.2}
    points = [
        {"model_error": 0.8, "K_c": 1e4, "A_c": 1e-4},
        {"model_error": 0.5, "K_c": 1e4, "A_c": 1e-2},
    ]
    plain = B.plain_loop(points, fixed)
    cols = {k: np.array([{**fixed, **p}[k] for p in points]) for k in {**fixed, **points[0]}}
    batch = rfpt_lti_tracking.batch(cols)
    np.testing.assert_allclose(plain, batch["rms_error"], rtol=1e-12)
    assert list(batch["diverged"]) == [0.0, 1.0]
    assert plain[0] == pytest.approx(rfpt_lti_tracking({**fixed, **points[0]})["rms_error"])
