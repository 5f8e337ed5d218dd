"""The benchmark runner: ``python -m benchmarks [--json] [--only NAME]… [--repeat K]``.

Prints a table (default) or a JSON list of objects with at least ``name``, ``value``, ``unit``,
``reference`` and ``ratio`` (reference time / banach time, measured in this process; null where
there is no reference), plus ``target``, ``target_met``, ``note`` and absolute times
(``banach_ms``, ``reference_ms``, …). Exit status 1 if a benchmark raised.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import platform
import sys
import traceback

from .common import Result

#: benchmark name -> module (each has ``run(repeat) -> list[Result]``)
BENCHMARKS = {
    "adaptive-loop-vdp": "benchmarks.adaptive_loop",
    "horizon-solve-vdp-G20": "benchmarks.horizon_solve",
    "lti-rhc-run": "benchmarks.lti_rhc",
    "fpi-solve": "benchmarks.fpi_solve",
    "ik-work-precision": "benchmarks.ik",
    "t1dm": "benchmarks.t1dm",
    "stepping": "benchmarks.stepping",
    "riccati-vdp": "benchmarks.riccati",
    "rfpt-map-sweep": "benchmarks.sweep_map",
    "rti-vdp": "benchmarks.rti",
    "cli-startup": "benchmarks.startup",
}


def environment() -> dict:
    """Machine and versions, for the table header and docs/performance.md."""
    import jax
    import jaxlib
    import numpy
    import scipy

    cpu = platform.processor() or "?"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    mem = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal"):
                    mem = round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    env = {
        "cpu": cpu,
        "nproc": os.cpu_count(),
        "mem_gib": mem,
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "backend": jax.default_backend(),
        "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
        "jax_devices": jax.local_device_count(),
    }
    for name in ("numba", "casadi"):
        try:
            env[name] = importlib.import_module(name).__version__
        except ImportError:
            env[name] = None
    return env


def _fmt(x, digits=3):
    if x is None:
        return "-"
    if isinstance(x, float):
        if not math.isfinite(x):
            return str(x)
        return f"{x:.0f}" if abs(x) >= 10**digits else f"{x:.{digits}g}"
    return str(x)


def table(results: list[Result]) -> str:
    head = (
        "benchmark",
        "banach",
        "reference",
        "ref. time",
        "ratio",
        "target",
        "met",
        "accuracy / note",
    )
    rows = []
    for r in results:
        ex = r.extra
        ref_t = ex.get("reference_ms")
        acc = ""
        if "max_abs_x_diff" in ex:
            acc = f"max|dx| {ex['max_abs_x_diff']:.1e}"
        elif "objective_rel_diff" in ex:
            acc = f"obj rel {ex['objective_rel_diff']:.1e}"
        if r.name.startswith("horizon") and "banach_grad_norm" in ex and r.name.endswith("G20"):
            acc += f"; |gradPhi| {ex['banach_grad_norm']:.1e} in {ex['banach_iterations']} it"
        if "first_compile_s" in ex and not r.name.endswith("compile"):
            acc = f"first run: run_s {ex['first_run_s']:.2f}, wall {ex['first_wall_s']:.1f} s"
        note = "; ".join(s for s in (acc, r.note) if s)
        rows.append(
            (
                r.name,
                f"{_fmt(r.value)} {r.unit}" if r.value is not None else "-",
                r.reference or "-",
                f"{_fmt(ref_t)} ms" if ref_t is not None else "-",
                f"{r.ratio:.3g}x" if r.ratio is not None else "-",
                r.target or "-",
                {True: "yes", False: "NO", None: "-"}[r.target_met],
                note,
            )
        )
    widths = [
        max(len(h), *(len(row[i]) for row in rows)) if rows else len(h) for i, h in enumerate(head)
    ]
    line = lambda cells: "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths)) + " |"  # noqa: E731
    out = [line(head), "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
    out += [line(row) for row in rows]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="print a JSON list instead of a table")
    ap.add_argument(
        "--only",
        action="append",
        metavar="NAME",
        choices=sorted(BENCHMARKS),
        help="run only this benchmark (repeatable): " + ", ".join(BENCHMARKS),
    )
    ap.add_argument(
        "--repeat",
        type=int,
        default=7,
        metavar="K",
        help="timed samples per function (median reported; default 7)",
    )
    ap.add_argument("--list", action="store_true", help="list the benchmark names and exit")
    ap.add_argument(
        "--cpu-devices",
        type=int,
        default=os.cpu_count() or 1,
        metavar="N",
        help="CPU devices JAX gets (banach.batch.use_cpu_cores; default one per core): "
        "batched rows with a '/sharded' suffix split their batch over them, every "
        "other row runs on device 0 as with one device",
    )
    args = ap.parse_args(argv)
    if args.list:
        print("\n".join(BENCHMARKS))
        return 0
    if args.repeat < 1:
        ap.error(f"--repeat={args.repeat}: must be >= 1")
    if args.cpu_devices < 1:
        ap.error(f"--cpu-devices={args.cpu_devices}: must be >= 1")
    from banach.batch import use_cpu_cores

    use_cpu_cores(args.cpu_devices)  # before the first JAX operation (environment() is one)
    names = args.only or list(BENCHMARKS)
    if not args.json:
        env = environment()
        print("banach benchmarks — " + ", ".join(f"{k} {v}" for k, v in env.items()), flush=True)
    results: list[Result] = []
    failed = False
    for name in names:
        if not args.json:
            print(f"running {name} (repeat {args.repeat}) …", file=sys.stderr, flush=True)
        try:
            results += importlib.import_module(BENCHMARKS[name]).run(args.repeat)
        except Exception as exc:  # a broken benchmark is a row, not a crash of the others
            failed = True
            traceback.print_exc(file=sys.stderr)
            results.append(
                Result(name, None, "", None, None, note=f"ERROR: {type(exc).__name__}: {exc}")
            )
    if args.json:
        print(json.dumps([r.as_json() for r in results], indent=2, allow_nan=True))
    else:
        print(table(results))
        print(
            "ratio = reference time / banach time, same process, medians; >1 means banach is "
            "faster."
        )
    return 1 if failed else 0
