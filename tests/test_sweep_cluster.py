"""`banach sweep` on a Dask cluster started the way batch jobs start one: `dask scheduler
--scheduler-file F` and `dask worker --scheduler-file F` as separate processes (here on loopback,
two single-threaded workers with nannies), the sweep joining it with `--scheduler-file F`.

- the command-line path end to end, bitwise equal to the threads default;
- a worker killed mid-sweep (SIGKILL in the middle of a point): the nanny restarts it, Dask
  reruns the lost task, the sweep ends complete and bitwise equal;
- one compilation per worker process: the built-in batched JAX target lowers its kernel in a
  worker's first task and never again in the later ones.

Every process has a hard timeout; the cluster is torn down by killing its process groups.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from banach.sweep import load_results, run_sweep
from test_sweep import TARGETS, TOML, bits, calls, quad_sweep

pytest.importorskip("distributed")

#: a JAX target: the built-in batched RFPT loop, logging (pid, lowerings so far) per batch
COUNTING_TARGET = """
import os

import jax.monitoring

from banach.sweep import rfpt_lti_tracking

_LOWERED = [0]


def _count(event, duration, **kwargs):
    if event == "/jax/core/compile/jaxpr_to_mlir_module_duration":
        _LOWERED[0] += 1


jax.monitoring.register_event_duration_secs_listener(_count)


def lti(p):
    return rfpt_lti_tracking(p)


def _lti_batch(cols):
    out = rfpt_lti_tracking.batch(cols)
    with open(os.environ["SWEEP_COMPILE_LOG"], "a") as f:
        f.write(f"{os.getpid()} {_LOWERED[0]}\\n")
    return out


lti.batch = _lti_batch
lti.PARAMETERS = rfpt_lti_tracking.PARAMETERS
lti.METRICS = rfpt_lti_tracking.METRICS
lti.UNITS = rfpt_lti_tracking.UNITS
"""

START_TIMEOUT_S = 90


def _spawn(args, env, log):
    return subprocess.Popen(
        [sys.executable, "-m", "distributed.cli." + args[0], *args[1:]],
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,  # its own process group: the nanny's worker dies with it
    )


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """(scheduler file, directory of the targets, environment); workers see SWEEP_LOG,
    SWEEP_KILL_MARK (a file that exists only while a test wants a worker killed) and
    SWEEP_COMPILE_LOG under the module's directory."""
    base = tmp_path_factory.mktemp("cluster")
    mods = base / "mods"
    mods.mkdir()
    (mods / "sweeptargets.py").write_text(TARGETS)
    (mods / "countingtargets.py").write_text(COUNTING_TARGET)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(mods), env.get("PYTHONPATH", "")])
    env.update(
        SWEEP_LOG=str(base / "calls.log"),
        SWEEP_KILL_MARK=str(base / "kill-once"),
        SWEEP_KILL_AT="3.0",
        SWEEP_COMPILE_LOG=str(base / "compiles.log"),
        JAX_PLATFORMS="cpu",
    )
    sched_file = base / "scheduler.json"
    log = open(base / "cluster.log", "w")
    procs = [
        _spawn(
            [
                "dask_scheduler",
                "--host",
                "127.0.0.1",
                "--port",
                "0",
                "--no-dashboard",
                "--scheduler-file",
                str(sched_file),
            ],
            env,
            log,
        )
    ]
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while not sched_file.exists():
            assert time.monotonic() < deadline, (base / "cluster.log").read_text()[-3000:]
            time.sleep(0.2)
        for i in range(2):
            procs.append(
                _spawn(
                    [
                        "dask_worker",
                        "--scheduler-file",
                        str(sched_file),
                        "--nthreads",
                        "1",
                        "--host",
                        "127.0.0.1",
                        "--no-dashboard",
                        "--name",
                        f"w{i}",
                        "--death-timeout",
                        "60",
                    ],
                    env,
                    log,
                )
            )
        from distributed import Client

        with Client(scheduler_file=str(sched_file), timeout=30) as client:
            client.wait_for_workers(2, timeout=START_TIMEOUT_S)
        yield sched_file, base, env
    finally:
        for p in reversed(procs):
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(timeout=30)
        log.close()


def _sweep(cluster, tmp_path, toml, *extra):
    sched_file, _, env = cluster
    (tmp_path / "s.toml").write_text(toml)
    args = ["sweep", "s.toml", "--store", "st", "--executor", "dask"]
    return subprocess.run(
        [sys.executable, "-m", "banach", *args, "--scheduler-file", str(sched_file), *extra],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
    )


def test_scheduler_file_end_to_end_equals_threads(cluster, tmp_path, monkeypatch):
    _, base, _ = cluster
    (base / "calls.log").unlink(missing_ok=True)
    proc = _sweep(cluster, tmp_path, TOML)
    assert proc.returncode == 0, proc.stderr
    assert "8 tasks (8 run now, 0 resumed)" in proc.stdout
    assert len(calls(base / "calls.log")) == 15  # every point once, on the workers
    monkeypatch.syspath_prepend(str(base / "mods"))
    monkeypatch.delenv("SWEEP_LOG", raising=False)
    assert bits(load_results(tmp_path / "st")) == bits(
        run_sweep(quad_sweep(), tmp_path / "threads").table
    )


def test_a_worker_killed_mid_sweep_ends_complete_and_bitwise_equal(cluster, tmp_path, monkeypatch):
    _, base, _ = cluster
    (base / "calls.log").unlink(missing_ok=True)
    mark = base / "kill-once"
    mark.write_text("")  # the worker that computes x = 3.0 first SIGKILLs itself
    proc = _sweep(cluster, tmp_path, TOML)
    assert proc.returncode == 0, proc.stderr
    assert not mark.exists()  # a worker was killed
    assert "8 tasks (8 run now, 0 resumed), 15 points, 0 failed" in proc.stdout
    done = calls(base / "calls.log")
    # the killed point ran twice (once cut short); the other points once, or twice where their
    # task's result was still held by the killed worker (Dask recomputes lost results)
    assert done.count("3.0 0.01") == 2
    assert set(done) == {f"{x!r} {y!r}" for x in map(float, range(5)) for y in (0.01, 0.1, 1.0)}
    assert all(done.count(line) in (1, 2) for line in done)
    monkeypatch.syspath_prepend(str(base / "mods"))
    monkeypatch.delenv("SWEEP_LOG", raising=False)
    assert bits(load_results(tmp_path / "st")) == bits(
        run_sweep(quad_sweep(), tmp_path / "threads").table
    )


def test_one_compilation_per_worker_process(cluster, tmp_path):
    _, base, _ = cluster
    log = base / "compiles.log"
    log.unlink(missing_ok=True)
    toml = """\
target = "countingtargets:lti"
points_per_task = 3
[fixed]
duration = 0.06
[axes]
model_error = [0.5, 0.8, 1.5, 2.0]
A_c = { range = [1e-5, 1e-2], count = 6, log = true }
"""
    proc = _sweep(cluster, tmp_path, toml)
    assert proc.returncode == 0, proc.stderr
    assert "8 tasks (8 run now, 0 resumed), 24 points, 0 failed" in proc.stdout
    per_pid: dict[str, list[int]] = {}
    for line in log.read_text().splitlines():
        pid, lowered = line.split()
        per_pid.setdefault(pid, []).append(int(lowered))
    assert sum(map(len, per_pid.values())) == 8
    for pid, counts in per_pid.items():
        # lowerings are counted from the worker's start: its first task compiled the kernel
        # (and the batching helper's few small functions); no later task compiled anything
        assert counts[0] > 0 and set(counts) == {counts[0]}, (pid, counts)
    assert any(len(c) > 1 for c in per_pid.values())  # some worker ran more than one task
