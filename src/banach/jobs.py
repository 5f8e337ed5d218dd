"""Experiments of ``banach reproduce --jobs N`` run side by side, each in a ``banach run`` process.

A child is ``python -m banach run NAME --out DIR/NAME [--quick] [--force] [--dt-check]
--no-progress [--progress-fd FD]``: the code path of a single run, so each child writes its
experiment's directory atomically, and a failure (exit 2 or 3) or an interruption (130, 143)
leaves the previous results of that experiment as they were. With ``--progress-fd`` the child
sends its progress as JSON lines (:class:`PipeProgress`) for the parent's bars.

Children run in their own session: a Ctrl-C in the terminal reaches the parent only, which
sends one SIGTERM to every running child (a child's SIGINT may be ignored, when the parent was
started from a background shell; SIGTERM takes the same cleanup path in ``banach run``) and
waits while they clean up — so no child is interrupted twice in the middle of its cleanup.
A child also ends (as on SIGTERM, writing nothing) when the parent dies, even by ``kill -9``:
its environment names the parent (``BANACH_PARENT_PID``) and ``banach.cli`` arms Linux's
parent-death signal, or watches the parent's pid elsewhere.
"""

from __future__ import annotations

import contextlib
import json
import os
import selectors
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from .experiments.base import Progress

#: the child's environment names its parent (banach.cli: the child dies with it, even on kill -9)
PARENT_ENV = "BANACH_PARENT_PID"

__all__ = [
    "Job",
    "Finished",
    "PipeProgress",
    "cpu_count",
    "memory_gib",
    "run_jobs",
    "run_speed_flags",
]

_POLL_S = 0.1


def cpu_count() -> int:
    """The cores this process may run on (the affinity mask where the OS has one)."""
    with contextlib.suppress(AttributeError, OSError):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def memory_gib() -> float | None:
    """This machine's memory in GiB (``MemTotal`` of ``/proc/meminfo``), or None where it cannot
    be read (no /proc: not Linux)."""
    with contextlib.suppress(OSError, ValueError, IndexError):
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return int(line.split()[1]) / 2**20  # kB
    return None


class PipeProgress:
    """The child's side: a :class:`~banach.experiments.Progress` writing one JSON object per
    line to file descriptor ``fd`` — ``{"start": [total, description]}``, ``{"advance": n}``."""

    def __init__(self, fd: int) -> None:
        self._file = os.fdopen(fd, "w", buffering=1, encoding="utf-8")

    def start(self, total: int, description: str) -> None:
        self._send({"start": [total, str(description)]})

    def advance(self, n: int = 1) -> None:
        self._send({"advance": n})

    def _send(self, event: dict) -> None:
        with contextlib.suppress(OSError, ValueError):  # a parent that has gone stops listening
            self._file.write(json.dumps(event) + "\n")


@dataclass
class Job:
    """One child: ``name`` (for messages) and the ``banach`` arguments after the program."""

    name: str
    args: list[str]


@dataclass
class Finished:
    """A child that has exited: its exit status and what it wrote to stdout and stderr."""

    name: str
    code: int
    stdout: str
    stderr: str


@dataclass
class _Child:
    job: Job
    proc: subprocess.Popen
    pipe: int
    out: object
    err: object
    progress: Progress
    buffer: bytes = field(default=b"")

    def feed(self, data: bytes) -> None:
        self.buffer += data
        *lines, self.buffer = self.buffer.split(b"\n")
        for line in lines:
            with contextlib.suppress(ValueError, TypeError, KeyError, IndexError):
                event = json.loads(line)
                if "start" in event:
                    total, description = event["start"]
                    self.progress.start(total, description)
                elif "advance" in event:
                    self.progress.advance(int(event["advance"]))

    def finish(self) -> Finished:
        with contextlib.suppress(OSError):
            while data := os.read(self.pipe, 65536):
                self.feed(data)
        os.close(self.pipe)
        texts = []
        for f in (self.out, self.err):
            f.seek(0)
            texts.append(f.read().decode("utf-8", "replace"))
            f.close()
        return Finished(self.job.name, self.proc.returncode, *texts)


def _spawn(job: Job, progress: Progress) -> _Child:
    r, w = os.pipe()
    out, err = tempfile.TemporaryFile(), tempfile.TemporaryFile()
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "banach", *job.args, "--progress-fd", str(w)],
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=err,
            pass_fds=(w,),
            start_new_session=True,
            env={**os.environ, PARENT_ENV: str(os.getpid())},
        )
    except BaseException:
        os.close(r)
        out.close()
        err.close()
        raise
    finally:
        os.close(w)
    os.set_blocking(r, False)
    return _Child(job, proc, r, out, err, progress)


def run_jobs(
    jobs: Sequence[Job],
    parallel: int,
    progress_for: Callable[[Job], Progress],
    on_finish: Callable[[Finished], None],
) -> Finished | None:
    """Run ``jobs`` with at most ``parallel`` children at once, in the given order.

    ``progress_for(job)`` gives the :class:`Progress` that a child's events go to;
    ``on_finish`` is called for each child as it exits. After the first failure (an exit status
    other than 0) no new child starts; the running ones finish. Returns the first failure, or
    None.

    SIGINT and SIGTERM (where not ignored) only set a flag while this runs, so no interruption
    can fall between starting a child and recording it; at the flag every running child gets
    SIGTERM and is waited for, then the signal is raised again under the previous handlers
    (Ctrl-C: KeyboardInterrupt).
    """
    if parallel < 1:
        raise ValueError(f"parallel must be >= 1, got {parallel}")
    pending = list(jobs)
    running: list[_Child] = []
    failure: Finished | None = None
    received: list[int] = []
    with _deferred_signals(received), selectors.DefaultSelector() as sel:
        while (pending or running) and not received:
            while pending and failure is None and len(running) < parallel:
                job = pending.pop(0)
                child = _spawn(job, progress_for(job))
                running.append(child)
                sel.register(child.pipe, selectors.EVENT_READ, child)
            if not running:
                break
            for key, _ in sel.select(_POLL_S):
                with contextlib.suppress(BlockingIOError):
                    key.data.feed(os.read(key.fd, 65536))
            for child in [c for c in running if c.proc.poll() is not None]:
                running.remove(child)
                sel.unregister(child.pipe)
                done = child.finish()
                if done.code != 0 and failure is None:
                    failure = done
                on_finish(done)
        if received:
            for child in running:
                with contextlib.suppress(ProcessLookupError):
                    child.proc.send_signal(signal.SIGTERM)
            for child in running:
                child.proc.wait()
                child.finish()
    if received:
        signal.raise_signal(received[0])
    return failure


@contextlib.contextmanager
def _deferred_signals(received: list[int]):
    """SIGINT and SIGTERM append to ``received`` instead of acting (main thread only; a signal
    that is ignored stays ignored); the previous handlers come back on exit."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(sig) is not signal.SIG_IGN:
            old[sig] = signal.signal(sig, lambda signum, frame: received.append(signum))
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


@contextlib.contextmanager
def run_speed_flags(drop: Sequence[str]):
    """``XLA_FLAGS`` without the flags ``drop`` (``--quick``'s compile-speed flags,
    ``banach.cli.QUICK_XLA_FLAGS``) while worker processes are started: they inherit the
    environment at their start, and XLA reads the flags when JAX is first imported there. For
    workers that call one compiled step hundreds of times (a simglucose patient's day: 480 CGM
    samples) compiling for speed does not pay: the step runs ≈ 3× slower (t1dm-simglucose,
    t1dm-map). This process's own JAX has read its flags already."""
    old = os.environ.get("XLA_FLAGS")
    kept = [f for f in (old or "").split() if f not in drop]
    try:
        if old is not None:
            os.environ["XLA_FLAGS"] = " ".join(kept)
        yield
    finally:
        if old is not None:
            os.environ["XLA_FLAGS"] = old
