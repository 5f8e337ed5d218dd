"""Timing helpers and the result record shared by the benchmarks."""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import jax


def _once(fn: Callable[[], Any]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def blocked(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` followed by ``jax.block_until_ready`` on its result (for functions returning JAX
    arrays; a NumPy or pure-Python reference must not be wrapped: walking a list of 10⁵ floats
    as a pytree costs more than the loop that made it)."""

    def wrapped(*args, **kwargs):
        return jax.block_until_ready(fn(*args, **kwargs))

    return wrapped


def measure(
    fns: dict[str, Callable[[], Any]], repeat: int, min_sample_s: float = 0.05, warmup: int = 1
) -> dict[str, dict]:
    """Median seconds per call of each zero-argument function, timed alternately.

    Each function is first called ``warmup`` times (compilation, caches), then ``number`` calls
    per sample are chosen so that one sample lasts about ``min_sample_s`` (as ``timeit`` does);
    then ``repeat`` rounds each take one sample of every function in turn, so slow drifts of a
    shared machine's load hit all of them alike. A function returning JAX arrays must block on
    them itself (wrap it in :func:`blocked`); nothing else is done to the outputs.

    Returns ``{name: {"median_s", "min_s", "max_s", "number", "samples_s"}}``.
    """
    number = {}
    for name, fn in fns.items():
        for _ in range(warmup):
            _once(fn)
        t = _once(fn)
        number[name] = max(1, math.ceil(min_sample_s / max(t, 1e-9))) if t < min_sample_s else 1
    samples: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeat):
        for name, fn in fns.items():
            n = number[name]
            t0 = time.perf_counter()
            for _ in range(n):
                fn()
            samples[name].append((time.perf_counter() - t0) / n)
    return {
        name: {
            "median_s": statistics.median(s),
            "min_s": min(s),
            "max_s": max(s),
            "number": number[name],
            "samples_s": s,
        }
        for name, s in samples.items()
    }


@dataclass
class Result:
    """One row: ``value`` (banach, ``unit``) against ``reference``; ``ratio`` = reference / banach.

    ``ratio`` above 1 means banach is faster. ``extra`` holds absolute times, accuracy checks and
    notes; it is flattened into the JSON object.
    """

    name: str
    value: float | None
    unit: str
    reference: str | None
    ratio: float | None
    target: str | None = None  # e.g. ">= 10"
    target_met: bool | None = None
    note: str = ""
    extra: dict = field(default_factory=dict)

    def as_json(self) -> dict:
        d = asdict(self)
        extra = d.pop("extra")
        return d | extra


def target_met(ratio: float | None, at_least: float, accurate: bool = True) -> bool | None:
    """``ratio >= at_least`` and the accuracy check passed; None if nothing was measured."""
    if ratio is None or not math.isfinite(ratio):
        return None
    return bool(ratio >= at_least and accurate)


def ms(seconds: float) -> float:
    return seconds * 1e3
