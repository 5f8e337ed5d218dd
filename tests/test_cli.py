"""The command line and the output contract (docs/output.md), driven with a dummy experiment.

The dummy below is not a thesis experiment: it makes a few numbers and one figure in
milliseconds, and its ``mode`` parameter makes it succeed, diverge, fail or be interrupted at a
chosen point. In-process tests register it with ``banach.experiments.register``; the subprocess
tests (real exit codes, real stderr, real Ctrl-C) reach it through the environment variable
``BANACH_EXTRA_EXPERIMENTS=test_cli`` with this directory on ``PYTHONPATH``.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from click.testing import CliRunner

from banach import cli as cli_module
from banach.experiments.base import (
    Experiment,
    ExperimentResult,
    Param,
    RunResult,
    claim,
)

HERE = pathlib.Path(__file__).resolve().parent
NAME = "dummy-exp"


class Dummy(Experiment):
    """A test double: one LTI-like run and one 'adaptive' run on a 2-point time grid."""

    name = NAME
    thesis_section = "0.0"
    thesis_figures = ("0.1",)
    summary = "a dummy experiment for the CLI tests"
    quick_note = "quick: nothing changes (it is a dummy)"
    key_metrics = ("rms",)
    params = (
        Param("dt", 1e-3, unit="s", doc="time step", low=0.0, low_inclusive=False),
        Param("horizon", 20, unit="steps", doc="horizon length", low=1, high=10_000),
        Param("B_c", 1.0, doc="a gain that must be positive", low=0.0, low_inclusive=False),
        Param("gain", -1.0, doc="a gain of either sign, never 0 [bold]", exclude=(0.0,)),
        Param(
            "mode",
            "ok",
            doc="what the dummy does",
            choices=(
                "ok",
                "diverge",
                "raise",
                "interrupt",
                "terminate",
                "fail_write",
                "interrupt_write",
                "no_units",
                "sleep",
                "finalizers",
            ),
        ),
        Param("plot", True, doc="write the figure"),
        Param("marker", "", doc="a file touched when run starts (for the signal test)"),
    )

    def run(self, params, quick, progress):
        if params["marker"]:
            pathlib.Path(params["marker"]).write_text("started")
        mode = params["mode"]
        progress.start(2, "dummy")
        if mode == "raise":
            raise RuntimeError("the dummy failed inside run")
        if mode == "interrupt":
            raise KeyboardInterrupt
        if mode == "terminate":  # what banach.cli's SIGTERM handler raises
            from banach.cli import _Terminated

            raise _Terminated
        if mode == "sleep":
            time.sleep(60)
        if mode == "finalizers":  # ~3 s mostly inside __del__, where a signal's exception is lost
            progress.start(3000, "finalizers")
            for _ in range(3000):
                obj = _SlowDel()
                del obj
                progress.advance()
        n = params["horizon"]
        t = np.arange(n) * params["dt"]
        runs = {}
        for run_name, scale in (("classic", 1.0), ("adaptive", 0.1)):
            import xarray as xr

            x = scale * np.sin(t)
            ds = xr.Dataset(
                {
                    "x": ("t", x, {"units": "m", "long_name": "realised"}),
                    "u": ("t", params["B_c"] * x, {"units": "N"}),
                },
                coords={"t": ("t", t, {"units": "s"})},
            )
            if mode == "no_units":
                ds["x"].attrs.pop("units")
            status, at = "ok", None
            if mode == "diverge" and run_name == "classic":
                status, at = "diverged", {"horizon": 3, "step": 1, "iteration": 57}
            runs[run_name] = RunResult(
                status=status,
                diverged_at=at,
                metrics={
                    "rms": float(np.sqrt(np.mean(x**2))),
                    "nan_metric": math.nan,
                    "count": np.int64(n),
                },
                data=ds,
            )
            progress.advance()
        return ExperimentResult(runs=runs, extra={"t": t}, compile_s=0.01, run_s=0.02)

    def figures(self, result, params, outdir):
        figs = []
        if params["plot"]:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt

            fig, ax = plt.subplots(figsize=(2, 1.5), dpi=50)
            for name, run in result.runs.items():
                ax.plot(run.data["t"], run.data["x"], label=name)
            ax.set_xlabel("t (s)")
            ax.set_ylabel("x (m)")
            fig.savefig(outdir / "trajectories.png")
            plt.close(fig)
            figs.append({"file": "trajectories.png", "thesis_figure": "0.1", "caption": "x(t)"})
        if params["mode"] == "fail_write":
            raise RuntimeError("the dummy failed while writing figures")
        if params["mode"] == "interrupt_write":
            raise KeyboardInterrupt
        return figs

    def claims(self, result, params):
        c = result.runs["classic"].metrics["rms"]
        a = result.runs["adaptive"].metrics["rms"]
        return [
            claim(
                "adaptive-better",
                "adaptive beats classic",
                "§0.0",
                "it is better",
                c / a,
                ">=",
                5.0,
            ),
            claim("adaptive-tiny", "adaptive is tiny", "§0.0", "it is tiny", a, "<", 0.0),
            claim("not-evaluable", "a NaN measurement", "§0.0", "n/a", math.nan, "<=", 1.0),
        ]


EXPERIMENT = Dummy()


class _SlowDel:
    def __del__(self):
        end = time.perf_counter() + 1e-3
        while time.perf_counter() < end:
            pass


# ------------------------------------------------------------------------------ fixtures/helpers
@pytest.fixture
def dummy(monkeypatch):
    """The dummy, registered in-process; the built-in experiments are left out (isolation)."""
    from banach import experiments

    monkeypatch.setattr(experiments, "BUILTIN", ())
    experiments.register(EXPERIMENT)
    yield EXPERIMENT
    experiments.unregister(NAME)


@pytest.fixture
def runner():
    return CliRunner()


def invoke(runner, *args):
    from banach.cli import cli

    return runner.invoke(cli, list(args), catch_exceptions=False)


def entries(path: pathlib.Path) -> list[str]:
    return sorted(p.name for p in path.iterdir())


def snapshot(path: pathlib.Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(path.iterdir())}


def strict_json(text: str):
    def bad(token):
        raise ValueError(f"non-strict JSON constant {token}")

    return json.loads(text, parse_constant=bad)


def run_ok(runner, out, *args):
    r = invoke(runner, "run", NAME, "--out", str(out), *args)
    assert r.exit_code == 0, r.stderr
    return r


def env_with_dummy() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["BANACH_EXTRA_EXPERIMENTS"] = "test_cli"
    env.setdefault("JAX_PLATFORMS", "cpu")
    return env


def banach(*args, cwd) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "banach", *args],
        cwd=cwd,
        env=env_with_dummy(),
        capture_output=True,
        text=True,
        timeout=120,
    )


# ------------------------------------------------------------------------------ list and help
def test_list_and_names(dummy, runner):
    r = invoke(runner, "list")
    assert r.exit_code == 0
    assert NAME in r.stdout and "§0.0" in r.stdout and "a dummy experiment" in r.stdout
    r = invoke(runner, "list", "--names")
    assert r.exit_code == 0
    assert NAME in r.stdout.splitlines()
    assert all(line.strip() == line and " " not in line for line in r.stdout.splitlines())


def test_run_help_without_name(runner):
    r = invoke(runner, "run", "--help")
    assert r.exit_code == 0
    assert "--set KEY=VALUE" in r.stdout and "--config" in r.stdout and "--force" in r.stdout


def test_run_name_help_lists_keys(dummy, runner):
    r = invoke(runner, "run", NAME, "--help")
    assert r.exit_code == 0, r.stderr
    out = r.stdout
    for p in EXPERIMENT.params:
        assert p.name in out
    assert "0.001" in out and "steps" in out  # defaults and units
    assert "a number > 0" in out and "an integer in [1, 10000]" in out  # allowed ranges
    assert "'ok', 'diverge'" in out and "horizon length" in out  # choices and docs
    assert "[bold]" in out  # docs are text, not rich markup
    assert EXPERIMENT.quick_note in out
    assert "--config" in out  # the generic options too
    # --help wins over (even bad) --set values and writes nothing
    r = invoke(runner, "run", NAME, "--set", "dt=-1", "-h")
    assert r.exit_code == 0 and "horizon" in r.stdout


# ------------------------------------------------------------------------------ bad input: exit 2
BAD = [
    (["run", "no-such-exp"], ["'no-such-exp'", NAME]),
    (["run", NAME, "--set", "foo=3"], ["foo=", "allowed keys", "dt, horizon"]),
    (["run", NAME, "--set", "dt=abc"], ["dt='abc'", "a number > 0"]),
    (["run", NAME, "--set", "dt=nan"], ["dt=nan", "a number > 0"]),
    (["run", NAME, "--set", "dt=inf"], ["dt=inf", "a number > 0"]),
    (["run", NAME, "--set", "dt=-1"], ["dt=-1.0", "a number > 0", "in s"]),
    (["run", NAME, "--set", "horizon=0"], ["horizon=0", "an integer in [1, 10000]"]),
    (["run", NAME, "--set", "horizon=2.5"], ["horizon=2.5", "an integer in [1, 10000]"]),
    (["run", NAME, "--set", "horizon=1e9"], ["horizon=1000000000.0", "[1, 10000]"]),
    (["run", NAME, "--set", "B_c=0"], ["B_c=0.0", "a number > 0"]),
    (["run", NAME, "--set", "gain=0"], ["gain=0.0", "other than 0"]),
    (["run", NAME, "--set", "mode=fast"], ["mode='fast'", "one of 'ok'"]),
    (["run", NAME, "--set", "plot=maybe"], ["plot='maybe'", "true or false"]),
    (["run", NAME, "--set", "dt"], ["--set 'dt'", "KEY=VALUE"]),
    (["run", NAME, "--config", "missing.toml"], ["missing.toml", "no such file"]),
    (["run", NAME, "--bogus"], ["--bogus", "banach run --help"]),
    (["run"], ["NAME"]),
]


@pytest.mark.parametrize("args, words", BAD, ids=[" ".join(a[1:]) or "no-name" for a, _ in BAD])
def test_bad_input_exit_2_one_line_nothing_written(
    dummy, runner, tmp_path, monkeypatch, args, words
):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out"
    extra = ["--out", str(out)] if len(args) > 1 and args[1] == NAME else []
    r = invoke(runner, *args, *extra)
    assert r.exit_code == 2, (r.stdout, r.stderr)
    lines = r.stderr.splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("banach: error: ")
    assert "Traceback" not in r.stderr
    for w in words:
        assert w in lines[0]
    assert r.stdout == ""
    assert entries(tmp_path) == []  # no out/, no results/, no temporary directory


HUGE = "9" * 400


@pytest.mark.parametrize("how", ["set", "config", "seed"])
def test_huge_integer_is_bad_input(dummy, runner, tmp_path, monkeypatch, how):
    """An integer of hundreds of digits (float() of it overflows): exit 2, one line naming the key,
    the value abbreviated and what is allowed; never an OverflowError."""
    from banach import experiments

    monkeypatch.chdir(tmp_path)
    args = ["run", NAME, "--out", str(tmp_path / "out")]
    key, allowed = "horizon", "an integer in [1, 10000]"
    if how == "set":
        args += ["--set", f"horizon={HUGE}"]
    elif how == "config":
        (tmp_path / "c.toml").write_text(f"horizon = {HUGE}\n")
        args += ["--config", str(tmp_path / "c.toml")]
    else:
        seeded = type(
            "Seeded",
            (Dummy,),
            {
                "name": "seeded",
                "params": Dummy.params + (Param("seed", 0, doc="random seed", low=0),),
            },
        )()
        monkeypatch.setattr(experiments, "_registered", {**experiments._registered})
        experiments.register(seeded)  # the copy above is dropped after the test
        args = ["run", "seeded", "--out", str(tmp_path / "out"), "--seed", HUGE]
        key, allowed = "seed", "an integer >= 0"
    r = invoke(runner, *args)
    assert r.exit_code == 2, r.stderr
    (line,) = r.stderr.splitlines()
    assert (
        line.startswith(f"banach: error: parameter {key}=999999") and f"must be {allowed}" in line
    )
    assert "characters)" in line and len(line) < 160
    assert not (tmp_path / "out").exists()


def test_bad_config_files(dummy, runner, tmp_path):
    out = tmp_path / "out"
    cases = {
        "unknown.toml": ("foo = 1\n", "foo=1"),
        "table.toml": ("[lti]\ndt = 1e-3\n", "[lti] is a table"),
        "syntax.toml": ("dt = = 1\n", "not valid TOML"),
        "type.toml": ("dt = [1, 2]\n", "dt=[1, 2]"),
        "range.toml": ("horizon = 0\n", "horizon=0"),
    }
    for file, (text, word) in cases.items():
        (tmp_path / file).write_text(text)
        r = invoke(runner, "run", NAME, "--config", str(tmp_path / file), "--out", str(out))
        assert r.exit_code == 2, (file, r.stderr)
        assert len(r.stderr.splitlines()) == 1 and word in r.stderr, (file, r.stderr)
    assert not out.exists()


# ------------------------------------------------------------------------------ config and --set
def test_config_merge_set_wins(dummy, runner, tmp_path):
    cfg = tmp_path / "cfg.toml"
    cfg.write_text('dt = 2e-3\nhorizon = 30\nmode = "ok"\nplot = false\n')
    out = tmp_path / "out"
    run_ok(runner, out, "--config", str(cfg), "--set", "horizon=40", "--set", "B_c=2")
    params = json.loads((out / "summary.json").read_text())["parameters"]
    assert params["dt"] == 2e-3  # from the file
    assert params["horizon"] == 40 and isinstance(params["horizon"], int)  # --set wins
    assert params["B_c"] == 2.0 and params["plot"] is False
    assert params["gain"] == -1.0  # default


def test_config_summary_json_round_trips(dummy, runner, tmp_path):
    """`--config DIR/summary.json` takes its parameters: the same parameters_hash, so the same
    DIR is replaced without --force; --set still wins; another experiment's summary: exit 2."""
    out, again = tmp_path / "out", tmp_path / "again"
    run_ok(runner, out, "--set", "horizon=30", "--set", "dt=2e-3", "--set", "plot=false")
    s = json.loads((out / "summary.json").read_text())
    run_ok(runner, again, "--config", str(out / "summary.json"))
    t = json.loads((again / "summary.json").read_text())
    assert t["parameters"] == s["parameters"] and t["parameters_hash"] == s["parameters_hash"]
    run_ok(runner, out, "--config", str(out / "summary.json"))  # same hash: no --force needed
    run_ok(runner, again, "--config", str(out / "summary.json"), "--set", "horizon=31", "--force")
    assert json.loads((again / "summary.json").read_text())["parameters"]["horizon"] == 31
    other = tmp_path / "other.json"
    other.write_text(json.dumps({**s, "experiment": "lti-rhc"}))
    r = invoke(runner, "run", NAME, "--config", str(other), "--out", str(tmp_path / "x"))
    assert r.exit_code == 2 and r.stderr.splitlines() == [
        f"banach: error: --config {other}: the summary of experiment 'lti-rhc', not of '{NAME}'"
    ]
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    r = invoke(runner, "run", NAME, "--config", str(bad), "--out", str(tmp_path / "x"))
    assert r.exit_code == 2 and "not valid JSON" in r.stderr and len(r.stderr.splitlines()) == 1


def test_int_param_takes_integral_float(dummy, runner, tmp_path):
    out = tmp_path / "out"
    run_ok(runner, out, "--set", "horizon=20.0")
    s = json.loads((out / "summary.json").read_text())
    assert s["parameters"]["horizon"] == 20 and isinstance(s["parameters"]["horizon"], int)


# ------------------------------------------------------------------------------ the output
def test_summary_has_every_field_and_is_strict_json(dummy, runner, tmp_path):
    from banach.results import parameters_hash

    out = tmp_path / "out"
    r = run_ok(runner, out, "--quick")
    assert r.stdout.splitlines() == [f"{out}: thesis: 1/3 reproduce (1 not evaluated)"]
    s = strict_json((out / "summary.json").read_text())
    from banach.results import summary_problem

    assert summary_problem(s) is None  # src/banach/summary.schema.json
    for key in (
        "experiment",
        "thesis_section",
        "thesis_figures",
        "quick",
        "parameters",
        "parameters_hash",
        "provenance",
        "runs",
        "key_metrics",
        "claims",
        "figures",
        "timing",
        "dt_check",
        "cohort",
    ):
        assert key in s, key
    assert s["experiment"] == NAME and s["thesis_section"] == "0.0"
    assert s["thesis_figures"] == ["0.1"] and s["quick"] is True
    assert s["parameters_hash"] == parameters_hash(s["parameters"])
    assert s["parameter_units"]["dt"] == "s"
    assert set(s["provenance"]) >= {
        "banach",
        "git",
        "jax",
        "jaxlib",
        "x64",
        "python",
        "machine",
        "started",
    }
    assert s["provenance"]["x64"] is True
    assert set(s["runs"]) == {"classic", "adaptive"}
    for run in s["runs"].values():
        assert run["status"] == "ok" and run["diverged_at"] is None
        assert run["metrics"]["nan_metric"] is None  # NaN -> null
        assert run["metrics"]["count"] == 20
    assert s["key_metrics"] == ["rms"]
    ids = [c["id"] for c in s["claims"]]
    assert ids == ["adaptive-better", "adaptive-tiny", "not-evaluable"]
    for c in s["claims"]:
        assert set(c) == {
            "id",
            "statement",
            "thesis",
            "measured",
            "criterion",
            "holds",
            "note",
            "kind",
        }
        assert set(c["thesis"]) == {"ref", "says"} and set(c["criterion"]) == {"op", "threshold"}
    assert [c["holds"] for c in s["claims"]] == [True, False, None]
    assert s["claims"][2]["measured"] is None and s["claims"][2]["note"]
    assert s["claims"][0]["measured"] == pytest.approx(10.0)
    assert s["figures"] == [{"file": "trajectories.png", "thesis_figure": "0.1", "caption": "x(t)"}]
    assert (out / "trajectories.png").read_bytes()[:4] == b"\x89PNG"
    assert s["timing"] == {"compile_s": 0.01, "run_s": 0.02}
    assert s["dt_check"] is None and s["cohort"] is None
    # nothing else beside the output directory
    assert entries(tmp_path) == ["out"]


def test_netcdf_opens_and_every_variable_has_units(dummy, runner, tmp_path):
    import xarray as xr

    out = tmp_path / "out"
    run_ok(runner, out)
    assert sorted(p.name for p in out.glob("*.nc")) == ["adaptive.nc", "classic.nc"]
    with open(out / "classic.nc", "rb") as f:
        assert f.read(4) == b"CDF\x02"  # NETCDF3 64-bit offset
    with xr.open_dataset(out / "classic.nc") as ds:
        assert {"x", "u", "t"} <= set(ds.variables)
        for name, var in ds.variables.items():
            assert "units" in var.attrs or "units" in var.encoding, name
        assert ds["x"].attrs["units"] == "m" and ds.attrs["banach_run"] == "classic"
        np.testing.assert_allclose(ds["x"].values, np.sin(np.arange(20) * 1e-3))
    s = json.loads((out / "summary.json").read_text())
    assert s["runs"]["classic"]["file"] == "classic.nc"


def test_missing_units_is_internal_error(dummy, runner, tmp_path):
    out = tmp_path / "out"
    r = invoke(runner, "run", NAME, "--out", str(out), "--set", "mode=no_units")
    assert r.exit_code == 3
    last = r.stderr.splitlines()[-1]
    assert last.startswith("banach: internal error: OutputError") and "variable(s) x " in last
    assert entries(tmp_path) == []


def test_diverged_run_is_a_result(dummy, runner, tmp_path):
    out = tmp_path / "out"
    r = run_ok(runner, out, "--set", "mode=diverge")
    assert "1/2 runs diverged" in r.stdout
    s = json.loads((out / "summary.json").read_text())
    assert s["runs"]["classic"]["status"] == "diverged"
    assert s["runs"]["classic"]["diverged_at"] == {"horizon": 3, "step": 1, "iteration": 57}
    assert s["runs"]["adaptive"]["status"] == "ok"


def test_dt_check_leaves_the_diverged_run_out(dummy, runner, tmp_path):
    out = tmp_path / "out"
    r = run_ok(runner, out, "--set", "mode=diverge", "--set", "plot=false", "--dt-check")
    assert r.stdout.strip().endswith("(1 diverged run(s) left out)")
    chk = json.loads((out / "summary.json").read_text())["dt_check"]
    assert chk["left_out"] == {"classic": "diverged at dt and at dt/2"}
    assert chk["values"]["rms"]["run"] == "adaptive"


def test_default_out_is_results_name(dummy, runner, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = invoke(runner, "run", NAME, "--set", "plot=false")
    assert r.exit_code == 0, r.stderr
    assert (tmp_path / "results" / NAME / "summary.json").is_file()
    assert entries(tmp_path / "results") == [NAME]


# ------------------------------------------------------------------------------ replacing DIR
def test_hash_conflict_same_params_and_force(dummy, runner, tmp_path):
    out = tmp_path / "out"
    run_ok(runner, out)
    before = snapshot(out)
    # different parameters, no --force: exit 2, old DIR untouched
    r = invoke(runner, "run", NAME, "--out", str(out), "--set", "horizon=30")
    assert r.exit_code == 2 and len(r.stderr.splitlines()) == 1
    assert "different parameters" in r.stderr and "--force" in r.stderr
    assert snapshot(out) == before
    # the same parameters: replaced silently (a stray file in the old DIR disappears)
    (out / "stray.txt").write_text("old")
    run_ok(runner, out)
    assert not (out / "stray.txt").exists()
    # --force with different parameters: replaced
    run_ok(runner, out, "--set", "horizon=30", "--force")
    assert json.loads((out / "summary.json").read_text())["parameters"]["horizon"] == 30
    assert entries(tmp_path) == ["out"]  # no .tmp-/.old- leftovers


def test_foreign_directory_needs_force(dummy, runner, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    r = invoke(runner, "run", NAME, "--out", str(out))
    assert r.exit_code == 2 and "not a banach output directory" in r.stderr
    assert (out / "notes.txt").read_text() == "mine"
    run_ok(runner, out, "--force")
    assert not (out / "notes.txt").exists()
    # an empty directory is simply used
    empty = tmp_path / "empty"
    empty.mkdir()
    run_ok(runner, empty)


def test_unwritable_parent(dummy, runner, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    r = invoke(runner, "run", NAME, "--out", str(blocker / "sub" / "out"))
    assert r.exit_code == 2 and str(blocker) in r.stderr and "not a directory" in r.stderr
    r = invoke(runner, "run", NAME, "--out", str(blocker))
    assert r.exit_code == 2 and "not a directory" in r.stderr


# --------------------------------------------------------------------------- failures: exit 3 / 130
@pytest.mark.parametrize("mode", ["raise", "fail_write"])
def test_internal_failure_exit_3_nothing_written(dummy, runner, tmp_path, mode):
    out = tmp_path / "out"
    r = invoke(runner, "run", NAME, "--out", str(out), "--set", f"mode={mode}")
    assert r.exit_code == 3
    assert "Traceback" in r.stderr and "the dummy failed" in r.stderr
    assert r.stderr.splitlines()[-1].startswith("banach: internal error: RuntimeError")
    assert entries(tmp_path) == []  # no DIR, no temporary directory


@pytest.mark.parametrize(
    "mode, code",
    [("fail_write", 3), ("interrupt", 130), ("interrupt_write", 130), ("terminate", 143)],
)
def test_failure_keeps_previous_dir(dummy, runner, tmp_path, mode, code):
    out = tmp_path / "out"
    run_ok(runner, out, "--set", "plot=false")
    before = snapshot(out)
    r = invoke(runner, "run", NAME, "--out", str(out), "--set", f"mode={mode}", "--force")
    assert r.exit_code == code
    if code == 130:
        assert r.stderr.splitlines() == ["banach: interrupted"]
    if code == 143:
        assert r.stderr.splitlines() == ["banach: terminated"]
    assert snapshot(out) == before
    assert entries(tmp_path) == ["out"]  # the temporary directory is gone


def _no_space(*args, **kwargs):
    import errno

    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


@pytest.mark.parametrize("where", ["netcdf", "summary", "report"])
def test_full_disk_exit_4_one_line_old_output_intact(dummy, runner, tmp_path, monkeypatch, where):
    """No space left on device (ENOSPC injected into the writer): exit 4 (docs/output.md), one
    line naming the output and the problem, no traceback; the previous output intact."""
    import xarray as xr

    out = tmp_path / "out"
    if where == "report":
        assert invoke(runner, "reproduce", "--out", str(out)).exit_code == 0
        args, shown = ["report", str(out)], f"{out}/report.html"
    else:
        run_ok(runner, out)
        args, shown = ["run", NAME, "--out", str(out)], f"output directory {out}"
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    if where == "netcdf":
        monkeypatch.setattr(xr.Dataset, "to_netcdf", _no_space)
    else:
        monkeypatch.setattr(os, "fsync", _no_space)  # summary.json and report.html are fsync'ed
    r = invoke(runner, *args)
    assert r.exit_code == 4, r.stderr
    assert r.stderr.splitlines() == [
        f"banach: error: {shown}: cannot write it: No space left on "
        "device (ENOSPC); nothing was written, a previous one is left as it was"
    ]
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert entries(tmp_path) == ["out"] and not list(out.glob(".*"))


# ------------------------------------------------------------------------------ the real process
# Each `python -m banach` pays the jax import (1-3 s), so the processes run side by side.
def test_subprocess_exit_codes_and_stderr(tmp_path):
    cases = {
        "nan": (["run", NAME, "--set", "dt=nan"], 2),
        "diverge": (["run", NAME, "--set", "mode=diverge", "--set", "plot=false"], 0),
    }
    procs = {
        key: subprocess.Popen(
            [sys.executable, "-m", "banach", *args, "--out", str(tmp_path / key)],
            cwd=tmp_path,
            env=env_with_dummy(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for key, (args, _) in cases.items()
    }
    done = {key: (*p.communicate(timeout=120), p.returncode) for key, p in procs.items()}
    for key, (stdout, stderr, rc) in done.items():
        assert rc == cases[key][1], (key, stderr)

    stdout, stderr, _ = done["nan"]
    assert (
        stderr.splitlines() == ["banach: error: parameter dt=nan: must be a number > 0 (in s)"]
        and stdout == ""
    )
    stdout, stderr, _ = done["diverge"]
    out = tmp_path / "diverge"
    assert stdout.splitlines() == [
        f"{out}: thesis: 1/3 reproduce (1 not evaluated); 1/2 runs diverged"
    ]
    assert stderr == ""  # no progress bar when stderr is not a terminal
    assert entries(tmp_path) == ["diverge"]  # nothing from the failed run


def sigint_when_started(
    cmd, marker: pathlib.Path, *, cwd, env, delay: float = 0.0
) -> tuple[int, str]:
    """Start ``cmd``, send SIGINT (a real Ctrl-C) ``delay`` s after it has written ``marker``;
    (status, stderr)."""
    # SIGINT at its default in the child, as under a terminal: a shell running this suite in the
    # background (no job control) starts it with SIGINT ignored, and Python keeps it ignored
    p = subprocess.Popen(
        cmd,
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline = time.monotonic() + 180  # a loaded CI machine starts Python + JAX slowly
        while not marker.exists():
            assert p.poll() is None, p.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.02)
        time.sleep(delay)
        p.send_signal(signal.SIGINT)
        _, stderr = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return p.returncode, stderr


@pytest.mark.skipif(os.name != "posix", reason="POSIX signals")
def test_subprocess_ctrl_c_leaves_previous_dir(dummy, runner, tmp_path):
    out = tmp_path / "out"
    run_ok(runner, out, "--set", "plot=false")
    before = snapshot(out)
    marker = tmp_path / "started"
    returncode, stderr = sigint_when_started(
        [
            sys.executable,
            "-m",
            "banach",
            "run",
            NAME,
            "--out",
            str(out),
            "--force",
            "--set",
            "mode=sleep",
            "--set",
            f"marker={marker}",
        ],
        marker,
        cwd=tmp_path,
        env=env_with_dummy(),
    )
    assert returncode == 130, stderr
    assert stderr.splitlines() == ["banach: interrupted"]
    assert snapshot(out) == before
    assert entries(tmp_path) == ["out", "started"]


@pytest.mark.skipif(os.name != "posix", reason="POSIX signals")
def test_subprocess_sigint_at_random_times_is_never_lost(dummy, runner, tmp_path):
    """SIGINT at random times while the run spends its time in ``__del__`` methods, where the
    interpreter drops a KeyboardInterrupt ("Exception ignored"): every time exit 130, the
    previous DIR untouched (the run checks the signal at each progress step and before it
    renames its output into place)."""
    import random

    out = tmp_path / "out"
    run_ok(runner, out, "--set", "plot=false")
    before = snapshot(out)
    rng = random.Random(19)
    for trial in range(4):
        marker = tmp_path / f"started{trial}"
        delay = rng.uniform(0.0, 1.5)
        returncode, stderr = sigint_when_started(
            [
                sys.executable,
                "-m",
                "banach",
                "run",
                NAME,
                "--out",
                str(out),
                "--force",
                "--set",
                "mode=finalizers",
                "--set",
                "plot=false",
                "--set",
                f"marker={marker}",
            ],
            marker,
            cwd=tmp_path,
            env=env_with_dummy(),
            delay=delay,
        )
        assert returncode == 130, (trial, delay, stderr)
        assert stderr.splitlines() == ["banach: interrupted"], stderr  # no "Exception ignored"
        assert snapshot(out) == before, (trial, delay)
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith("started")) == ["out"]


def test_quick_compilation_adds_its_flags_and_never_overrides_the_users(monkeypatch):
    """`--quick`'s XLA flags go into XLA_FLAGS before JAX's backend exists; a flag the user set
    keeps the user's value, and once the backend exists nothing changes (it would not apply)."""
    from jax._src import xla_bridge

    monkeypatch.setattr(xla_bridge, "backends_are_initialized", lambda: False)
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    cli_module._quick_compilation()
    assert os.environ["XLA_FLAGS"].split() == list(cli_module.QUICK_XLA_FLAGS)
    monkeypatch.setenv(
        "XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true --xla_force_host_platform_device_count=2"
    )
    cli_module._quick_compilation()
    assert os.environ["XLA_FLAGS"].split() == [
        "--xla_cpu_use_fusion_emitters=true",
        "--xla_force_host_platform_device_count=2",
        "--xla_backend_optimization_level=0",
    ]
    monkeypatch.setattr(xla_bridge, "backends_are_initialized", lambda: True)
    monkeypatch.setenv("XLA_FLAGS", "")
    cli_module._quick_compilation()
    assert os.environ["XLA_FLAGS"] == ""


def test_t1dm_blow_up_is_a_reported_divergence(tmp_path):
    """A meal rate of 1e300 g/min blows every T1DM run up: exit 0, each run `diverged` with its
    `diverged_at`, claims not evaluated, and stderr empty (no traceback, no NumPy warning)."""
    out = tmp_path / "t1dm"
    meals = json.dumps([{"start": 5, "duration": 15, "rate": 1e300}])
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "banach",
            "run",
            "t1dm-rhc",
            "--quick",
            "--out",
            str(out),
            "--set",
            "t_end=200",
            "--set",
            f"meals={meals}",
        ],
        cwd=tmp_path,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode == 0, p.stderr
    assert p.stderr == ""
    s = strict_json((out / "summary.json").read_text())
    assert s["runs"] and all(
        r["status"] == "diverged" and r["diverged_at"] for r in s["runs"].values()
    )
    assert all(c["holds"] is None for c in s["claims"])
    from banach.report import tally

    assert p.stdout.splitlines() == [
        f"{out}: {tally(s['claims'])}; {len(s['runs'])}/{len(s['runs'])} runs diverged"
    ]
    assert tally(s["claims"]).startswith("thesis: 0/") and "checks: 0/" in tally(s["claims"])


# ------------------------------------------------------------------------------ start-up
def test_list_and_help_do_not_import_jax(tmp_path):
    """`banach list` and `banach run NAME --help` read the experiments' catalogue, not their
    modules: JAX (seconds to import) is never imported (benchmarks/startup.py times them)."""
    code = (
        "import sys\nfrom banach.cli import main\n"
        "codes = [main(['list']), main(['list', '--names']), main(['run', 'lti-rhc', '--help']),"
        " main(['run', 't1dm-rhc', '-h'])]\n"
        "print(codes, sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', "
        "'numpy')"
        " or m.startswith('banach.experiments.') and m != 'banach.experiments._catalog'"
        " and m != 'banach.experiments.base'))\n"
    )
    p = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
        env={k: v for k, v in os.environ.items() if k != "BANACH_EXTRA_EXPERIMENTS"},
    )
    assert p.returncode == 0, p.stderr
    last = p.stdout.splitlines()[-1]
    assert last == "[0, 0, 0, 0] []", last
    assert "lti-rhc" in p.stdout and "sweep_horizons" in p.stdout and "cohort_scenario" in p.stdout


def test_progress_bar_says_compiling_until_the_first_step():
    import io

    from rich.console import Console
    from rich.progress import Progress as RichProgress

    with RichProgress(console=Console(file=io.StringIO())) as bar:
        p = cli_module._RichProgress(bar)
        p.start(None, "starting (compiling…)")
        p.start(5, "scenario1")
        assert [t.description for t in bar.tasks] == ["scenario1 (compiling…)"]  # placeholder gone
        p.advance()
        assert bar.tasks[-1].description == "scenario1" and bar.tasks[-1].completed == 1
        p.start(3, "")
        assert bar.tasks[-1].description == "compiling…"


@pytest.mark.skipif(os.name != "posix", reason="POSIX signals")
def test_a_child_whose_parent_is_gone_writes_nothing(tmp_path):
    """A `banach reproduce --jobs` child started after its parent died (BANACH_PARENT_PID is not
    its parent any more) ends as terminated, writing nothing; without prctl a thread watching
    the parent's pid sends the same SIGTERM."""
    env = dict(env_with_dummy(), BANACH_PARENT_PID=str(os.getpid() + 10**6))
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "banach",
            "run",
            NAME,
            "--out",
            str(tmp_path / "out"),
            "--set",
            "plot=false",
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 143 and p.stderr.splitlines() == ["banach: terminated"], p.stderr
    assert entries(tmp_path) == []
    code = (
        "import signal, sys, time\nfrom banach import cli\n"
        "signal.signal(signal.SIGTERM, lambda *a: (print('terminated'), sys.exit(0)))\n"
        "cli._watch_parent(-1, 0.01)\ntime.sleep(30)\nprint('still running')\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.stdout.split() == ["terminated"], p.stderr
