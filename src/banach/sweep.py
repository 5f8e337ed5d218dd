"""Parameter sweeps: many closed loops, a resumable store, one tidy table (docs/guide/sweeps.md).

A :class:`Sweep` is a target — an importable module-level function ``module:function`` that takes
a dict of parameters and returns a dict of float metrics — fixed parameters, axes (grids, ranges
with a count, random or Latin-hypercube samples with a seed) and the metrics to keep. Its points
are cut into tasks of ``points_per_task`` consecutive points; :func:`run_sweep` runs the tasks
that its store does not hold yet, on threads (the default, no extra dependency) or processes, and
writes each task's rows to its own Parquet file as soon as the task ends::

    DIR/manifest.json              the sweep's fingerprint and definition, versions, task count
    DIR/parts/task-NNNNNN.parquet  one per finished task (written to a temporary name, then
                                   ``os.replace``: a part exists == the task is done)
    DIR/results.parquet            at the end: every point, one row each (tidy)
    DIR/grid.nc                    at the end, for sweeps of grids and ranges only: an xarray
                                   dataset with the axes as dimensions (netCDF3, scipy engine)

A rerun on the same store runs only the missing tasks; its results are bitwise those of an
uninterrupted run. A store made by a different sweep is refused unless ``restart=True``.
A point whose target raises is recorded (its ``error`` column) and never stops the sweep.

Workers get only the target's import path and plain data (never a jitted function: that would
recompile per task: docs/decisions.md, "Sweeps: Engines"); a JAX target builds its kernel once per
process (:func:`rfpt_lti_tracking`). A *batched target* — one with a ``batch`` attribute, as
:func:`rfpt_lti_tracking` has — is called once per task with every point's parameters as NumPy
arrays and runs them as one ``vmap`` (:func:`run_task`). Nothing here imports JAX until a JAX
target runs.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import datetime as _dt
import hashlib
import importlib
import json
import math
import multiprocessing
import os
import pathlib
import platform
import re
import shutil
import sys
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from ._toml import read_toml

__all__ = [
    "SweepError",
    "Grid",
    "Range",
    "Random",
    "LHS",
    "Sweep",
    "SweepResult",
    "load_sweep",
    "run_sweep",
    "load_results",
    "task_seeds",
    "rfpt_lti_tracking",
    "MANIFEST",
    "RESULTS",
    "GRID",
]

FORMAT = "banach-sweep/1"
MANIFEST = "manifest.json"
RESULTS = "results.parquet"
GRID = "grid.nc"
PARTS = "parts"
EXECUTORS = ("threads", "processes", "dask")
#: the parameter every point is given besides its axes and fixed values (see :func:`task_seeds`)
SEED_KEY = "seed"
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_RESERVED = {"task", "point", SEED_KEY, "error"}
#: the most points a sweep may define: its points are listed in memory when it starts
MAX_POINTS = 10**7


class SweepError(ValueError):
    """A bad sweep definition, target or store (the CLI: exit status 2, one line)."""


# ------------------------------------------------------------------------------------------- axes
def _number(where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SweepError(f"{where} = {value!r}: must be a finite number")
    return float(value)


def _bounds(where: str, lo: Any, hi: Any, log: bool) -> tuple[float, float]:
    lo, hi = _number(f"{where} low", lo), _number(f"{where} high", hi)
    if not lo < hi:
        raise SweepError(f"{where} = [{lo!r}, {hi!r}]: must be [low, high] with low < high")
    if log and lo <= 0:
        raise SweepError(f"{where} = [{lo!r}, {hi!r}]: log = true needs 0 < low < high")
    if not isinstance(log, bool):
        raise SweepError(f"{where}: log = {log!r}: must be true or false")
    return lo, hi


@dataclasses.dataclass(frozen=True)
class Grid:
    """The listed values (numbers, strings or booleans), each once."""

    values: tuple

    def __post_init__(self):
        object.__setattr__(self, "values", tuple(self.values))

    def check(self, name: str) -> None:
        where = f"axes.{name}"
        if not self.values:
            raise SweepError(f"{where} = []: an axis needs at least one value")
        for v in self.values:
            if not isinstance(v, (bool, int, float, str)):
                raise SweepError(f"{where}: value {v!r} must be a number, a string or a boolean")
            if isinstance(v, float) and not math.isfinite(v):
                raise SweepError(f"{where}: value {v!r} must be finite")
        if len(set(self.values)) != len(self.values):
            raise SweepError(f"{where} = {list(self.values)!r}: a value is listed twice")
        kinds = {
            str if isinstance(v, str) else bool if isinstance(v, bool) else float
            for v in self.values
        }
        if len(kinds) > 1:
            raise SweepError(f"{where} = {list(self.values)!r}: values of mixed types")

    def points(self) -> list:
        return list(self.values)

    def spec(self) -> dict:
        return {"grid": list(self.values)}


@dataclasses.dataclass(frozen=True)
class Range:
    """``count`` values from ``low`` to ``high`` inclusive, evenly spaced (``log``: in log)."""

    low: float
    high: float
    count: int
    log: bool = False

    def check(self, name: str) -> None:
        where = f"axes.{name}"
        c = self.count
        if isinstance(c, bool) or not isinstance(c, int) or c < 1:
            raise SweepError(f"{where}: count = {c!r}: must be a positive integer")
        if c > MAX_POINTS:
            raise SweepError(
                f"{where}: count = {c}: must be at most {MAX_POINTS} (a sweep's points are "
                "listed in memory; split a larger study into several sweeps)"
            )
        if c == 1:
            _number(f"{where} low", self.low)
            return
        _bounds(f"{where} range", self.low, self.high, self.log)

    def points(self) -> list[float]:
        import numpy as np

        if self.count == 1:
            return [float(self.low)]
        if self.log:
            return [float(v) for v in np.geomspace(self.low, self.high, self.count)]
        return [float(v) for v in np.linspace(self.low, self.high, self.count)]

    def spec(self) -> dict:
        return {"range": [self.low, self.high], "count": self.count, "log": self.log}


@dataclasses.dataclass(frozen=True)
class Random:
    """Independent uniform samples in [low, high] (``log``: uniform in log)."""

    low: float
    high: float
    log: bool = False

    kind = "random"

    def check(self, name: str) -> None:
        _bounds(f"axes.{name} {self.kind}", self.low, self.high, self.log)

    def scale(self, u):
        import numpy as np

        if self.log:
            return np.exp(np.log(self.low) + u * (np.log(self.high) - np.log(self.low)))
        return self.low + u * (self.high - self.low)

    def spec(self) -> dict:
        return {self.kind: [self.low, self.high], "log": self.log}


@dataclasses.dataclass(frozen=True)
class LHS(Random):
    """Latin-hypercube samples in [low, high] (``scipy.stats.qmc.LatinHypercube``, jointly over
    every LHS axis of the sweep; ``log``: in log)."""

    kind = "lhs"


Axis = Grid | Range | Random | LHS
_KINDS = ("grid", "range", "random", "lhs")


def _check_kind(where: str, value, default) -> None:
    """A value of a target's parameter must be of its default's kind: a number (an int where
    the default is an int), a string or a boolean."""
    if isinstance(default, bool):
        ok, kind = isinstance(value, bool), "a boolean"
    elif isinstance(default, int):
        ok, kind = isinstance(value, int) and not isinstance(value, bool), "an integer"
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        kind = "a number"
    elif isinstance(default, str):
        ok, kind = isinstance(value, str), "a string"
    else:
        return
    if not ok:
        raise SweepError(f"{where}: value {value!r} must be {kind} (the default is {default!r})")


def _axis_from(name: str, raw: Any) -> Axis:
    where = f"axes.{name}"
    if isinstance(raw, (Grid, Range, Random)):
        return raw
    if isinstance(raw, (list, tuple)):
        return Grid(tuple(raw))
    if not isinstance(raw, Mapping):
        raise SweepError(
            f"{where} = {raw!r}: expected a list of values or a table with one of "
            f"{', '.join(_KINDS)}"
        )
    kinds = [k for k in raw if k in _KINDS]
    unknown = [k for k in raw if k not in (*_KINDS, "count", "log")]
    if unknown:
        raise SweepError(
            f"{where}: unknown key {unknown[0]!r} (an axis is a list, or a table with one of "
            f"{', '.join(_KINDS)}, and count / log)"
        )
    if len(kinds) != 1:
        raise SweepError(
            f"{where}: needs exactly one of {', '.join(_KINDS)}, got {kinds or 'none'}"
        )
    kind, value = kinds[0], raw[kinds[0]]
    log = raw.get("log", False)
    if kind == "grid":
        if not isinstance(value, (list, tuple)):
            raise SweepError(f"{where}: grid = {value!r}: must be a list of values")
        return Grid(tuple(value))
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise SweepError(f"{where}: {kind} = {value!r}: must be [low, high]")
    if kind == "range":
        if "count" not in raw:
            raise SweepError(f"{where}: a range needs a count (e.g. count = 5)")
        return Range(value[0], value[1], raw["count"], log)
    if "count" in raw:
        raise SweepError(
            f"{where}: count = {raw['count']!r}: {kind} axes take the sweep's samples, not a count"
        )
    return (LHS if kind == "lhs" else Random)(value[0], value[1], log)


# ------------------------------------------------------------------------------------------ targets
def _resolve_target(target: str) -> Callable:
    if not isinstance(target, str) or not re.fullmatch(
        r"[A-Za-z_][\w.]*:[A-Za-z_]\w*", target.strip()
    ):
        raise SweepError(
            f"target = {target!r}: expected 'module:function' (e.g. banach.sweep:rfpt_lti_tracking)"
        )
    module, _, name = target.strip().partition(":")
    try:
        mod = importlib.import_module(module)
    except ImportError as e:
        raise SweepError(f"target = {target!r}: cannot import module {module} ({e})") from None
    fn = getattr(mod, name, None)
    if fn is None or not callable(fn):
        raise SweepError(f"target = {target!r}: module {module} has no function {name}")
    return fn


# -------------------------------------------------------------------------------------------- sweep
@dataclasses.dataclass(frozen=True)
class Sweep:
    """A sweep definition: the same fields as the TOML file (:func:`load_sweep`).

    ``axes`` maps a parameter name to a :class:`Grid` (or a plain list), :class:`Range`,
    :class:`Random` or :class:`LHS`. The points are the Cartesian product of the grids and ranges
    (in the order given, the last fastest), each combined with ``samples`` sample points of the
    random and LHS axes (drawn once from ``seed``). ``metrics`` (empty: all the target returns)
    are the metrics kept. ``units`` (optional) names the unit of an axis or metric (the netCDF
    ``units`` attribute); a target's own ``UNITS`` dict is the default.
    """

    target: str
    axes: Mapping[str, Any]
    fixed: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    metrics: Sequence[str] = ()
    seed: int = 0
    samples: int | None = None
    points_per_task: int = 8
    units: Mapping[str, str] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.axes, Mapping):
            raise SweepError(f"axes = {self.axes!r}: must be a table of NAME = axis")
        axes = {str(k): _axis_from(str(k), v) for k, v in self.axes.items()}
        object.__setattr__(self, "axes", axes)
        object.__setattr__(self, "fixed", dict(self.fixed))
        object.__setattr__(self, "units", dict(self.units))
        if isinstance(self.metrics, str):
            raise SweepError(f"metrics = {self.metrics!r}: must be a list of metric names")
        object.__setattr__(self, "metrics", tuple(self.metrics))
        self._check()

    def _check(self) -> None:
        if not self.axes:
            raise SweepError("axes: a sweep needs at least one axis")
        for name, axis in self.axes.items():
            if not _NAME.fullmatch(name) or name in _RESERVED:
                raise SweepError(
                    f"axes.{name}: not a usable parameter name (reserved: {sorted(_RESERVED)})"
                )
            if name in self.fixed:
                raise SweepError(f"axes.{name}: also a fixed parameter")
            axis.check(name)
        for name, value in self.fixed.items():
            if not _NAME.fullmatch(name) or name in _RESERVED:
                raise SweepError(f"fixed.{name}: not a usable parameter name")
            if not isinstance(value, (bool, int, float, str)):
                raise SweepError(f"fixed.{name} = {value!r}: must be a number, string or boolean")
        for m in self.metrics:
            if not isinstance(m, str) or not _NAME.fullmatch(m) or m in _RESERVED:
                raise SweepError(f"metrics: {m!r} is not a usable metric name")
        for key, value in (("seed", self.seed), ("points_per_task", self.points_per_task)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise SweepError(f"{key} = {value!r}: must be a non-negative integer")
        if self.points_per_task < 1:
            raise SweepError(f"points_per_task = {self.points_per_task}: must be at least 1")
        sampled = [n for n, a in self.axes.items() if isinstance(a, Random)]
        s = self.samples
        if sampled:
            if isinstance(s, bool) or not isinstance(s, int) or s < 1:
                raise SweepError(
                    f"samples = {s!r}: must be a positive integer (axes {', '.join(sampled)} "
                    "are sampled)"
                )
        elif s is not None:
            raise SweepError(f"samples = {s!r}: no random or lhs axis to sample")
        n_points = math.prod(
            len(a.values) if isinstance(a, Grid) else a.count
            for a in self.axes.values()
            if not isinstance(a, Random)
        ) * (s if sampled else 1)
        if n_points > MAX_POINTS:
            raise SweepError(
                f"the axes define {n_points} points: must be at most {MAX_POINTS} (a sweep's "
                "points are listed in memory; split a larger study into several sweeps)"
            )
        fn = _resolve_target(self.target)
        known = getattr(fn, "PARAMETERS", None)
        if known is not None:
            for name in (*self.axes, *self.fixed):
                if name not in known:
                    raise SweepError(
                        f"axes/fixed {name}: target {self.target} has no parameter {name!r} "
                        f"(it has {', '.join(known)})"
                    )
            for name, axis in self.axes.items():
                if isinstance(axis, Grid):
                    for v in axis.values:
                        _check_kind(f"axes.{name}", v, known[name])
            for name, value in self.fixed.items():
                _check_kind(f"fixed.{name}", value, known[name])
        offered = getattr(fn, "METRICS", None)
        if offered is not None:
            for m in self.metrics:
                if m not in offered:
                    raise SweepError(
                        f"metrics: target {self.target} has no metric {m!r} (it has "
                        f"{', '.join(offered)})"
                    )

    # ---- the points
    @property
    def is_grid(self) -> bool:
        """Only grids and ranges: the results form an array with the axes as dimensions."""
        return not any(isinstance(a, Random) for a in self.axes.values())

    def grid_axes(self) -> dict[str, list]:
        return {n: a.points() for n, a in self.axes.items() if not isinstance(a, Random)}

    def points(self) -> list[dict]:
        """Every point's axis values, in order (the point index is the position)."""
        import itertools

        import numpy as np

        grid = self.grid_axes()
        combos = [dict(zip(grid, c)) for c in itertools.product(*grid.values())]
        sampled = {n: a for n, a in self.axes.items() if isinstance(a, Random)}
        if not sampled:
            return combos
        n = self.samples
        draws: dict[str, Any] = {}
        lhs = [k for k, a in sampled.items() if isinstance(a, LHS)]
        if lhs:
            from scipy.stats import qmc

            rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(0,)))
            u = qmc.LatinHypercube(d=len(lhs), rng=rng).random(n)
            for j, k in enumerate(lhs):
                draws[k] = sampled[k].scale(u[:, j])
        rnd = [k for k, a in sampled.items() if not isinstance(a, LHS)]
        if rnd:
            rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(1,)))
            u = rng.random((n, len(rnd)))
            for j, k in enumerate(rnd):
                draws[k] = sampled[k].scale(u[:, j])
        samples = [{k: float(draws[k][i]) for k in sampled} for i in range(n)]
        return [{**c, **s} for c in combos for s in samples]

    def n_points(self) -> int:
        n = math.prod(len(a.points()) for a in self.axes.values() if not isinstance(a, Random))
        return n * (self.samples or 1)

    def n_tasks(self) -> int:
        return -(-self.n_points() // self.points_per_task)

    # ---- identity
    def definition(self) -> dict:
        """The sweep as plain JSON data (what the fingerprint is taken of)."""
        return {
            "target": self.target.strip(),
            "axes": {n: a.spec() for n, a in self.axes.items()},
            "fixed": dict(self.fixed),
            "metrics": list(self.metrics),
            "seed": self.seed,
            "samples": self.samples,
            "points_per_task": self.points_per_task,
        }

    def fingerprint(self) -> str:
        text = json.dumps(self.definition(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


_TOP = {f.name for f in dataclasses.fields(Sweep)}


def load_sweep(source: os.PathLike | str | Mapping) -> Sweep:
    """A :class:`Sweep` from a TOML file (path) or the equivalent dict."""
    where = "sweep"
    if isinstance(source, Mapping):
        data = dict(source)
    else:
        where = os.fspath(source)
        data = read_toml(source, "sweep", SweepError)
    for key in data:
        if key not in _TOP:
            raise SweepError(f"{where}: unknown key {key!r} (expected {', '.join(sorted(_TOP))})")
    if "target" not in data:
        raise SweepError(f"{where}: no target (e.g. target = 'banach.sweep:rfpt_lti_tracking')")
    if "axes" not in data:
        raise SweepError(f"{where}: no [axes] table")
    return Sweep(**data)


# -------------------------------------------------------------------------------------------- tasks
def task_seeds(seed: int, task: int, n: int) -> list[int]:
    """The seeds of a task's ``n`` points: from ``SeedSequence(seed, spawn_key=(2, task))``, so a
    point's seed depends only on the sweep seed, its task and its place there, not on which
    worker or run computes it."""
    import numpy as np

    state = np.random.SeedSequence(seed, spawn_key=(2, task)).generate_state(n, np.uint32)
    return [int(s) for s in state]


def _task_points(sweep: Sweep, points: list[dict], task: int) -> list[dict]:
    lo = task * sweep.points_per_task
    chunk = points[lo : lo + sweep.points_per_task]
    seeds = task_seeds(sweep.seed, task, len(chunk))
    return [
        {"point": lo + i, SEED_KEY: s, "params": {**sweep.fixed, **p, SEED_KEY: s}}
        for i, (p, s) in enumerate(zip(chunk, seeds))
    ]


def run_task(
    target: str,
    task: int,
    points: list[dict],
    metrics: Sequence[str],
    pad_to: int | None = None,
    jax_cache: tuple[str, float] | None = None,
) -> list[dict]:
    """Run one task's points (a plain module-level function: what a worker is sent).

    Returns one row per point: ``task``, ``point``, ``seed``, the metrics (float) and ``error``
    (None, or ``"ExcType: message"`` when the target raised or returned something else than a
    dict of numbers — that point's metrics are then NaN).

    A target with a ``batch`` attribute (a *batched target*) is called once for the whole task:
    ``target.batch({name: NumPy array of the points' values})`` returns ``{metric: array}``,
    one value per point. The columns are first padded to ``pad_to`` points with copies of the
    last point (dropped from the result), so that every task of a sweep has one shape: one
    compiled kernel per worker process. A batch that raises is run again point by point (the
    target itself), so a failing point is recorded as it would be by a plain target.
    ``jax_cache``: ``(directory, minimum compile seconds)`` of JAX's persistent compilation cache,
    set in a worker process before the target compiles (the driver's, for process and Dask
    workers).
    """
    if pad_to is not None and (
        isinstance(pad_to, bool) or not isinstance(pad_to, int) or pad_to < 1
    ):
        raise SweepError(f"run_task: pad_to={pad_to!r}: must be None or a positive integer")
    if jax_cache is not None:
        try:
            where, min_s = jax_cache
            where, min_s = str(where), float(min_s)
        except (TypeError, ValueError):
            raise SweepError(
                f"run_task: jax_cache={jax_cache!r}: must be None or (directory, minimum compile "
                "seconds)"
            ) from None
        _use_jax_cache(where, min_s)
    fn = _resolve_target(target)
    batch = getattr(fn, "batch", None)
    if callable(batch) and points:
        rows = _run_batch(batch, task, points, metrics, pad_to)
        if rows is not None:
            return rows
    rows = []
    for p in points:
        row: dict = {"task": task, "point": p["point"], SEED_KEY: p[SEED_KEY], "error": None}
        try:
            out = fn(dict(p["params"]))
            if not isinstance(out, Mapping):
                raise TypeError(f"the target returned {type(out).__name__}, not a dict of metrics")
            keep = list(metrics) if metrics else sorted(out)
            values = {}
            for m in keep:
                if m not in out:
                    raise KeyError(f"the target returned no metric {m!r} (it has {sorted(out)})")
                values[m] = float(out[m])
            row["metrics"] = values
        except Exception as e:  # a failing point is a result
            row["error"] = _error_text(e)
            row["metrics"] = {}
        rows.append(row)
    return rows


def _error_text(e: BaseException) -> str:
    return f"{type(e).__name__}: {' '.join(str(e).split())}"[:2000]


def _run_batch(batch, task, points, metrics, pad_to) -> list[dict] | None:
    """The rows of one call of a batched target; None when the batch raised (the caller then
    runs the points one by one). A result that is not one number per point per metric is an
    error of every point (a bug of the target, not of a point)."""
    import numpy as np

    n = len(points)
    size = max(n, pad_to or 0)
    names = list(points[0]["params"])
    for p in points:
        if list(p["params"]) != names:  # the same keys for every point of a sweep
            return None
    columns = {}
    for k in names:
        values = [p["params"][k] for p in points]
        values += [values[-1]] * (size - n)
        columns[k] = np.asarray(values)
    try:
        out = batch(columns)
    except Exception:  # retried point by point: the rows then say which point failed
        return None
    error = None
    values: dict = {}
    if not isinstance(out, Mapping):
        error = TypeError(f"the batch returned {type(out).__name__}, not a dict of metric arrays")
    else:
        keep = list(metrics) if metrics else sorted(out)
        for m in keep:
            if m not in out:
                error = KeyError(f"the batch returned no metric {m!r} (it has {sorted(out)})")
                break
            try:
                v = np.asarray(out[m], dtype=np.float64)
            except (TypeError, ValueError):
                v = None
            if v is None or v.shape != (size,):
                error = TypeError(
                    f"the batch returned metric {m!r} of shape {np.shape(out[m])}: must be "
                    f"({size},), one number per point"
                )
                break
            values[m] = v[:n]
    rows = []
    for i, p in enumerate(points):
        row: dict = {"task": task, "point": p["point"], SEED_KEY: p[SEED_KEY], "error": None}
        if error is not None:
            row["error"], row["metrics"] = _error_text(error), {}
        else:
            row["metrics"] = {m: float(v[i]) for m, v in values.items()}
        rows.append(row)
    return rows


_CACHE_SET: list = []


def _use_jax_cache(where: str, min_compile_s: float) -> None:
    """Point JAX's persistent compilation cache at ``where`` in this process (once)."""
    if _CACHE_SET:
        return
    with _KERNEL_LOCK:
        if _CACHE_SET:
            return
        with contextlib.suppress(Exception):  # a cache that cannot be used only costs time
            import jax

            if not jax.config.jax_compilation_cache_dir:
                jax.config.update("jax_compilation_cache_dir", where)
                jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_s)
        _CACHE_SET.append(where)


def _driver_jax_cache() -> tuple[str, float] | None:
    """This process's persistent compilation cache, to hand to process and Dask workers (None:
    none set, or JAX not imported: the target then compiles without one)."""
    jax = sys.modules.get("jax")
    if jax is None:
        return None
    where = jax.config.jax_compilation_cache_dir
    if not where:
        return None
    return str(where), float(jax.config.jax_persistent_cache_min_compile_time_secs)


# -------------------------------------------------------------------------------------------- store
def _versions() -> dict:
    from importlib import metadata

    from . import __version__

    out = {"banach": __version__, "python": platform.python_version()}
    for dist in ("jax", "jaxlib", "numpy", "scipy", "pyarrow", "pandas", "xarray"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    return out


def _write_atomic(path: pathlib.Path, write: Callable[[pathlib.Path], None]) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{threading.get_ident()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _open_store(sweep: Sweep, store: pathlib.Path, restart: bool) -> None:
    """Check (or create) the store's manifest; a different sweep's store only with restart."""
    if store.exists() and not store.is_dir():
        raise SweepError(f"store {store}: exists and is not a directory")
    manifest = store / MANIFEST
    fp = sweep.fingerprint()
    if store.is_dir() and any(store.iterdir()):
        if not manifest.is_file():
            raise SweepError(f"store {store}: a non-empty directory that is not a sweep store")
        try:
            old = json.loads(manifest.read_text(encoding="utf-8"))
        except ValueError as e:
            raise SweepError(f"store {store}: {MANIFEST} is not valid JSON ({e})") from None
        if old.get("fingerprint") == fp and old.get("format") == FORMAT:
            return
        if not restart:
            raise SweepError(
                f"store {store}: holds a different sweep (fingerprint "
                f"{str(old.get('fingerprint'))[:12]}, this one {fp[:12]}); use --restart "
                "(restart=True) to discard it, or another --store"
            )
        for name in (PARTS, RESULTS, GRID, MANIFEST):
            p = store / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    try:
        store.mkdir(parents=True, exist_ok=True)
        (store / PARTS).mkdir(exist_ok=True)
    except OSError as e:
        raise SweepError(f"store {store}: cannot create it ({e.strerror})") from None
    data = {
        "format": FORMAT,
        "fingerprint": fp,
        "sweep": sweep.definition(),
        "tasks": sweep.n_tasks(),
        "points": sweep.n_points(),
        "versions": _versions(),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    _write_atomic(manifest, lambda p: p.write_text(json.dumps(data, indent=2) + "\n"))


def _part_path(store: pathlib.Path, task: int) -> pathlib.Path:
    return store / PARTS / f"task-{task:06d}.parquet"


def _done(store: pathlib.Path) -> set[int]:
    found = set()
    for p in (store / PARTS).glob("task-*.parquet"):
        m = re.fullmatch(r"task-(\d+)\.parquet", p.name)
        if m:
            found.add(int(m.group(1)))
    return found


def _columns(sweep: Sweep, metric_names: Sequence[str]) -> list[str]:
    return ["task", "point", SEED_KEY, *sweep.axes, *metric_names, "error"]


def _table(sweep: Sweep, points: list[dict], rows: list[dict], metric_names: Sequence[str]):
    import pyarrow as pa

    cols: dict[str, list] = {c: [] for c in _columns(sweep, metric_names)}
    for r in rows:
        cols["task"].append(r["task"])
        cols["point"].append(r["point"])
        cols[SEED_KEY].append(r[SEED_KEY])
        for a in sweep.axes:
            cols[a].append(points[r["point"]][a])
        for m in metric_names:
            cols[m].append(r["metrics"].get(m, math.nan))
        cols["error"].append(r["error"])
    types = {"task": pa.int64(), "point": pa.int64(), SEED_KEY: pa.int64(), "error": pa.string()}
    for m in metric_names:
        types[m] = pa.float64()
    arrays = {c: pa.array(v, type=types.get(c)) for c, v in cols.items()}
    return pa.table(arrays)


def _write_part(store: pathlib.Path, task: int, table) -> None:
    import pyarrow.parquet as pq

    _write_atomic(_part_path(store, task), lambda p: pq.write_table(table, p))


@dataclasses.dataclass
class SweepResult:
    """What :func:`run_sweep` did: ``table`` (pandas, one row per point, by point index),
    ``dataset`` (xarray, for grid sweeps, else None), tasks ``ran`` now / ``resumed`` from the
    store, points ``failed`` (their ``error`` set)."""

    store: pathlib.Path
    table: Any
    dataset: Any
    ran: int
    resumed: int
    failed: int


def run_sweep(
    sweep: Sweep | Mapping | os.PathLike | str,
    store: os.PathLike | str,
    *,
    executor: str = "threads",
    workers: int | None = None,
    restart: bool = False,
    progress: Callable[[int, int, int, int], None] | None = None,
    scheduler: str | None = None,
    scheduler_file: os.PathLike | str | None = None,
) -> SweepResult:
    """Run the tasks of ``sweep`` that ``store`` does not hold yet; consolidate when all are.

    ``executor``: ``"threads"`` (in-process, the default: one compiled kernel shared),
    ``"processes"`` (spawned worker processes, each compiling once) or ``"dask"`` (the
    ``banach[dask]`` extra: the Dask scheduler at ``scheduler`` — ``tcp://HOST:PORT``, default
    ``DASK_SCHEDULER_ADDRESS`` — or the one that wrote ``scheduler_file`` (``dask scheduler
    --scheduler-file F``, as batch jobs on a cluster start it), or else a new local cluster of
    ``workers`` processes).
    ``workers`` defaults to the number of cores (at most the number of tasks to run).
    ``progress(done, total, running, failed)`` is called as tasks end (counts of tasks; failed:
    tasks with a failed point).
    """
    if not isinstance(sweep, Sweep):
        sweep = load_sweep(sweep)
    store = pathlib.Path(store)
    if executor not in EXECUTORS:
        raise SweepError(f"executor = {executor!r}: expected one of {', '.join(EXECUTORS)}")
    if scheduler is not None and executor != "dask":
        raise SweepError(f"--scheduler {scheduler}: only with executor 'dask'")
    if scheduler_file is not None:
        if executor != "dask":
            raise SweepError(f"--scheduler-file {scheduler_file}: only with executor 'dask'")
        if scheduler is not None:
            raise SweepError(
                f"--scheduler-file {scheduler_file}: give either it or --scheduler {scheduler}"
            )
        if not pathlib.Path(scheduler_file).is_file():
            raise SweepError(
                f"--scheduler-file {scheduler_file}: no such file (the file that "
                "`dask scheduler --scheduler-file` writes)"
            )
        scheduler_file = str(scheduler_file)
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)):
        raise SweepError(f"workers = {workers!r}: must be a positive integer")
    if workers is not None and workers < 1:
        raise SweepError(f"workers = {workers}: must be a positive integer")
    from .results import disk_full_named

    with disk_full_named(f"store {store}"):
        return _run(sweep, store, executor, workers, restart, progress, (scheduler, scheduler_file))


#: how long a Dask scheduler given by address may take to answer (s; the environment variable
#: BANACH_SCHEDULER_TIMEOUT overrides it)
SCHEDULER_TIMEOUT = 10.0


@contextlib.contextmanager
def _executor(kind: str, n_workers: int, scheduler: tuple[str | None, str | None]):
    """``(a concurrent.futures.Executor, slots)``, shut down after: ``slots()`` is how many tasks
    to keep in flight now (on Dask, twice the worker threads connected: workers that batch jobs
    start join during the sweep)."""
    if kind == "threads":
        pool: cf.Executor = cf.ThreadPoolExecutor(n_workers, thread_name_prefix="banach-sweep")
        slots, close = (lambda: n_workers), []
    elif kind == "processes":  # spawn: forking a process that has initialised JAX can deadlock
        pool = cf.ProcessPoolExecutor(n_workers, mp_context=multiprocessing.get_context("spawn"))
        slots, close = (lambda: 2 * n_workers), []
    else:
        client, close = _dask_client(n_workers, scheduler)
        pool = client.get_executor(pure=False)
        slots = lambda: 2 * max(1, sum(client.nthreads().values()))
    try:
        yield pool, slots
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        for c in close:
            with contextlib.suppress(Exception):
                c()
        raise
    pool.shutdown(wait=True)
    for c in close:
        c()


def _dask_client(n_workers: int, scheduler: tuple[str | None, str | None]):
    """A Dask client: of the scheduler at ``scheduler = (address, file)`` — an address (or
    ``DASK_SCHEDULER_ADDRESS``) or a scheduler file — else of a new local cluster of
    ``n_workers`` single-threaded worker processes on loopback."""
    try:
        import logging

        from distributed import Client, LocalCluster
    except ImportError:
        raise SweepError(
            "executor = 'dask': Dask is not installed (pip install 'banach[dask]')"
        ) from None
    address, scheduler_file = scheduler
    address = address or (None if scheduler_file else os.environ.get("DASK_SCHEDULER_ADDRESS"))
    if address or scheduler_file:
        timeout = float(os.environ.get("BANACH_SCHEDULER_TIMEOUT", SCHEDULER_TIMEOUT))
        named = f"--scheduler {address}" if address else f"--scheduler-file {scheduler_file}"
        if not address:
            address = _scheduler_file_address(scheduler_file)
        try:
            client = Client(address, timeout=timeout)
        except (OSError, TimeoutError, ValueError) as e:
            raise SweepError(
                f"{named}: no Dask scheduler answered within {timeout:g} s ({type(e).__name__})"
            ) from None
        return client, [client.close]
    cluster = LocalCluster(
        n_workers=n_workers,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
        silence_logs=logging.ERROR,
    )
    client = Client(cluster)
    return client, [client.close, cluster.close]


def _scheduler_file_address(path: str) -> str:
    """The address in the JSON file that ``dask scheduler --scheduler-file`` writes."""
    try:
        info = json.loads(pathlib.Path(path).read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise SweepError(
            f"--scheduler-file {path}: not a Dask scheduler file ({type(e).__name__})"
        ) from None
    address = info.get("address") if isinstance(info, dict) else None
    if not isinstance(address, str) or "://" not in address:
        raise SweepError(
            f"--scheduler-file {path}: not a Dask scheduler file (no 'address' such as "
            "tcp://HOST:PORT)"
        )
    return address


def _run(sweep, store, executor, workers, restart, progress, scheduler) -> SweepResult:
    _open_store(sweep, store, restart)
    for stale in (store / PARTS).glob(".task-*.tmp-*"):  # left by a driver killed mid-write
        stale.unlink(missing_ok=True)
    points = sweep.points()
    n_tasks = sweep.n_tasks()
    done = _done(store)
    todo = [t for t in range(n_tasks) if t not in done]
    resumed = n_tasks - len(todo)
    metrics = list(sweep.metrics)
    n_workers = max(1, min(workers or os.cpu_count() or 1, len(todo) or 1))
    cache = None if executor == "threads" else _driver_jax_cache()  # threads: this process's
    finished, failed_tasks = resumed, 0
    if todo:
        with _executor(executor, n_workers, scheduler) as (pool, slots):
            # at most slots() tasks submitted at once: a task's part is written before the
            # tasks far behind it start, so a killed driver loses only the tasks in flight
            queue = iter(todo)
            futures: dict = {}

            def refill() -> None:
                max_in_flight = slots()
                while len(futures) < max_in_flight and (t := next(queue, None)) is not None:
                    chunk = _task_points(sweep, points, t)
                    job = (sweep.target, t, chunk, sweep.metrics, sweep.points_per_task, cache)
                    futures[pool.submit(run_task, *job)] = t

            refill()
            if progress is not None:
                progress(finished, n_tasks, len(futures), 0)
            while futures:
                ended, _ = cf.wait(futures, return_when=cf.FIRST_COMPLETED)
                for fut in sorted(ended, key=futures.__getitem__):
                    t = futures.pop(fut)
                    rows = fut.result()
                    if not metrics:  # the first task with metrics fixes the columns of every part
                        metrics = sorted({m for r in rows for m in r["metrics"]})
                    _write_part(store, t, _table(sweep, points, rows, metrics))
                    finished += 1
                    failed_tasks += any(r["error"] for r in rows)
                refill()
                if progress is not None:
                    progress(finished, n_tasks, len(futures), failed_tasks)
    table, dataset = _consolidate(sweep, store)
    failed = int(table["error"].notna().sum())
    return SweepResult(store, table, dataset, len(todo), resumed, failed)


def _consolidate(sweep: Sweep, store: pathlib.Path):
    """results.parquet from the parts (by point), and grid.nc for grid sweeps."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    parts = [pq.read_table(_part_path(store, t)) for t in range(sweep.n_tasks())]
    names = None
    for p in parts:  # parts written before the metrics were known (all points failed) lack them
        cols = [c for c in p.column_names if c not in _columns(sweep, [])]
        if cols:
            names = cols
            break
    names = names or []
    full = []
    for p in parts:
        for m in names:
            if m not in p.column_names:
                p = p.append_column(m, pa.array([math.nan] * p.num_rows, type=pa.float64()))
        full.append(p.select(_columns(sweep, names)))
    table = pa.concat_tables(full).sort_by("point")
    _write_atomic(store / RESULTS, lambda p: pq.write_table(table, p))
    df = table.to_pandas()
    dataset = None
    if sweep.is_grid:
        dataset = _grid_dataset(sweep, df, names)
        from .results import NETCDF_ENGINE, NETCDF_FORMAT

        _write_atomic(
            store / GRID,
            lambda p: dataset.to_netcdf(p, engine=NETCDF_ENGINE, format=NETCDF_FORMAT),
        )
    return df, dataset


def _grid_dataset(sweep: Sweep, df, names: Sequence[str]):
    import numpy as np
    import xarray as xr

    grid = sweep.grid_axes()
    shape = tuple(len(v) for v in grid.values())
    units = {**getattr(_resolve_target(sweep.target), "UNITS", {}), **sweep.units}
    coords = {}
    for n, v in grid.items():
        coords[n] = xr.Variable(n, np.asarray(v), {"units": units[n]} if n in units else {})
    data = {}
    for m in names:
        attrs = {"units": units[m]} if m in units else {}
        data[m] = (tuple(grid), df[m].to_numpy(dtype=np.float64).reshape(shape), attrs)
    data["failed"] = (tuple(grid), df["error"].notna().to_numpy().astype(np.int8).reshape(shape))
    return xr.Dataset(
        data,
        coords=coords,
        attrs={"banach_sweep": sweep.fingerprint(), "banach_target": sweep.target},
    )


def load_results(store: os.PathLike | str):
    """The tidy table of a finished sweep store (pandas)."""
    path = pathlib.Path(store) / RESULTS
    if not path.is_file():
        raise SweepError(f"store {store}: no {RESULTS} (the sweep has not finished)")
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pandas()


# ---------------------------------------------------------------------------- a built-in target
_KERNELS: dict = {}
_KERNEL_LOCK = threading.Lock()
#: the parameters of :func:`rfpt_lti_tracking`'s closed loop, in the kernel's argument order
#: (``dt`` and ``duration`` fix the loop's length: one compiled kernel per pair)
_LTI_ARGS = ("K_c", "B_c", "A_c", "Lambda", "c", "d", "model_error", "amp", "omega", "x0")


def _rfpt_lti_loop(steps: int, dt: float):
    """The closed loop of :func:`rfpt_lti_tracking` for one (steps, dt), as a function of its
    scalar parameters (traced: one executable for every value)."""
    import jax.numpy as jnp

    from .control.adaptive import AdaptiveController, simulate_tracking
    from .fpt import RFPT
    from .models.lti import FirstOrderLTI
    from .tracking import TrackingLaw

    t = dt * jnp.arange(steps + 1)
    late = steps - steps // 4  # the last quarter of the steps: the steady state

    def loop(K_c, B_c, A_c, Lambda, c_exact, d_exact, model_error, amp, omega, x0, mx):
        plant = FirstOrderLTI(c=c_exact, d=d_exact)
        model = FirstOrderLTI(c=c_exact, d=d_exact * model_error)
        ctrl = AdaptiveController(model, TrackingLaw(Lambda), RFPT(K_c, B_c, A_c))
        x_n = amp * jnp.sin(omega * t)
        nominal = jnp.stack([x_n[:-1], (x_n[1:] - x_n[:-1]) / dt], axis=1)[:, :, None]
        xs, rec = simulate_tracking(ctrl, plant, jnp.reshape(x0, (1,)), nominal, dt, max_error=mx)
        err = xs[1:, 0] - x_n[1:]
        valid = rec.valid
        n_ok = jnp.sum(valid)
        rms = jnp.sqrt(jnp.sum(jnp.where(valid, err**2, 0.0)) / jnp.maximum(n_ok, 1))
        diverged = ~jnp.all(valid)
        at = jnp.where(diverged, jnp.argmin(valid), -1)
        h = (rec.r_real - rec.r_des)[late:, 0]  # the fixed point's residual r_real - r_des
        nan = jnp.nan
        late_residual = jnp.where(diverged, nan, jnp.sqrt(jnp.mean(h**2)))
        late_error = jnp.where(diverged, nan, jnp.max(jnp.abs(err[late:])))
        return rms, diverged, at, late_residual, late_error

    return loop


def _rfpt_lti_kernel(steps: int, dt: float, batch: bool = False):
    """The compiled closed loop for one (steps, dt) — ``jax.jit`` of one loop, or (``batch``) the
    loop mapped by :func:`banach.batch.batched` — built once per process (a lock: threads)."""
    key = (steps, dt, batch)
    with _KERNEL_LOCK:
        if key not in _KERNELS:
            loop = _rfpt_lti_loop(steps, dt)
            if batch:
                from .batch import batched

                _KERNELS[key] = batched(loop)
            else:
                import jax

                _KERNELS[key] = jax.jit(loop)
    return _KERNELS[key]


def _lti_steps(duration, dt) -> int:
    dt, duration = float(dt), float(duration)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt = {dt!r}: must be a finite time step > 0 (s)")
    if not math.isfinite(duration):
        raise ValueError(f"duration = {duration!r}: must be finite (s)")
    steps = int(round(duration / dt))
    if steps < 4:
        raise ValueError(f"duration = {duration!r}: must be at least 4 steps dt = {dt!r}")
    return steps


def _lti_metrics(dt: float, rms, diverged, at, late_residual, late_error) -> dict:
    import numpy as np

    diverged = np.asarray(diverged, dtype=bool)
    return {
        "rms_error": np.asarray(rms, dtype=np.float64),
        "diverged": diverged.astype(np.float64),
        "diverged_at": np.where(diverged, np.asarray(at, dtype=np.float64) * dt, np.nan),
        "late_residual": np.asarray(late_residual, dtype=np.float64),
        "late_error": np.asarray(late_error, dtype=np.float64),
    }


def rfpt_lti_tracking(params: dict) -> dict:
    """RFPT adaptive tracking of x_N = amp·sin(ω t) on the first-order LTI plant
    ẋ = −c x + d u (thesis §2.3.1), the model's gain d̂ = ``model_error`` · d.

    Parameters (:data:`rfpt_lti_tracking.PARAMETERS` gives the defaults): ``K_c``, ``B_c``,
    ``A_c`` (RFPT), ``Lambda`` (1/s, the tracking law), ``model_error`` (d̂/d), ``c``, ``d`` (the
    plant), ``amp`` (m), ``omega`` (rad/s), ``x0`` (m), ``dt`` (s), ``duration`` (s, at least
    four steps), ``max_error`` (m: a step whose |x − x_N| exceeds it ends the run as diverged);
    ``seed`` is ignored (deterministic). Metrics: ``rms_error`` (m, over the valid steps),
    ``diverged`` (1.0 or 0.0), ``diverged_at`` (s; NaN when it did not diverge), and over the
    last quarter of the steps (NaN when the run diverged) ``late_residual`` (m/s, the RMS of the
    fixed point's residual ẋ_real − ẋ_des) and ``late_error`` (m, max |x − x_N|).

    ``rfpt_lti_tracking.batch`` is the same for many points at once (what a sweep calls): a dict
    of parameter arrays, one entry per point, in; a dict of metric arrays out. It runs one
    ``vmap`` of the same closed loop per (dt, duration) through :func:`banach.batch.batched`.
    """
    p = {**rfpt_lti_tracking.PARAMETERS, **params}
    p.pop(SEED_KEY, None)
    dt = float(p["dt"])
    steps = _lti_steps(p["duration"], dt)
    kernel = _rfpt_lti_kernel(steps, dt)
    args = [float(p[n]) for n in _LTI_ARGS]
    out = _lti_metrics(dt, *kernel(*args, float(p["max_error"])))
    return {k: float(v) for k, v in out.items()}


def _rfpt_lti_tracking_batch(columns: Mapping[str, Any]) -> dict:
    """:func:`rfpt_lti_tracking` for a batch: ``{name: array of n values}`` in (a missing name
    takes its default), ``{metric: array of n floats}`` out; one batched kernel per distinct
    (dt, duration)."""
    import numpy as np

    known = rfpt_lti_tracking.PARAMETERS
    sizes = {k: np.shape(v) for k, v in columns.items()}
    if not columns or len(set(sizes.values())) != 1 or len(next(iter(sizes.values()))) != 1:
        raise ValueError(
            f"rfpt_lti_tracking.batch: columns = {sizes!r}: must be a non-empty dict of "
            "1-D arrays of one length (one entry per point)"
        )
    n = next(iter(sizes.values()))[0]
    unknown = sorted(set(columns) - set(known) - {SEED_KEY})
    if unknown:
        raise ValueError(
            f"rfpt_lti_tracking.batch: unknown parameter {unknown[0]!r} (it has {', '.join(known)})"
        )

    def col(name):
        v = columns.get(name, np.full(n, known[name]))
        try:
            return np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(
                f"rfpt_lti_tracking.batch: {name} = {v!r}: must be numbers (one per point)"
            ) from None

    dt, duration = col("dt"), col("duration")
    out = {m: np.full(n, np.nan) for m in rfpt_lti_tracking.METRICS}
    for d_t, dur in sorted(set(zip(dt.tolist(), duration.tolist()))):
        rows = np.flatnonzero((dt == d_t) & (duration == dur))
        kernel = _rfpt_lti_kernel(_lti_steps(dur, d_t), d_t, batch=True)
        args = [col(name)[rows] for name in (*_LTI_ARGS, "max_error")]
        for m, v in _lti_metrics(d_t, *kernel(*args)).items():
            out[m][rows] = v
    return out


rfpt_lti_tracking.batch = _rfpt_lti_tracking_batch  # type: ignore[attr-defined]
rfpt_lti_tracking.METRICS = (  # type: ignore[attr-defined]
    "rms_error",
    "diverged",
    "diverged_at",
    "late_residual",
    "late_error",
)
rfpt_lti_tracking.PARAMETERS = {  # type: ignore[attr-defined]
    "K_c": 1e4,
    "B_c": -1.0,
    "A_c": 1e-4,
    "Lambda": 6.0,
    "model_error": 0.8,
    "c": 2.0,
    "d": 5.0,
    "amp": 0.5,
    "omega": 2.0,
    "x0": 0.0,
    "dt": 1e-3,
    "duration": 2.0,
    "max_error": 10.0,
}
rfpt_lti_tracking.UNITS = {  # type: ignore[attr-defined]
    "Lambda": "1/s",
    "model_error": "1",
    "c": "1/s",
    "d": "m/(s N)",
    "amp": "m",
    "omega": "rad/s",
    "x0": "m",
    "dt": "s",
    "duration": "s",
    "max_error": "m",
    "rms_error": "m",
    "diverged": "1",
    "diverged_at": "s",
    "late_residual": "m/s",
    "late_error": "m",
    "K_c": "m/s",
    "B_c": "1",
    "A_c": "s/m",
}
