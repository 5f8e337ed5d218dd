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
  loops per second); timed on ``N_PLAIN`` points spread over the map;
- the per-point form of the same target (one jitted closed loop per call, the sweep's engine
  before batched targets), on ``N_JIT`` points spread over the map: ratio reported, no target;
- ``executor="dask"`` against the threads (target ≥ 0.8×), two ways: ``/dask`` on a running
  local cluster of one single-threaded worker process per core (``scheduler=`` its address; its
  workers built their kernels in an untimed sweep), ``/dask-new-cluster`` on a new local cluster
  per sweep, as ``banach sweep --executor dask`` without an address starts it: the cluster's
  start, the workers' imports and kernels (loaded from JAX's persistent compilation cache, which
  the driver hands to them, filled by the untimed sweep) are in its time.

Equal accuracy: the batched map's rms_error agrees with the plain loop's and the per-point
form's to 1e-9 relative on the loops that converged (on loops with a repulsive fixed point the
oscillation is chaotic or diverges, and any round-off grows: there only the diverged flags must
agree), and the Dask map is bitwise the threads' map.
"""

from __future__ import annotations

import math
import os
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
N_PLAIN = 12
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


def _sample(n: int, k: int) -> np.ndarray:
    """``k`` point indices spread evenly over the map (every part of it, not one corner)."""
    return np.unique(np.linspace(0, n - 1, k).round().astype(int))


def _dask_rows(sweep: Sweep, t_threads: float, table, repeat: int) -> list[Result]:
    """The Dask rows: a running local cluster (warm workers) and a new one per sweep."""
    import logging

    from distributed import LocalCluster

    n = sweep.n_points()
    workers = os.cpu_count() or 1
    rows = []
    with LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
        silence_logs=logging.ERROR,
    ) as cluster:
        address = cluster.scheduler_address
        _timed_sweep(sweep, executor="dask", scheduler=address)  # the workers build the kernel
        runs = [_timed_sweep(sweep, executor="dask", scheduler=address) for _ in range(repeat)]
    t_warm = float(np.median([t for t, _ in runs]))
    same = _bits(runs[0][1].table) == _bits(table)
    cold = _timed_sweep(sweep, executor="dask", workers=workers)[0]
    for suffix, t, what in (
        ("/dask", t_warm, f"a running local cluster of {workers} worker processes"),
        ("/dask-new-cluster", cold, f"a new local cluster of {workers} worker processes"),
    ):
        ratio = t_threads / t
        rows.append(
            Result(
                NAME + suffix,
                n / t,
                "loops/s",
                f"threads executor ({n} loops; Dask: {what})",
                ratio,
                target=f">= {TARGET_DASK:g}",
                target_met=target_met(ratio, TARGET_DASK, same),
                note="" if same else "DASK MAP DIFFERS FROM THE THREADS' MAP",
                extra={
                    "loops": n,
                    "dask_wall_s": t,
                    "threads_wall_s": t_threads,
                    "reference_ms": t_threads * 1e3,
                    "bitwise_equal_to_threads": same,
                    "dask_workers": workers,
                    "dask_runs": repeat if suffix == "/dask" else 1,
                },
            )
        )
    return rows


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

    i_plain, i_jit = _sample(n, N_PLAIN), _sample(n, N_JIT)
    plain_loop(points[:1], fixed)  # first call: tracing and eager-op caches
    t0 = time.perf_counter()
    plain = np.asarray(plain_loop([points[i] for i in i_plain], fixed))
    per_plain = (time.perf_counter() - t0) / len(i_plain)

    rfpt_lti_tracking({**fixed, **points[0]})
    t0 = time.perf_counter()
    jit_rows = [rfpt_lti_tracking({**fixed, **points[i]}) for i in i_jit]
    per_jit = (time.perf_counter() - t0) / len(i_jit)

    # accuracy on the loops that converged: a loop with a repulsive fixed point oscillates
    # chaotically or diverges, and there any round-off (vmap vs one loop) grows to O(1)
    tol_res = get("rfpt-map").resolve({})["residual_tol"]
    converged = (table["diverged"].to_numpy() == 0) & (table["late_residual"].to_numpy() <= tol_res)
    rms = table["rms_error"].to_numpy()

    def rel(idx, other):
        m = converged[idx]
        return float(np.max(np.abs(rms[idx][m] - other[m]) / np.abs(other[m]))) if m.any() else None

    diff_plain = rel(i_plain, plain)
    jit_rms = np.array([r["rms_error"] for r in jit_rows])
    diff_jit = rel(i_jit, jit_rms)
    jit_div = np.array([r["diverged"] for r in jit_rows])
    flags_differ = int(np.sum(jit_div != table["diverged"].to_numpy()[i_jit]))
    all_jit = float(np.nanmax(np.abs(rms[i_jit] - jit_rms) / np.abs(jit_rms)))

    per_batch = t_threads / n
    common = {
        "loops": n,
        "steps_per_loop": int(round(fixed["duration"] / fixed["dt"])),
        "threads_wall_s": t_threads,
        "threads_wall_spread_s": [min(t for t, _ in threads), max(t for t, _ in threads)],
        "batch_compile_s": compile_batch_s,
        "repeat": repeat,
    }
    ok_plain = diff_plain is not None and diff_plain <= TOL
    ok_jit = diff_jit is not None and diff_jit <= TOL and flags_differ == 0
    r_plain = per_plain / per_batch
    out = [
        Result(
            NAME,
            1 / per_batch,
            "loops/s",
            f"plain Python loop of simulate_tracking calls ({len(i_plain)} loops)",
            r_plain,
            target=f">= {TARGET_PLAIN:g}",
            target_met=target_met(r_plain, TARGET_PLAIN, ok_plain),
            note="" if ok_plain else f"ACCURACY CHECK FAILED: rel {diff_plain} > {TOL:g}",
            extra=common
            | {
                "reference_ms": per_plain * 1e3,
                "banach_ms_per_loop": per_batch * 1e3,
                "max_rel_rms_diff": diff_plain,
                "converged_loops_compared": int(converged[i_plain].sum()),
            },
        ),
        Result(
            NAME + "/jit-per-point",
            1 / per_batch,
            "loops/s",
            f"one jitted closed loop per call ({len(i_jit)} loops)",
            per_jit / per_batch,
            note="" if ok_jit else f"ACCURACY CHECK FAILED: rel {diff_jit} > {TOL:g}",
            extra=common
            | {
                "reference_ms": per_jit * 1e3,
                "banach_ms_per_loop": per_batch * 1e3,
                "max_rel_rms_diff": diff_jit,
                "converged_loops_compared": int(converged[i_jit].sum()),
                "diverged_flags_differ": flags_differ,
                "max_rel_rms_diff_every_loop": all_jit,
            },
        ),
    ]
    try:
        import distributed  # noqa: F401
    except ImportError:
        out.append(
            Result(
                NAME + "/dask",
                None,
                "loops/s",
                "threads executor",
                None,
                note="skipped: Dask is not installed (pip install 'banach[dask]')",
            )
        )
        return out
    with tempfile.TemporaryDirectory(prefix="banach-bench-jax-cache-") as cache:
        before = (
            jax.config.jax_compilation_cache_dir,
            jax.config.jax_persistent_cache_min_compile_time_secs,
        )
        jax.config.update("jax_compilation_cache_dir", cache)  # handed to the Dask workers
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)  # as the CLI
        try:
            out += _dask_rows(sweep, t_threads, table, repeat)
        finally:
            jax.config.update("jax_compilation_cache_dir", before[0])
            jax.config.update("jax_persistent_cache_min_compile_time_secs", before[1])
    for r in out:
        if r.value is not None and not math.isfinite(r.value):
            r.note = (r.note + "; non-finite throughput").strip("; ")
    return out
