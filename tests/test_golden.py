"""The full-mode reproduction against the golden file (tests/golden/golden.py says what is held
and how to rewrite it).

``test_full_mode_matches_the_golden_file`` runs ``banach reproduce`` in full mode — the XLA flags
of `make run`, not the suite's quick-mode flags — in a subprocess with a hard timeout, and
compares every verdict, measured value, run status and metric.
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys

import pytest

from banach.cli import QUICK_XLA_FLAGS
from golden.golden import GOLDEN, SLOW_EXPERIMENTS, TIMING_METRICS, differences, extract

#: a full reproduction takes 1.5–2.5 min in the suite here; the limit only stops a hang
TIMEOUT_S = 1500


def _full_mode_env() -> dict:
    """This process's environment without the quick-mode XLA flags the suite compiles with."""
    env = dict(os.environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if f not in QUICK_XLA_FLAGS]
    env["XLA_FLAGS"] = " ".join(flags)
    env.pop("BANACH_EXTRA_EXPERIMENTS", None)
    return env


def _reproduce_and_compare(out, args, names, results=None) -> None:
    """Run ``banach ARGS --out OUT``; compare the experiments under ``results`` (default OUT: a
    ``reproduce`` directory; for ``run NAME`` its parent) with the golden file."""
    proc = subprocess.run(
        [sys.executable, "-m", "banach", *args, "--out", str(out), "--no-progress"],
        env=_full_mode_env(),
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    results = out if results is None else results
    for summary in results.glob("*/summary.json"):
        flags = json.loads(summary.read_text())["provenance"]["xla_flags"] or ""
        assert not any(f in flags for f in QUICK_XLA_FLAGS), (summary, flags)
    golden = {k: v for k, v in json.loads(GOLDEN.read_text()).items() if k in names}
    diffs = differences(extract(results), golden)
    assert not diffs, f"{len(diffs)} difference(s) from {GOLDEN.name}:\n" + "\n".join(diffs[:60])


def test_full_mode_matches_the_golden_file(tmp_path):
    """Every experiment but :data:`SLOW_EXPERIMENTS`, as ``banach reproduce`` runs them."""
    from banach.experiments import BUILTIN, get

    names = [get(m.replace("_", "-")).name for m in BUILTIN]
    names = [n for n in names if n not in SLOW_EXPERIMENTS]
    args = ["reproduce", "--only", ",".join(names)]
    _reproduce_and_compare(tmp_path / "results", args, names)


@pytest.mark.slow
@pytest.mark.parametrize("name", SLOW_EXPERIMENTS)
def test_slow_experiment_full_mode_matches_the_golden_file(tmp_path, name):
    out = tmp_path / "results" / name
    _reproduce_and_compare(out, ["run", name], [name], results=out.parent)


# ---- the comparison itself -------------------------------------------------------------------
@pytest.fixture(scope="module")
def golden():
    return json.loads(GOLDEN.read_text())


def test_golden_file_covers_every_experiment(golden):
    from banach.experiments import BUILTIN

    assert len(golden) == len(BUILTIN)
    for exp in golden.values():
        assert exp["claims"] and exp["runs"]
        for run in exp["runs"].values():
            assert not TIMING_METRICS & set(run["metrics"])


def test_golden_equals_itself(golden):
    assert differences(golden, golden) == []


def test_each_kind_of_change_is_a_difference(golden):
    exp = "lti-rhc"
    cid = next(iter(golden[exp]["claims"]))
    run = next(iter(golden[exp]["runs"]))
    metric = next(
        k for k, v in golden[exp]["runs"][run]["metrics"].items() if isinstance(v, float) and v
    )
    cases = {
        "holds": lambda g: g[exp]["claims"][cid].update(holds=not g[exp]["claims"][cid]["holds"]),
        "measured": lambda g: g[exp]["claims"][cid].update(
            measured=g[exp]["claims"][cid]["measured"] * (1 + 1e-5)
        ),
        "status": lambda g: g[exp]["runs"][run].update(status="diverged"),
        "metric": lambda g: g[exp]["runs"][run]["metrics"].update(
            {metric: g[exp]["runs"][run]["metrics"][metric] * 1.001}
        ),
        "missing claim": lambda g: g[exp]["claims"].pop(cid),
        "missing experiment": lambda g: g.pop(exp),
    }
    for name, change in cases.items():
        m = copy.deepcopy(golden)
        change(m)
        assert len(differences(m, golden)) == 1, name
    m = copy.deepcopy(golden)  # round-off is not a difference
    m[exp]["runs"][run]["metrics"][metric] *= 1 + 1e-9
    assert differences(m, golden) == []
