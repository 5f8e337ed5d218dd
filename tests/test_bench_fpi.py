"""The ``fpi-solve`` benchmark module runs (tiny configuration) and returns well-formed rows.

No timing is asserted here (speed is measured by ``python -m benchmarks``, not in tests): only
that every function of the module runs on the thesis's van der Pol horizon (vdp-fpi-rhc, G = 10)
and that its rows have the expected names, finite times and ratios, and the accuracy checks the
ratios rest on.

``test_solver_rows`` is marked ``slow`` (``make test-full``): it compiles the reference NLP solver,
the FPI's tolerance loop and the SLSQP callbacks (≈ 30 s of CPU here, most of it XLA
compilation); the others reuse one FPI-Jᵀ compilation.
"""

from __future__ import annotations

import importlib
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if (
    str(ROOT) not in sys.path
):  # ``benchmarks`` is a top-level package of the repository, not installed
    sys.path.insert(0, str(ROOT))

F = importlib.import_module("benchmarks.fpi_solve")
run_mod = importlib.import_module("benchmarks.run")


@pytest.fixture(scope="module")
def case():
    return F.build_case("vdp-G10")


def _finite(x):
    return x is not None and math.isfinite(x) and x > 0


def test_registered():
    assert run_mod.BENCHMARKS["fpi-solve"] == "benchmarks.fpi_solve"


@pytest.mark.slow
def test_solver_rows(case):
    # the J^T form only (the sigma rows are built by the same code; one compilation less)
    rows = F.solver_rows(case, repeat=1, budget=50, forms=("jt",))
    base = f"{F.NAME}/vdp-G10"
    names = [r.name for r in rows]
    assert names == [
        f"{base}/jt",
        f"{base}/jt-vs-slsqp",
        f"{base}/to-1e-6/jt",
        f"{base}/to-1e-6/reference",
    ]
    by = {r.name: r for r in rows}
    for r in rows:
        assert _finite(r.value) and r.unit == "ms", r
        assert _finite(r.extra["banach_ms"])
        assert isinstance(r.as_json()["reference"], str)  # extras do not overwrite the row's fields
    for key in ("jt",):
        r = by[f"{base}/{key}"]
        assert _finite(r.ratio) and r.extra["accuracy_ok"], r.note
        rep = r.extra["banach_report"]
        # the FPI budget lowers ||grad Phi|| (issue's probe: 2.6 -> 0.22 for J^T) and the reference
        # reaches it
        assert rep["iterations"] == case.n_iter and rep["grad_norm"] < rep["grad_norm_first"]
        assert r.extra["reference_report"]["grad_norm"] <= r.extra["target_grad_norm"] * (1 + 1e-9)
        assert _finite(by[f"{base}/{key}-vs-slsqp"].ratio)
        # 50 iterations cannot reach 1e-6: reported as not reached, without a ratio
        t = by[f"{base}/to-1e-6/{key}"]
        assert (
            t.extra["reached"] is False
            and t.ratio is None
            and "not reached in 50 iterations" in t.note
        )
    ref = by[f"{base}/to-1e-6/reference"]
    assert ref.extra["reached"] and ref.extra["banach_report"]["grad_norm"] <= F.TOL
    assert ref.ratio is None or _finite(ref.ratio)


def test_batch_rows(case):
    rows = F.batch_rows(case, repeat=1, batch=4, lax_map=False)
    assert [r.name for r in rows] == [f"{F.NAME}/batch/vdp-G10"]
    for r in rows:
        assert _finite(r.value) and _finite(r.ratio)
        assert r.extra["accuracy_ok"] and r.extra["batch"] == 4 and 0 <= r.extra["diverged"] <= 4
    assert rows[0].target == ">= 10" and rows[0].target_met in (True, False)


@pytest.mark.slow
def test_batch_rows_sharded():
    """With two CPU devices (a fresh interpreter), the ``/sharded`` row: the batch split over
    them gives the sequential solves' results (``accuracy_ok``; an odd batch, padded)."""
    code = (
        f"import sys; sys.path.insert(0, {str(ROOT)!r}); import banach.batch as b; "
        "b.use_cpu_cores(2); "
        "import benchmarks.fpi_solve as F; rows = F.batch_rows(F.build_case('vdp-G10'), 1, "
        "batch=5, lax_map=False); "
        "print([(r.name, r.extra['accuracy_ok'], r.extra.get('devices'), r.ratio > 0) for r in "
        "rows])"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == str(
        [
            (f"{F.NAME}/batch/vdp-G10", True, None, True),
            (f"{F.NAME}/batch/vdp-G10/sharded", True, 2, True),
        ]
    )


def test_hvp_rows(case):
    (r,) = F.hvp_rows(case, repeat=1)
    assert r.name == f"{F.NAME}/hvp/vdp-G10"
    assert _finite(r.value) and _finite(r.ratio)
    assert r.extra["accuracy_ok"] and r.extra["max_abs_z_diff"] <= 1e-9 * 10


def test_unknown_case():
    with pytest.raises(ValueError, match="case="):
        F.build_case("nope")
