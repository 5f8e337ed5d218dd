"""``lti-rhc-run``: a whole ``lti-rhc`` experiment, full mode, default parameters.

14 receding-horizon runs (classic/adaptive × under/over-estimated model, two (K_c, A_c)
variants, the horizon sweep N = 10, 20, 40, 80), 2 s simulated each at Δt = 1e-3 s, every horizon
solved by :class:`ReferenceNLP`. Reported separately, from :class:`ExperimentResult`:

- ``compile_s`` and ``run_s`` of the *first* run in this process (the chunked runner attributes
  the excess of each loop's first chunk over its median chunk to compilation);
- ``run_s`` of further runs in the same process (executables cached), the median of
  ``repeat`` of them — the steady-state cost of the simulation itself.

No reference implementation: ``ratio`` is null.
"""

from __future__ import annotations

import statistics
import time

import banach  # noqa: F401  (float64)
from banach.experiments.base import NullProgress
from banach.experiments.lti_rhc import EXPERIMENT

from .common import Result

NAME = "lti-rhc-run"


def run(repeat: int) -> list[Result]:
    params = EXPERIMENT.resolve({})
    t0 = time.perf_counter()
    first = EXPERIMENT.run(params, False, NullProgress())
    wall_first = time.perf_counter() - t0
    warm_run, warm_compile, warm_wall = [], [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        r = EXPERIMENT.run(params, False, NullProgress())
        warm_wall.append(time.perf_counter() - t0)
        warm_run.append(r.run_s)
        warm_compile.append(r.compile_s)
    diverged = sorted(k for k, v in first.runs.items() if v.status != "ok")
    horizons = sum(int(v.metrics["horizons"]) for v in first.runs.values())
    note = f"diverged runs: {', '.join(diverged)}" if diverged else ""
    common = {
        "runs": len(first.runs),
        "horizons_solved": horizons,
        "first_wall_s": wall_first,
        "first_compile_s": first.compile_s,
        "first_run_s": first.run_s,
        "warm_run_s_median": statistics.median(warm_run) if warm_run else None,
        "warm_run_s_spread": [min(warm_run), max(warm_run)] if warm_run else None,
        "warm_compile_s_median": statistics.median(warm_compile) if warm_compile else None,
        "warm_wall_s_median": statistics.median(warm_wall) if warm_wall else None,
        "repeat": repeat,
    }
    value = common["warm_run_s_median"] if warm_run else first.run_s
    per_horizon = value / horizons * 1e3 if horizons else None
    return [
        Result(
            NAME,
            value,
            "s",
            None,
            None,
            note=note,
            extra=common
            | {"what": "run_s, warm (median of repeats)", "ms_per_horizon": per_horizon},
        ),
        Result(
            NAME + "/compile",
            first.compile_s,
            "s",
            None,
            None,
            note=note,
            extra=common | {"what": "compile_s of the first run in the process"},
        ),
    ]
