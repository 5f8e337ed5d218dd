"""banach.sweep and `banach sweep`: axes expansion, the resumable store, failures, the CLI,
batched targets.

The targets are a small Python/NumPy module written to tmp_path (cheap, and they log every point
and every batch they compute, so a resume can be checked to rerun only what was missing); the
built-in JAX target, per point and batched, runs in short loops (60 steps). Every run writes
real files under tmp_path.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import signal
import subprocess
import sys

import numpy as np
import pytest

from banach.sweep import (
    GRID,
    LHS,
    MANIFEST,
    RESULTS,
    Grid,
    Random,
    Range,
    Sweep,
    SweepError,
    load_results,
    load_sweep,
    run_sweep,
    task_seeds,
)

TARGETS = """
import math, os, signal

import numpy as np

def quad(p):
    log = os.environ.get("SWEEP_LOG")
    if log:
        with open(log, "a") as f:
            f.write(f"{p['x']!r} {p.get('y')!r}\\n")
    kill = os.environ.get("SWEEP_KILL_MARK")
    if kill and os.path.exists(kill) and p["x"] == float(os.environ["SWEEP_KILL_AT"]):
        os.remove(kill)
        os.kill(os.getpid(), signal.SIGKILL)
    if p["x"] == 13.0:
        raise ValueError("no closed loop at x = 13")
    y = p.get("y", 0.0)
    return {"f": (p["x"] - 1.0) ** 2 + math.sqrt(abs(y)) + (p["seed"] % 97) * 1e-9,
            "g": math.sin(p["x"] * y) if y else math.nan}


def cube(p):
    log = os.environ.get("SWEEP_LOG")
    if log:
        with open(log, "a") as f:
            f.write(f"{p['x']!r} {p.get('y')!r}\\n")
    if p["x"] == 13.0:
        raise ValueError("no closed loop at x = 13")
    return {"f": p["x"] ** 3 + p["y"] + (p["seed"] % 97) * 1e-9}


def _cube_batch(cols):
    log = os.environ.get("SWEEP_BATCH_LOG")
    if log:
        with open(log, "a") as f:
            f.write(f"{len(cols['x'])} {sorted(cols)}\\n")
    x = np.asarray(cols["x"], dtype=np.float64)
    if np.any(x == 13.0):
        raise ValueError("a point of this batch has no closed loop")
    if np.any(x == 21.0):
        return {"f": np.zeros(len(x) + 1)}  # a buggy batch: one value too many
    return {"f": x**3 + cols["y"] + (cols["seed"] % 97) * 1e-9}


cube.batch = _cube_batch


def cube_plain(p):
    return cube(p)
"""


@pytest.fixture
def targets(tmp_path, monkeypatch):
    """A module `sweeptargets` importable here and in subprocesses; SWEEP_LOG its call log."""
    mod = tmp_path / "mods"
    mod.mkdir()
    (mod / "sweeptargets.py").write_text(TARGETS)
    monkeypatch.syspath_prepend(str(mod))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(mod), os.environ.get("PYTHONPATH", "")]))
    log = tmp_path / "calls.log"
    monkeypatch.setenv("SWEEP_LOG", str(log))
    return log


def calls(log: pathlib.Path) -> list[str]:
    return log.read_text().splitlines() if log.exists() else []


def bits(df) -> dict:
    """Every column as exact data (floats as their bit patterns: NaN == NaN)."""
    out = {}
    for c in df.columns:
        a = df[c].to_numpy()
        out[c] = a.astype(np.float64).view(np.int64).tolist() if a.dtype.kind == "f" else a.tolist()
    return out


TOML = """\
target = "sweeptargets:quad"
seed = 7
points_per_task = 2
[axes]
x = [0.0, 1.0, 2.0, 3.0, 4.0]
y = { range = [1e-2, 1.0], count = 3, log = true }
"""


def quad_sweep(**kw) -> Sweep:
    """The sweep of :data:`TOML` as a Python object."""
    defaults = dict(
        target="sweeptargets:quad",
        axes={"x": [0.0, 1.0, 2.0, 3.0, 4.0], "y": Range(1e-2, 1.0, 3, log=True)},
        seed=7,
        points_per_task=2,
    )
    return Sweep(**{**defaults, **kw})


# ------------------------------------------------------------------------------------- expansion
def test_grids_and_ranges_expand_as_a_cartesian_product(targets):
    sw = quad_sweep(
        axes={"x": [3.0, 1.0], "y": Range(0.0, 1.0, 3), "z": Range(1.0, 100.0, 3, log=True)}
    )
    pts = sw.points()
    assert sw.n_points() == len(pts) == 18 and sw.n_tasks() == 9 and sw.is_grid
    assert pts[0] == {"x": 3.0, "y": 0.0, "z": 1.0}
    assert pts[1] == {"x": 3.0, "y": 0.0, "z": pytest.approx(10.0)}  # the last axis fastest
    assert [p["y"] for p in pts[:9:3]] == [0.0, 0.5, 1.0]
    assert pts[9]["x"] == 1.0
    assert Range(5.0, 5.0, 1).points() == [5.0]


def test_latin_hypercube_and_random_samples(targets):
    sw = quad_sweep(
        axes={
            "x": [0.0, 1.0],
            "a": LHS(0.0, 10.0),
            "b": LHS(1e-3, 1e1, log=True),
            "c": Random(-1, 1),
        },
        samples=20,
    )
    pts = sw.points()
    assert len(pts) == 40 and not sw.is_grid
    first = pts[:20]
    assert pts[20:] == [{**p, "x": 1.0} for p in first]  # each grid point meets the same samples
    a = np.array([p["a"] for p in first])
    b = np.log10([p["b"] for p in first])
    assert sorted(np.floor(a / 0.5).astype(int)) == list(range(20))  # one sample per stratum
    assert sorted(np.floor((b + 3) / 0.2).astype(int)) == list(range(20))  # strata in log
    c = np.array([p["c"] for p in first])
    assert np.all((c >= -1) & (c <= 1)) and len(set(c)) == 20
    assert quad_sweep(axes=sw.axes, samples=20).points() == pts  # the seed fixes them
    assert quad_sweep(axes=sw.axes, samples=20, seed=8).points() != pts


def test_task_seeds_come_from_the_sweep_seed_and_the_task(targets, tmp_path):
    assert task_seeds(7, 3, 4) == task_seeds(7, 3, 4)
    assert task_seeds(7, 3, 4) != task_seeds(7, 4, 4) != task_seeds(8, 3, 4)
    r = run_sweep(quad_sweep(), tmp_path / "s")
    assert r.table["seed"].tolist()[2:4] == task_seeds(7, 1, 2)


def test_a_toml_file_is_the_python_object(targets, tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(TOML)
    assert load_sweep(path).fingerprint() == quad_sweep().fingerprint()
    assert quad_sweep(seed=8).fingerprint() != quad_sweep().fingerprint()


@pytest.mark.parametrize(
    "axes, extra, message",
    [
        ({"x": {"steps": [1, 2]}}, {}, "axes.x: unknown key 'steps'"),
        ({"x": {"range": [1, 2], "count": -3}}, {}, "axes.x: count = -3"),
        ({"x": []}, {}, "axes.x = []"),
        ({"x": {"range": [0.0, 1.0], "count": 3, "log": True}}, {}, "log = true needs 0 < low"),
        ({"x": {"lhs": [0, 1]}}, {}, "samples = None"),
        ({"x": [1, 1]}, {}, "listed twice"),
        ({"x": [1.0]}, {"target": "sweeptargets:nope"}, "has no function nope"),
        ({"x": [1.0]}, {"target": "nomodule_xyz:f"}, "cannot import module nomodule_xyz"),
        ({"seed": [1.0]}, {}, "axes.seed: not a usable parameter name"),
        ({"x": {"range": [1, 2], "count": 10**30}}, {}, f"count = {10**30}: must be at most"),
        (
            {"x": {"range": [1, 2], "count": 10**4}, "y": {"range": [1, 2], "count": 10**4}},
            {},
            "the axes define 100000000 points: must be at most 10000000",
        ),
    ],
)
def test_bad_definitions_are_refused_naming_the_culprit(targets, axes, extra, message):
    with pytest.raises(SweepError, match=message.replace("(", r"\(").replace("[", r"\[")):
        Sweep(**{"target": "sweeptargets:quad", "axes": axes, **extra})


# ------------------------------------------------------------------------------------- the store
def test_the_store_and_its_grid_dataset(targets, tmp_path):
    import xarray as xr

    r = run_sweep(quad_sweep(), tmp_path / "s", workers=2)
    assert (r.ran, r.resumed, r.failed) == (8, 0, 0)
    manifest = json.loads((tmp_path / "s" / MANIFEST).read_text())
    assert manifest["tasks"] == 8 and manifest["points"] == 15
    assert manifest["fingerprint"] == quad_sweep().fingerprint()
    assert manifest["versions"]["pyarrow"]
    assert len(list((tmp_path / "s" / "parts").glob("task-*.parquet"))) == 8
    table = load_results(tmp_path / "s")
    assert list(table.columns) == ["task", "point", "seed", "x", "y", "f", "g", "error"]
    assert table["point"].tolist() == list(range(15))
    with xr.open_dataset(tmp_path / "s" / GRID, engine="scipy") as ds:
        assert dict(ds.sizes) == {"x": 5, "y": 3}
        np.testing.assert_array_equal(ds["x"], [0.0, 1.0, 2.0, 3.0, 4.0])
        np.testing.assert_allclose(ds["y"], [1e-2, 1e-1, 1.0])
        np.testing.assert_array_equal(ds["f"].values.ravel(), table["f"].to_numpy())
        assert float(ds["f"].sel(x=3.0, y=1.0)) == pytest.approx(5.0, abs=1e-6)


def test_a_resume_runs_only_the_missing_tasks_and_equals_an_uninterrupted_run(targets, tmp_path):
    full = run_sweep(quad_sweep(), tmp_path / "full")
    store = tmp_path / "partial"
    run_sweep(quad_sweep(), store)
    for t in (1, 4, 7):  # tasks lost as if the sweep had been stopped before them
        (store / "parts" / f"task-{t:06d}.parquet").unlink()
    (store / RESULTS).unlink()
    targets.unlink()
    again = run_sweep(quad_sweep(), store, workers=1)
    assert (again.ran, again.resumed) == (3, 5)
    assert len(calls(targets)) == 2 + 2 + 1  # tasks 1, 4 (2 points each), 7 (the last point)
    assert bits(again.table) == bits(full.table)
    assert bits(load_results(store)) == bits(full.table)
    targets.unlink()
    assert run_sweep(quad_sweep(), store).ran == 0 and not calls(targets)  # nothing left to run


def test_threads_and_processes_give_bitwise_equal_results(targets, tmp_path):
    a = run_sweep(quad_sweep(), tmp_path / "a", executor="threads", workers=2)
    b = run_sweep(quad_sweep(), tmp_path / "b", executor="processes", workers=2)
    assert bits(a.table) == bits(b.table)


def test_a_changed_sweep_is_refused_unless_restarted(targets, tmp_path):
    run_sweep(quad_sweep(), tmp_path / "s")
    before = (tmp_path / "s" / RESULTS).read_bytes()
    changed = quad_sweep(axes={"x": [0.0, 1.0], "y": [2.0]})
    with pytest.raises(SweepError, match="holds a different sweep.*--restart"):
        run_sweep(changed, tmp_path / "s")
    assert (tmp_path / "s" / RESULTS).read_bytes() == before  # nothing lost
    r = run_sweep(changed, tmp_path / "s", restart=True)
    assert (r.ran, r.resumed, len(r.table)) == (1, 0, 2)
    assert len(list((tmp_path / "s" / "parts").iterdir())) == 1
    (tmp_path / "f").write_text("")
    with pytest.raises(SweepError, match="exists and is not a directory"):
        run_sweep(changed, tmp_path / "f")


def test_a_failing_point_is_recorded_and_the_sweep_goes_on(targets, tmp_path):
    sw = quad_sweep(axes={"x": [12.0, 13.0, 14.0], "y": [1.0]})
    r = run_sweep(sw, tmp_path / "s")
    assert r.failed == 1 and r.ran == 2
    row = r.table.set_index("x").loc[13.0]
    assert row["error"] == "ValueError: no closed loop at x = 13"
    assert math.isnan(row["f"]) and r.table["error"].isna().sum() == 2
    assert int(r.dataset["failed"].sel(x=13.0, y=1.0)) == 1
    bad = quad_sweep(axes={"x": [1.0]}, metrics=["f", "h"])
    r = run_sweep(bad, tmp_path / "t")
    assert r.failed == 1 and "no metric 'h'" in r.table["error"][0]


# ----------------------------------------------------------------------------------------- the CLI
def banach(*args, cwd, env=None, timeout=60):
    return subprocess.run(
        [sys.executable, "-m", "banach.cli", *args],
        cwd=cwd,
        env={**os.environ, "BANACH_JAX_CACHE": "off", **(env or {})},
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_cli_a_killed_sweep_resumes_to_the_uninterrupted_result(targets, tmp_path):
    (tmp_path / "s.toml").write_text(TOML)
    mark = tmp_path / "kill-once"
    mark.write_text("")
    env = {"SWEEP_KILL_MARK": str(mark), "SWEEP_KILL_AT": "3.0"}
    proc = banach("sweep", "s.toml", "--store", "st", "--workers", "1", cwd=tmp_path, env=env)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    parts = list((tmp_path / "st" / "parts").glob("task-*.parquet"))
    assert 0 < len(parts) < 8 and not (tmp_path / "st" / RESULTS).exists()
    assert not list((tmp_path / "st" / "parts").glob(".*"))  # no half-written part left
    targets.unlink()
    stale = tmp_path / "st" / "parts" / ".task-000007.parquet.tmp-1-2"  # a write cut short
    stale.write_text("")
    proc = banach("sweep", "s.toml", "--store", "st", "--workers", "1", cwd=tmp_path, env=env)
    assert not stale.exists()
    assert proc.returncode == 0, proc.stderr
    assert f"{8 - len(parts)} run now, {len(parts)} resumed" in proc.stdout
    assert len(calls(targets)) == 15 - 2 * len(parts)
    full = run_sweep(quad_sweep(), tmp_path / "full")
    assert bits(load_results(tmp_path / "st")) == bits(full.table)


@pytest.mark.parametrize(
    "toml, args, culprit",
    [
        (TOML.replace("count = 3", "count = -3"), [], "count = -3"),
        (TOML.replace("range =", "steps ="), [], "unknown key 'steps'"),
        (TOML.replace("sweeptargets:quad", "sweeptargets:nope"), [], "sweeptargets:nope"),
        (TOML, ["--workers", "0"], "'--workers': 0"),
        (None, [], "missing.toml: no such file"),
        (TOML, ["--executor", "gpu"], "'gpu'"),
        (TOML, ["--store", "afile"], "store afile: exists and is not a directory"),
        (TOML, ["--store", "afile/sub"], "store afile/sub: cannot create it"),
        ("target = 'sweeptargets:quad'\n", [], "error: s.toml: no [axes] table"),
    ],
)
def test_cli_bad_input_exits_2_with_one_line(targets, tmp_path, toml, args, culprit):
    (tmp_path / "afile").write_text("")
    name = "missing.toml"
    if toml is not None:
        name = "s.toml"
        (tmp_path / name).write_text(toml)
    store = [] if "--store" in args else ["--store", "st"]
    proc = banach("sweep", name, *store, *args, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("banach: error: ") and culprit in lines[0]
    assert not (tmp_path / "st").exists()


# ------------------------------------------------------------------------------- the built-in one
@pytest.mark.parametrize(
    "axes, extra, message",
    [
        ({"A_c": ["abc"]}, {}, "axes.A_c: value 'abc' must be a number (the default is 0.0001)"),
        ({"A_c": [1e-4]}, {"fixed": {"duration": True}}, "fixed.duration: value True must be"),
        ({"A_c": [1e-4]}, {"metrics": ["rms"]}, "has no metric 'rms' (it has rms_error"),
    ],
)
def test_what_the_target_declares_is_checked_before_running(axes, extra, message):
    """A target's PARAMETERS (with defaults) and METRICS make a wrong kind of value or an unknown
    metric a definition error, not a sweep of failed tasks."""
    with pytest.raises(SweepError, match=message.replace("(", r"\(").replace(")", r"\)")):
        Sweep(target="banach.sweep:rfpt_lti_tracking", axes=axes, **extra)


def test_builtin_rfpt_lti_target(tmp_path):
    sw = Sweep(
        target="banach.sweep:rfpt_lti_tracking",
        axes={"model_error": [0.8, 1.5], "A_c": Grid([1e-4, 1e-3])},
        fixed={"duration": 0.5},
        points_per_task=2,
    )
    r = run_sweep(sw, tmp_path / "s", workers=2)
    ds = r.dataset
    assert ds["rms_error"].attrs["units"] == "m" and ds["model_error"].attrs["units"] == "1"
    assert float(ds["diverged"].sel(model_error=0.8, A_c=1e-4)) == 0.0
    assert float(ds["rms_error"].sel(model_error=0.8, A_c=1e-4)) < 1e-2
    assert float(ds["diverged"].sel(model_error=1.5, A_c=1e-3)) == 1.0
    assert ds["diverged_at"].sel(model_error=1.5, A_c=1e-3) > 0
    with pytest.raises(SweepError, match="has no parameter 'K'"):
        Sweep(target="banach.sweep:rfpt_lti_tracking", axes={"K": [1.0]})


# ------------------------------------------------------------------------------------ Dask engine
def test_dask_local_cluster_gives_the_threads_result(targets, tmp_path):
    """`--executor dask` with no address: a LocalCluster of 2 worker processes on loopback
    (a hard timeout: the CLI runs in a subprocess)."""
    pytest.importorskip("distributed")
    (tmp_path / "s.toml").write_text(TOML)
    args = ["sweep", "s.toml", "--store", "st", "--executor", "dask", "--workers", "2"]
    proc = banach(*args, cwd=tmp_path, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "8 run now, 0 resumed" in proc.stdout
    assert bits(load_results(tmp_path / "st")) == bits(
        run_sweep(quad_sweep(), tmp_path / "t").table
    )


def test_dask_scheduler_address_end_to_end(targets, tmp_path):
    """`--scheduler tcp://…`: the CLI joins a running cluster (here one on loopback, its worker
    threads in this process), and a resume through it runs only the missing tasks."""
    distributed = pytest.importorskip("distributed")
    (tmp_path / "s.toml").write_text(TOML)
    with distributed.LocalCluster(
        n_workers=1,
        threads_per_worker=2,
        processes=False,
        protocol="tcp",
        host="127.0.0.1",
        dashboard_address=None,
    ) as cluster:
        args = ["sweep", "s.toml", "--store", "st", "--executor", "dask"]
        args += ["--scheduler", cluster.scheduler_address]
        proc = banach(*args, cwd=tmp_path, timeout=60)
        assert proc.returncode == 0, proc.stderr
        (tmp_path / "st" / "parts" / "task-000002.parquet").unlink()
        targets.unlink()
        proc = banach(*args, cwd=tmp_path, timeout=60)
        assert proc.returncode == 0 and "1 run now, 7 resumed" in proc.stdout, proc.stderr
        assert len(calls(targets)) == 2
    full = run_sweep(quad_sweep(), tmp_path / "full")
    assert bits(load_results(tmp_path / "st")) == bits(full.table)


def test_dask_a_scheduler_that_does_not_answer_is_bad_input(targets, tmp_path):
    pytest.importorskip("distributed")
    import socket

    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    (tmp_path / "s.toml").write_text(TOML)
    address = f"tcp://127.0.0.1:{port}"
    args = ["sweep", "s.toml", "--store", "st", "--executor", "dask", "--scheduler", address]
    proc = banach(*args, cwd=tmp_path, env={"BANACH_SCHEDULER_TIMEOUT": "1"}, timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and f"--scheduler {address}: no Dask scheduler answered" in lines[0]
    proc = banach("sweep", "s.toml", "--store", "st", "--scheduler", address, cwd=tmp_path)
    assert proc.returncode == 2 and "only with executor 'dask'" in proc.stderr


def test_dask_a_bad_scheduler_file_is_bad_input(targets, tmp_path):
    """`--scheduler-file F`: missing, naming a scheduler that does not answer, not JSON, or given
    with --scheduler: exit 2 with one line naming it; nothing is stored."""
    pytest.importorskip("distributed")
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    (tmp_path / "dead.json").write_text(json.dumps({"address": f"tcp://127.0.0.1:{port}"}))
    (tmp_path / "junk.json").write_text("not json")
    (tmp_path / "s.toml").write_text(TOML)
    dask = ["sweep", "s.toml", "--store", "st", "--executor", "dask"]
    cases = [
        (dask + ["--scheduler-file", "none.json"], "--scheduler-file none.json: no such file"),
        (dask + ["--scheduler-file", "dead.json"], "--scheduler-file dead.json: no Dask scheduler"),
        (
            dask + ["--scheduler-file", "junk.json"],
            "--scheduler-file junk.json: not a Dask scheduler file",
        ),
        (
            dask + ["--scheduler-file", "dead.json", "--scheduler", f"tcp://127.0.0.1:{port}"],
            "--scheduler-file dead.json: give either it or --scheduler",
        ),
        (
            ["sweep", "s.toml", "--store", "st", "--scheduler-file", "dead.json"],
            "--scheduler-file dead.json: only with executor 'dask'",
        ),
    ]
    for args, culprit in cases:
        proc = banach(*args, cwd=tmp_path, env={"BANACH_SCHEDULER_TIMEOUT": "1"}, timeout=60)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and culprit in lines[0], (args, lines)
        assert not list(tmp_path.glob("st/parts/*.parquet"))


# ------------------------------------------------------------------------------ batched targets
def cube_sweep(**kw) -> Sweep:
    defaults = dict(
        target="sweeptargets:cube",
        axes={"x": [0.0, 1.0, 2.0, 3.0, 4.0], "y": [0.5, 1.5, 2.5]},
        seed=3,
        points_per_task=4,
    )
    return Sweep(**{**defaults, **kw})


@pytest.fixture
def batch_log(targets, tmp_path, monkeypatch):
    log = tmp_path / "batches.log"
    monkeypatch.setenv("SWEEP_BATCH_LOG", str(log))
    return log


def test_a_batched_target_runs_once_per_task_padded_to_the_task_size(targets, batch_log, tmp_path):
    r = run_sweep(cube_sweep(), tmp_path / "b", workers=1)
    # 15 points in tasks of 4: four calls of 4 columns each (the last task padded from 3)
    assert calls(batch_log) == ["4 ['seed', 'x', 'y']"] * 4
    assert not calls(targets)  # the point-by-point function never ran
    plain = run_sweep(cube_sweep(target="sweeptargets:cube_plain"), tmp_path / "p")
    assert len(calls(targets)) == 15
    assert bits(r.table) == bits(plain.table)  # NumPy and Python floats: the same arithmetic
    assert r.table["point"].tolist() == list(range(15)) and r.failed == 0


def test_a_failing_batch_is_retried_point_by_point(targets, batch_log, tmp_path):
    sw = cube_sweep(axes={"x": [12.0, 13.0, 14.0, 15.0, 16.0], "y": [1.0]}, points_per_task=2)
    r = run_sweep(sw, tmp_path / "s", workers=1)
    assert len(calls(batch_log)) == 3  # every task tried as a batch once
    assert sorted(calls(targets)) == ["12.0 1.0", "13.0 1.0"]  # only the failing task, by point
    row = r.table.set_index("x")
    assert row.loc[13.0, "error"] == "ValueError: no closed loop at x = 13"
    assert (
        r.failed == 1 and row.loc[12.0, "f"] == 12.0**3 + 1.0 + (row.loc[12.0, "seed"] % 97) * 1e-9
    )


def test_a_batch_of_the_wrong_shape_fails_its_points_naming_the_shape(targets, batch_log, tmp_path):
    sw = cube_sweep(axes={"x": [20.0, 21.0, 22.0], "y": [1.0]}, points_per_task=2)
    r = run_sweep(sw, tmp_path / "s", workers=1)
    assert r.failed == 2 and not calls(targets)
    err = r.table.set_index("x").loc[21.0, "error"]
    assert err == (
        "TypeError: the batch returned metric 'f' of shape (3,): must be (2,), one number per point"
    )
    assert not isinstance(r.table.set_index("x").loc[22.0, "error"], str)  # no error


def lti_sweep(**kw) -> Sweep:
    """The built-in batched JAX target: 12 loops of 60 steps, tasks of 5 (the last one padded)."""
    defaults = dict(
        target="banach.sweep:rfpt_lti_tracking",
        axes={"model_error": [0.5, 0.8, 1.5], "A_c": Range(1e-5, 1e-2, 4, log=True)},
        fixed={"duration": 0.06},
        points_per_task=5,
    )
    return Sweep(**{**defaults, **kw})


def test_builtin_batched_target_equals_its_point_by_point_form(tmp_path):
    from banach.sweep import rfpt_lti_tracking

    sw = lti_sweep()
    r = run_sweep(sw, tmp_path / "s", workers=2)
    assert r.failed == 0 and set(rfpt_lti_tracking.METRICS) <= set(r.table.columns)
    for _, row in r.table.iterrows():
        one = rfpt_lti_tracking({"duration": 0.06, "model_error": row.model_error, "A_c": row.A_c})
        for m, v in one.items():
            if math.isnan(v):
                assert math.isnan(row[m]), (m, row)
            else:  # vmap and the single loop may differ by round-off only
                assert row[m] == pytest.approx(v, rel=1e-12, abs=1e-300), (m, row)
    assert r.table["diverged"].sum() >= 1 and (r.table["diverged"] == 0).sum() >= 1


def test_builtin_batched_target_is_bitwise_the_same_on_threads_processes_and_resumed(tmp_path):
    a = run_sweep(lti_sweep(), tmp_path / "a", executor="threads", workers=2)
    b = run_sweep(lti_sweep(), tmp_path / "b", executor="processes", workers=2)
    assert bits(a.table) == bits(b.table)
    store = tmp_path / "c"
    run_sweep(lti_sweep(), store, workers=1)
    for t in (0, 2):  # the first task and the padded last one lost
        (store / "parts" / f"task-{t:06d}.parquet").unlink()
    again = run_sweep(lti_sweep(), store, workers=2)
    assert (again.ran, again.resumed) == (2, 1)
    assert bits(again.table) == bits(a.table)


def test_builtin_batch_refuses_bad_columns_naming_them():
    from banach.sweep import rfpt_lti_tracking

    batch = rfpt_lti_tracking.batch
    with pytest.raises(ValueError, match="unknown parameter 'K'"):
        batch({"K": np.ones(2)})
    with pytest.raises(ValueError, match="one length"):
        batch({"A_c": np.ones(2), "K_c": np.ones(3)})
    with pytest.raises(ValueError, match=r"duration = 0.002: must be at least 4 steps"):
        batch({"duration": np.array([0.002])})
    with pytest.raises(ValueError, match=r"dt = -0.001: must be a finite time step > 0"):
        batch({"dt": np.array([-1e-3])})
    with pytest.raises(ValueError, match="A_c = .*must be numbers"):
        batch({"A_c": np.array(["big"])})


def test_process_workers_get_the_drivers_compilation_cache(tmp_path):
    """A spawned worker compiles into the driver's persistent cache (JAX's config, handed on)."""
    code = f"""
import jax, pathlib
import banach
from banach.sweep import Range, Sweep, run_sweep
jax.config.update("jax_compilation_cache_dir", {str(tmp_path / "cache")!r})
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
sw = Sweep(target="banach.sweep:rfpt_lti_tracking", axes={{"A_c": Range(1e-5, 1e-3, 3, log=True)}},
           fixed={{"duration": 0.01}}, points_per_task=3)
r = run_sweep(sw, {str(tmp_path / "s")!r}, executor="processes", workers=1)
assert r.failed == 0
print(len(list(pathlib.Path({str(tmp_path / "cache")!r}).iterdir())))
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert int(proc.stdout.strip().splitlines()[-1]) >= 1


LTI_TOML = """\
target = "banach.sweep:rfpt_lti_tracking"
points_per_task = 5
[fixed]
duration = 0.06
[axes]
model_error = [0.5, 0.8, 1.5]
A_c = { range = [1e-5, 1e-2], count = 4, log = true }
"""


def test_dask_local_cluster_runs_the_batched_target_bitwise_as_threads(tmp_path):
    pytest.importorskip("distributed")
    assert load_sweep_text(tmp_path, LTI_TOML).fingerprint() == lti_sweep().fingerprint()
    args = ["sweep", "s.toml", "--store", "st", "--executor", "dask", "--workers", "2"]
    proc = banach(*args, cwd=tmp_path, timeout=180)
    assert proc.returncode == 0, proc.stderr
    threads = run_sweep(lti_sweep(), tmp_path / "t", workers=2)
    assert bits(load_results(tmp_path / "st")) == bits(threads.table)


def load_sweep_text(tmp_path, text: str) -> Sweep:
    (tmp_path / "s.toml").write_text(text)
    return load_sweep(tmp_path / "s.toml")


@pytest.mark.parametrize(
    "kw, culprit",
    [
        ({"pad_to": 0}, "pad_to=0"),
        ({"pad_to": 2.5}, "pad_to=2.5"),
        ({"jax_cache": "dir"}, "jax_cache='dir'"),
    ],
)
def test_run_task_refuses_bad_arguments_naming_them(targets, kw, culprit):
    from banach.sweep import run_task

    with pytest.raises(SweepError, match=f"run_task: {culprit}"):
        run_task("sweeptargets:cube", 0, [], (), **kw)
