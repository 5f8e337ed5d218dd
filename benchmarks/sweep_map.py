"""``rfpt-map-sweep``: the throughput of the RFPT convergence map (closed loops per second).

The map is the full-mode sweep of the ``rfpt-map`` experiment (40 × 40 values of (A_c, K_c) × 7
model-error factors = 11 200 closed loops of 2000 Euler steps, ``banach.sweep:rfpt_lti_tracking``).

banach: :func:`banach.sweep.run_sweep` with the default executor (threads, one per core) and the
batched target (one ``vmap`` of ``simulate_tracking`` per task of 400 loops, through
``banach.batch.batched``), writing its Parquet store; the kernel compiled before the timing (a
long-lived process: the compilation is reported apart).

References, in the same process:

- a plain Python loop of single :func:`banach.control.adaptive.simulate_tracking` calls, one per
  closed loop, as a user would write it (the issue's target: the batched sweep ≥ 50× as many
  loops per second); timed on the first ``N_PLAIN`` points of the map;
- the per-point form of the same target (one jitted closed loop per call, the sweep's engine
  before batched targets), on the first ``N_JIT`` points: ratio reported, no target;
- ``executor="dask"`` (a new local cluster of one single-threaded worker process per core, as
  ``banach sweep --executor dask`` starts it) against the threads (target ≥ 0.8×), end to end:
  the cluster's start, the workers' imports and their kernels (from JAX's persistent compilation
  cache, which the driver hands to them, filled by an untimed run) are in its time. The same
  for a map 4× as large (160 × 40 gains), where the start costs less per loop.

Equal accuracy: the batched map's rms_error agrees with the plain loop's and the per-point
form's to 1e-9 relative on the loops that converged (on loops with a repulsive fixed point the
oscillation is chaotic or diverges, and any round-off grows: there only the diverged flags must
agree), and the Dask map is bitwise the threads' map. The x4 row also gives the marginal
throughputs (the extra 33 600 loops' time, start-up left out).
"""

from __future__ import annotations

import math
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

import banach  # noqa: F401  (float64)
from banach.control.adaptive import AdaptiveController, simulate_tracking
from banach.experiments import get
from banach.fpt import RFPT
from banach.models.lti import FirstOrderLTI
from banach.sweep import Range, Sweep, rfpt_lti_tracking, run_sweep
from banach.tracking import TrackingLaw

from .common import Result, target_met

NAME = "rfpt-map-sweep"
N_PLAIN = 8
N_JIT = 200
TARGET_PLAIN = 50.0
TARGET_DASK = 0.8
TOL = 1e-9


def the_map(scale: int = 1) -> Sweep:
    """The rfpt-map experiment's full-mode sweep; ``scale`` multiplies the A_c values."""
    exp = get("rfpt-map")
    params = exp.resolve({})
    sweep = exp.sweep(params, quick=False)
    if scale == 1:
        return sweep
    a = sweep.axes["A_c"]
    axes = dict(sweep.axes, A_c=Range(a.low, a.high, a.count * scale, log=True))
    return Sweep(
        target=sweep.target,
        axes=axes,
        fixed=sweep.fixed,
        metrics=sweep.metrics,
        points_per_task=sweep.points_per_task,
    )


def plain_loop(points: list[dict], fixed: dict) -> list[float]:
    """One ``simulate_tracking`` call per closed loop (eager, as written in a script); returns
    each loop's RMS tracking error over its valid steps."""
    dt, steps = fixed["dt"], int(round(fixed["duration"] / fixed["dt"]))
    t = dt * np.arange(steps + 1)
    x_n = fixed["amp"] * np.sin(fixed["omega"] * t)
    nominal = np.stack([x_n[:-1], np.diff(x_n) / dt], axis=1)[:, :, None]
    out = []
    for p in points:
        plant = FirstOrderLTI(c=fixed["c"], d=fixed["d"])
        model = FirstOrderLTI(c=fixed["c"], d=fixed["d"] * p["model_error"])
        rfpt = RFPT(p["K_c"], fixed["B_c"], p["A_c"])
        ctrl = AdaptiveController(model, TrackingLaw(fixed["Lambda"]), rfpt)
        xs, rec = simulate_tracking(
            ctrl, plant, jnp.zeros(1), nominal, dt, max_error=fixed["max_error"]
        )
        valid = np.asarray(rec.valid)
        err = np.asarray(xs[1:, 0]) - x_n[1:]
        out.append(float(np.sqrt(np.sum(np.where(valid, err**2, 0.0)) / max(valid.sum(), 1))))
    return out


def _timed_sweep(sweep: Sweep, **kw) -> tuple[float, object]:
    with tempfile.TemporaryDirectory(prefix="banach-bench-map-") as store:
        t0 = time.perf_counter()
        r = run_sweep(sweep, store, **kw)
        return time.perf_counter() - t0, r


def _bits(df) -> list:
    return [
        df[c].to_numpy().astype(np.float64).view(np.int64).tolist()
        for c in df.columns
        if df[c].dtype.kind == "f"
    ]


def run(repeat: int) -> list[Result]:
    sweep = the_map()
    n = sweep.n_points()
    points = sweep.points()
    fixed = dict(sweep.fixed)

    t0 = time.perf_counter()
    rfpt_lti_tracking.batch({k: np.array([v]) for k, v in {**fixed, **points[0]}.items()})
    compile_batch_s = time.perf_counter() - t0  # a batch of one: the kernel of that shape
    _timed_sweep(sweep)  # compiles the task-shaped kernel
    threads = [_timed_sweep(sweep) for _ in range(repeat)]
    t_threads = float(np.median([t for t, _ in threads]))
    table = threads[0][1].table

    plain_loop(points[:1], fixed)  # first call: tracing and eager-op caches
    t0 = time.perf_counter()
    plain = plain_loop(points[:N_PLAIN], fixed)
    per_plain = (time.perf_counter() - t0) / N_PLAIN

    one = {**fixed, **points[0]}
    rfpt_lti_tracking(one)
    t0 = time.perf_counter()
    jit_rows = [rfpt_lti_tracking({**fixed, **p}) for p in points[:N_JIT]]
    per_jit = (time.perf_counter() - t0) / N_JIT

    # accuracy on the loops that converged: a loop with a repulsive fixed point oscillates
    # chaotically or diverges, and there any round-off (vmap vs one loop) grows to O(1)
    tol_res = get("rfpt-map").resolve({})["residual_tol"]
    converged = (table["diverged"].to_numpy() == 0) & (table["late_residual"].to_numpy() <= tol_res)
    rms = table["rms_error"].to_numpy()

    def rel(n, other):
        m = converged[:n]
        return float(np.max(np.abs(rms[:n][m] - other[m]) / np.abs(other[m]))) if m.any() else 0.0

    diff_plain = rel(N_PLAIN, np.asarray(plain))
    jit_rms = np.array([r["rms_error"] for r in jit_rows])
    diff_jit = rel(N_JIT, jit_rms)
    jit_div = np.array([r["diverged"] for r in jit_rows])
    flags_differ = int(np.sum(jit_div != table["diverged"].to_numpy()[:N_JIT]))
    all_jit = float(np.nanmax(np.abs(rms[:N_JIT] - jit_rms) / np.abs(jit_rms)))

    per_batch = t_threads / n
    common = {
        "loops": n,
        "steps_per_loop": int(round(fixed["duration"] / fixed["dt"])),
        "threads_wall_s": t_threads,
        "threads_wall_spread_s": [min(t for t, _ in threads), max(t for t, _ in threads)],
        "batch_compile_s": compile_batch_s,
        "repeat": repeat,
    }
    ok_plain, ok_jit = diff_plain <= TOL, diff_jit <= TOL and flags_differ == 0
    r_plain = per_plain / per_batch
    out = [
        Result(
            NAME,
            1 / per_batch,
            "loops/s",
            f"plain Python loop of simulate_tracking calls ({N_PLAIN} loops)",
            r_plain,
            target=f">= {TARGET_PLAIN:g}",
            target_met=target_met(r_plain, TARGET_PLAIN, ok_plain),
            note="" if ok_plain else f"ACCURACY CHECK FAILED: rel {diff_plain:.3g} > {TOL:g}",
            extra=common
            | {
                "reference_ms": per_plain * 1e3,
                "banach_ms_per_loop": per_batch * 1e3,
                "max_rel_rms_diff": diff_plain,
                "converged_loops_compared": int(converged[:N_PLAIN].sum()),
            },
        ),
        Result(
            NAME + "/jit-per-point",
            1 / per_batch,
            "loops/s",
            f"one jitted closed loop per call ({N_JIT} loops)",
            per_jit / per_batch,
            note="" if ok_jit else f"ACCURACY CHECK FAILED: rel {diff_jit:.3g} > {TOL:g}",
            extra=common
            | {
                "reference_ms": per_jit * 1e3,
                "banach_ms_per_loop": per_batch * 1e3,
                "max_rel_rms_diff": diff_jit,
                "converged_loops_compared": int(converged[:N_JIT].sum()),
                "diverged_flags_differ": flags_differ,
                "max_rel_rms_diff_every_loop": all_jit,
            },
        ),
    ]

    with tempfile.TemporaryDirectory(prefix="banach-bench-jax-cache-") as cache:
        before = (
            jax.config.jax_compilation_cache_dir,
            jax.config.jax_persistent_cache_min_compile_time_secs,
        )
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)  # as the CLI
        try:
            walls = {}
            for scale in (1, 4):
                big = the_map(scale)
                if scale > 1:
                    _timed_sweep(big)  # the threads' kernel is the same shape: no compilation
                    t_thr = [_timed_sweep(big)[0] for _ in range(max(1, repeat // 2))]
                else:
                    t_thr = [t for t, _ in threads]
                _timed_sweep(big, executor="dask")  # fills the workers' compilation cache
                runs = [_timed_sweep(big, executor="dask") for _ in range(max(1, repeat // 2))]
                t_dask = float(np.median([t for t, _ in runs]))
                t_th = float(np.median(t_thr))
                same = scale > 1 or _bits(runs[0][1].table) == _bits(table)
                ratio = t_th / t_dask
                walls[scale] = (big.n_points(), t_th, t_dask)
                marginal = {}
                if scale > 1:  # the cost of the 3 x 11 200 extra loops: start-up left out
                    (n1, th1, da1), (n4, th4, da4) = walls[1], walls[scale]
                    marginal = {
                        "threads_marginal_loops_per_s": (n4 - n1) / (th4 - th1),
                        "dask_marginal_loops_per_s": (n4 - n1) / (da4 - da1),
                        "marginal_ratio": (th4 - th1) / (da4 - da1),
                    }
                out.append(
                    Result(
                        NAME + ("/dask" if scale == 1 else f"/dask-x{scale}"),
                        big.n_points() / t_dask,
                        "loops/s",
                        f"threads executor ({big.n_points()} loops)",
                        ratio,
                        target=f">= {TARGET_DASK:g}",
                        target_met=target_met(ratio, TARGET_DASK, same),
                        note="" if same else "DASK MAP DIFFERS FROM THE THREADS' MAP",
                        extra={
                            "loops": big.n_points(),
                            "dask_wall_s": t_dask,
                            "threads_wall_s": t_th,
                            "reference_ms": t_th * 1e3,
                            "bitwise_equal_to_threads": same if scale == 1 else None,
                        }
                        | marginal,
                    )
                )
        finally:
            jax.config.update("jax_compilation_cache_dir", before[0])
            jax.config.update("jax_persistent_cache_min_compile_time_secs", before[1])
    for r in out:
        if r.value is not None and not math.isfinite(r.value):
            r.note = (r.note + "; non-finite throughput").strip("; ")
    return out
