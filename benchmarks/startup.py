"""``cli-startup``: wall time of ``python -m banach list`` and ``python -m banach run lti-rhc
--help`` in fresh processes (target < 1 s each).

Each command is started ``repeat`` times (at least 5), alternating, after one warm-up each (the
OS file cache); the median wall time per command is the value. Neither imports JAX or an
experiment module: they read ``banach/experiments/_catalog.py`` (measured: see docs/performance.md,
rows ``cli-startup-*``).

No reference implementation: ``ratio`` is null.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time

from .common import Result

NAME = "cli-startup"
COMMANDS = {"list": ["list"], "run-help": ["run", "lti-rhc", "--help"]}
TARGET_S = 1.0


def _wall(args: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "banach", *args],
        check=True,
        stdout=subprocess.DEVNULL,
        env={**os.environ, "BANACH_EXTRA_EXPERIMENTS": ""},
    )
    return time.perf_counter() - t0


def run(repeat: int) -> list[Result]:
    for args in COMMANDS.values():
        _wall(args)
    samples: dict[str, list[float]] = {name: [] for name in COMMANDS}
    for _ in range(max(repeat, 5)):
        for name, args in COMMANDS.items():
            samples[name].append(_wall(args))
    out = []
    for name, s in samples.items():
        median = statistics.median(s)
        out.append(
            Result(
                f"{NAME}-{name}",
                median,
                "s",
                None,
                None,
                target=f"< {TARGET_S:g} s",
                target_met=median < TARGET_S,
                note=f"`banach {' '.join(COMMANDS[name])}` in a fresh process",
                extra={"min_s": min(s), "max_s": max(s), "samples_s": s},
            )
        )
    return out
