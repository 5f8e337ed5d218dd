"""`banach reproduce`, `DIR/report.html` and the Δt/2 check, over dummy experiments.

The dummies make a few numbers and one figure in milliseconds. They are registered in-process
with the built-in experiments left out (``BUILTIN = ()``), so ``reproduce`` runs exactly them.
Each test fails if an experiment is missing from the report, if a claim has neither a measured
value nor the "not evaluated" mark, or if a listed figure is not embedded.
"""

from __future__ import annotations

import base64
import contextlib
import html.parser
import json
import math
import os
import pathlib
import re
import sys
import time

import numpy as np
import pytest
from click.testing import CliRunner

from banach.experiments.base import BadInput, Experiment, ExperimentResult, Param, RunResult, claim
from banach.cli import QUICK_XLA_FLAGS
from test_cli import sigint_when_started

ROOT = pathlib.Path(__file__).resolve().parents[1]
HERE = pathlib.Path(__file__).resolve().parent
SLEEP_MARKER = "BANACH_TEST_TINY_SLEEP_MARKER"


class Tiny(Experiment):
    """x(t) = a·sin(t) on a grid of ``steps`` points of ``dt``; Riemann-sum metric ``energy``."""

    thesis_section = "9.9"
    thesis_figures = ("9.1",)
    summary = "a tiny dummy experiment"
    quick_note = "half the points"
    key_metrics = ("energy", "peak_fast")
    dt_steps = ("steps",)
    decisions = ("float64 at import",)
    interrupt = False  # set by a test: run raises KeyboardInterrupt
    figure = True

    def __init__(self, name: str, amplitude: float = 1.0) -> None:
        self.name = name
        self.params = (
            Param("dt", 0.01, "s", "time step", low=0, low_inclusive=False),
            Param("steps", 100, "steps", "number of steps", low=2, high=100_000),
            Param("a", amplitude, "m", "amplitude"),
        )

    def run(self, params, quick, progress):
        if self.interrupt:
            raise KeyboardInterrupt
        marker = os.environ.get(SLEEP_MARKER)
        if marker:  # the subprocess Ctrl-C test: say we started, then wait for the signal
            pathlib.Path(marker).write_text("started")
            time.sleep(60)
        progress.start(2, self.name)
        n = params["steps"] // 2 if quick else params["steps"]
        t = np.arange(n + 1) * params["dt"]
        runs = {}
        for run, scale in (("slow", 1.0), ("fast", 3.0)):
            x = params["a"] * np.sin(scale * t)
            runs[run] = RunResult(
                metrics={
                    "energy": float(np.sum(x[1:] ** 2) * params["dt"]),
                    "peak": float(np.max(np.abs(x))),
                }
            )
            progress.advance()
        return ExperimentResult(runs=runs, extra={"t": t})

    def figures(self, result, params, outdir):
        if not self.figure:
            return []
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(2, 1.5), dpi=40)
        ax.plot(result.extra["t"], np.sin(result.extra["t"]))
        ax.set(xlabel="t [s]", ylabel="x [m]")
        fig.savefig(outdir / "x.png")
        plt.close(fig)
        return [{"file": "x.png", "thesis_figure": "9.1", "caption": "x(t)"}]

    def claims(self, result, params):
        e = result.runs["slow"].metrics["energy"]
        return [
            claim("energy-positive", "energy > 0", "§9.9", "positive", e, ">", 0.0),
            claim("energy-huge", "energy > 1e9", "§9.9", "huge", e, ">", 1e9),
            claim("nan", "a NaN measurement", "§9.9", "n/a", math.nan, "<", 1.0),
        ]


EXPERIMENT = Tiny("tiny-sub")  # `BANACH_EXTRA_EXPERIMENTS=test_reproduce` (the subprocess test)


@pytest.fixture
def dummies(monkeypatch):
    from banach import experiments

    monkeypatch.setattr(experiments, "BUILTIN", ())
    exps = [Tiny("tiny-a"), Tiny("tiny-b", amplitude=2.0)]
    for e in exps:
        experiments.register(e)
    yield {e.name: e for e in exps}
    for e in exps:
        experiments.unregister(e.name)


def invoke(*args):
    from banach.cli import cli

    return CliRunner().invoke(cli, list(args), catch_exceptions=False)


class _Report(html.parser.HTMLParser):
    """What a checker needs from report.html: sections, claim rows, images, missing figures."""

    def __init__(self) -> None:
        super().__init__()
        self.sections, self.claims, self.images, self.missing_figs = {}, [], {}, []
        self.scripts, self.links, self._row, self._section = 0, [], None, None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "section":
            self.sections[a["data-experiment"]] = a
            self._section = a["data-experiment"]
        if tag == "tr" and "data-claim" in a:
            self._row = {
                "exp": a["data-experiment"],
                "id": a["data-claim"],
                "holds": a["data-holds"],
                "measured": None,
                "marked": False,
                "text": "",
            }
            self.claims.append(self._row)
        if tag == "td" and self._row is not None:
            cls = a.get("class", "")
            self._row["measured"] = self._row["measured"] or ("measured" in cls.split())
            self._row["marked"] = self._row["marked"] or ("not-evaluated" in cls.split())
        if tag == "img":
            self.images.setdefault((self._section, a.get("data-file")), []).append(a["src"])
        if tag == "p" and "data-missing-file" in a:
            self.missing_figs.append((self._section, a["data-missing-file"]))
        if tag == "script":
            self.scripts += 1
        if tag in ("link", "a") and a.get("href"):
            self.links.append(a["href"])

    def handle_endtag(self, tag):
        if tag == "tr":
            self._row = None
        if tag == "section":
            self._section = None


def parse_report(path: pathlib.Path) -> _Report:
    p = _Report()
    p.feed(path.read_text(encoding="utf-8"))
    return p


def check_report(out: pathlib.Path, names) -> _Report:
    """The issue's test: every experiment present, every claim measured or marked, every figure
    in."""
    rep = parse_report(out / "report.html")
    for name in names:
        assert name in rep.sections, f"experiment {name} is missing from the report"
        s = json.loads((out / name / "summary.json").read_text())
        rows = [r for r in rep.claims if r["exp"] == name]
        # each claim appears twice: in the overview table and in the experiment's section
        for c in s["claims"]:
            mine = [r for r in rows if r["id"] == c["id"]]
            assert len(mine) == 2, (name, c["id"])
            for r in mine:
                assert r["holds"] == json.dumps(c["holds"])
                if c["measured"] is None:
                    assert r["marked"] and not r["measured"], f"{name}/{c['id']}: not marked"
                else:
                    assert r["measured"] and not r["marked"], f"{name}/{c['id']}: no measured value"
        for f in s["figures"]:
            srcs = rep.images.get((name, f["file"]))
            assert srcs, f"figure {name}/{f['file']} is missing from the report"
            data = (out / name / f["file"]).read_bytes()
            assert any(
                src == "data:image/png;base64," + base64.b64encode(data).decode() for src in srcs
            )
    assert rep.scripts == 0
    assert not [h for h in rep.links if re.match(r"(https?:)?//", h)], (
        "the report links the network"
    )
    return rep


# ------------------------------------------------------------------------------ reproduce
def test_reproduce_every_experiment_and_report(dummies, tmp_path):
    out = tmp_path / "res"
    r = invoke("reproduce", "--out", str(out))
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in out.iterdir()) == ["report.html", "tiny-a", "tiny-b"]
    for name in dummies:
        s = json.loads((out / name / "summary.json").read_text())
        assert s["experiment"] == name and s["quick"] is False and s["dt_check"] is None
    rep = check_report(out, dummies)
    # 2 experiments x 3 claims: 1 holds, 1 does not, 1 not evaluated each
    text = (out / "report.html").read_text()
    assert "<b>6 claims</b>" in text
    total = re.search(r'data-overview-total="true">(.*?)</tr>', text).group(1)
    assert re.findall(r">(\d+)<", total)[:4] == ["2", "2", "2", "6"]
    assert "report.html: 6 claims — thesis: 2/6 reproduce (2 not evaluated)" in r.output
    # the decisions link points at docs/decisions.md with the GitHub anchor of the heading
    href = os.path.relpath(ROOT / "docs" / "decisions.md", out).replace(os.sep, "/")
    assert f"{href}#float64-at-import" in rep.links


def test_reproduce_only_and_report_marks_the_rest(dummies, tmp_path):
    out = tmp_path / "res"
    r = invoke("reproduce", "--out", str(out), "--only", "tiny-b", "--quick")
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in out.iterdir()) == ["report.html", "tiny-b"]
    assert json.loads((out / "tiny-b" / "summary.json").read_text())["quick"] is True
    rep = check_report(out, ["tiny-b"])
    assert rep.sections["tiny-a"].get("data-missing") == "true"  # listed, marked as not run
    assert "1 experiment(s) without results" in r.output
    # comma-separated --only
    r = invoke("reproduce", "--out", str(out), "--only", "tiny-a,tiny-b", "--force")
    assert r.exit_code == 0, r.output
    check_report(out, dummies)


@pytest.mark.parametrize(
    "args, words",
    [
        (["--only", "nope"], ["--only nope", "unknown experiment", "tiny-a"]),
        (["--only", ","], ["--only", "expected experiment names"]),
    ],
)
def test_reproduce_bad_only(dummies, tmp_path, args, words):
    out = tmp_path / "res"
    r = invoke("reproduce", "--out", str(out), *args)
    assert r.exit_code == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("banach: error: ")
    assert all(w in lines[0] for w in words), lines[0]
    assert not out.exists()


def test_reproduce_unwritable_out(dummies, tmp_path):
    if os.geteuid() == 0:  # root writes anywhere: use a path below a file instead
        blocker = tmp_path / "file"
        blocker.write_text("x")
        out = blocker / "res"
        words = "is not a directory"
    else:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        out = ro / "res"
        words = "is not writable"
    r = invoke("reproduce", "--out", str(out))
    assert r.exit_code == 2
    assert r.stderr.count("\n") == 1 and f"--out {out}" in r.stderr and words in r.stderr
    f = tmp_path / "plain"
    f.write_text("x")
    r = invoke("reproduce", "--out", str(f))
    assert r.exit_code == 2 and "exists and is not a directory" in r.stderr


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs Linux's /proc")
@pytest.mark.parametrize("command", ["run", "reproduce"])
def test_an_out_where_nothing_can_be_created_is_refused_before_running(dummies, command):
    # /proc passes os.access's permission check (root passes every one) but takes no new
    # directory: the output directory is tried, not trusted, before anything runs
    args = ["run", "tiny-a"] if command == "run" else ["reproduce"]
    r = invoke(*args, "--out", "/proc/banach-results")
    assert r.exit_code == 2, r.stderr
    assert r.stderr.count("\n") == 1 and "/proc/banach-results" in r.stderr
    assert "cannot create it in /proc" in r.stderr


def test_reproduce_different_parameters_need_force_checked_before_running(dummies, tmp_path):
    out = tmp_path / "res"
    assert invoke("reproduce", "--out", str(out)).exit_code == 0
    before_a = (out / "tiny-a" / "summary.json").read_bytes()
    # tiny-b's stored run has other parameters (as if run with --set); nothing may run
    s = json.loads((out / "tiny-b" / "summary.json").read_text())
    s["parameters_hash"] = "0" * 64
    (out / "tiny-b" / "summary.json").write_text(json.dumps(s))
    r = invoke("reproduce", "--out", str(out))
    assert r.exit_code == 2
    assert "tiny-b" in r.stderr and "different parameters" in r.stderr and "--force" in r.stderr
    assert r.stderr.count("\n") == 1
    assert (out / "tiny-a" / "summary.json").read_bytes() == before_a  # tiny-a was not rerun
    r = invoke("reproduce", "--out", str(out), "--force")
    assert r.exit_code == 0
    assert json.loads((out / "tiny-b" / "summary.json").read_text())["parameters_hash"] != "0" * 64


def test_interrupted_reproduce_leaves_previous_results(dummies, tmp_path):
    out = tmp_path / "res"
    assert invoke("reproduce", "--out", str(out)).exit_code == 0
    snap = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    dummies["tiny-a"].figure = False  # a changed tiny-a would be written ...
    dummies["tiny-b"].interrupt = True  # ... but Ctrl-C comes in tiny-b
    try:
        r = invoke("reproduce", "--out", str(out), "--force")
    finally:
        dummies["tiny-a"].figure, dummies["tiny-b"].interrupt = True, False
    assert r.exit_code == 130 and "interrupted" in r.stderr
    now = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    # tiny-b and its part of the report are untouched; tiny-a (complete) was replaced and the
    # report rewritten to match; no temporary files are left
    assert {k: v for k, v in now.items() if k.parts[0] == "tiny-b"} == {
        k: v for k, v in snap.items() if k.parts[0] == "tiny-b"
    }
    assert not (out / "tiny-a" / "x.png").exists()
    assert not [p for p in out.rglob(".*")]
    rep = check_report(out, dummies)
    assert ("tiny-b", "x.png") in rep.images  # tiny-b's figure is still in the report


def test_a_lost_sigterm_still_writes_nothing(dummies, tmp_path, monkeypatch):
    """SIGTERM's exception can be dropped (raised inside a ``__del__``, the interpreter prints
    "Exception ignored" and goes on): the run still ends as terminated before it writes."""
    import banach.cli as cli

    out = tmp_path / "res"
    assert invoke("reproduce", "--out", str(out), "--only", "tiny-b").exit_code == 0
    snap = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    monkeypatch.setattr(cli, "_signals_received", [])
    run = dummies["tiny-b"].run

    def swallowed_sigterm(params, quick, progress):
        with contextlib.suppress(KeyboardInterrupt):  # what "Exception ignored" amounts to
            cli._on_signal(15, None)
        return run(params, quick, progress)

    monkeypatch.setattr(dummies["tiny-b"], "run", swallowed_sigterm)
    r = invoke("reproduce", "--out", str(out), "--only", "tiny-b", "--force", "--jobs", "1")
    assert r.exit_code == 143 and r.stderr.strip() == "banach: terminated"
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == snap


@pytest.mark.skipif(os.name != "posix", reason="POSIX signals")
def test_subprocess_ctrl_c_during_reproduce(tmp_path, monkeypatch):
    """A real SIGINT in the middle of `banach reproduce`: exit 130, DIR exactly as before."""
    from banach import experiments

    out = tmp_path / "res"
    monkeypatch.setattr(experiments, "BUILTIN", ())
    experiments.register(EXPERIMENT)  # the previous results, made in-process
    try:
        assert invoke("reproduce", "--out", str(out)).exit_code == 0
    finally:
        experiments.unregister(EXPERIMENT.name)
    env = dict(
        os.environ,
        PYTHONPATH=os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]),
        BANACH_EXTRA_EXPERIMENTS="test_reproduce",
        JAX_PLATFORMS="cpu",
    )
    cmd = [
        sys.executable,
        "-m",
        "banach",
        "reproduce",
        "--out",
        str(out),
        "--only",
        "tiny-sub",
        "--force",
    ]
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    marker = tmp_path / "started"
    returncode, stderr = sigint_when_started(
        cmd, marker, cwd=tmp_path, env=dict(env, **{SLEEP_MARKER: str(marker)})
    )
    assert returncode == 130, stderr
    assert stderr.splitlines() == ["banach: interrupted"]
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before
    assert sorted(q.name for q in out.iterdir()) == ["report.html", "tiny-sub"]


def test_report_marks_a_missing_figure(dummies, tmp_path):
    from banach.report import write_report

    out = tmp_path / "res"
    assert invoke("reproduce", "--out", str(out)).exit_code == 0
    (out / "tiny-a" / "x.png").unlink()
    write_report(out, dummies)
    rep = parse_report(out / "report.html")
    assert rep.missing_figs == [("tiny-a", "x.png")]
    with pytest.raises(AssertionError, match="figure tiny-a/x.png is missing"):
        check_report(out, dummies)


def test_report_command_rewrites(dummies, tmp_path):
    out = tmp_path / "res"
    assert invoke("reproduce", "--out", str(out)).exit_code == 0
    (out / "report.html").unlink()
    r = invoke("report", str(out))
    assert r.exit_code == 0 and "6 claims" in r.output
    check_report(out, dummies)
    r = invoke("report", str(tmp_path / "none"))
    assert r.exit_code == 2 and "not a directory" in r.stderr


@pytest.mark.parametrize(
    "change, where",
    [
        ({"claims": 5}, "claims: 5 is not of type 'array'"),
        ({"claims": [1]}, "claims[0]: 1 is not of type 'object'"),
        ({"runs": "x"}, "runs: 'x' is not of type 'object'"),
        ({"figures": 7}, "figures: 7 is not of type 'array'"),
        ({"parameters_hash": None}, "parameters_hash: None is not of type 'string'"),
    ],
)
def test_report_on_a_structurally_wrong_summary(dummies, tmp_path, change, where):
    """`banach report` checks each summary.json against its JSON Schema: exit 2, one line naming
    the file and what is wrong, no traceback, the report left as it was."""
    out = tmp_path / "res"
    assert invoke("reproduce", "--out", str(out)).exit_code == 0
    path = out / "tiny-b" / "summary.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), **change}))
    before = (out / "report.html").read_bytes()
    r = invoke("report", str(out))
    assert r.exit_code == 2, r.output
    assert r.stderr.splitlines() == [
        f"banach: error: {path}: does not follow its schema (summary.schema.json): {where}"
    ]
    assert (out / "report.html").read_bytes() == before


def test_written_summaries_follow_the_schema(dummies, tmp_path):
    from banach.results import summary_problem

    out = tmp_path / "res"
    assert invoke("reproduce", "--out", str(out), "--dt-check").exit_code == 0
    for name in dummies:
        assert summary_problem(json.loads((out / name / "summary.json").read_text())) is None


def test_report_of_banach_run_outputs(dummies, tmp_path):
    """`banach report DIR` on a `banach run --out DIR`: that experiment; on a folder of `banach
    run` outputs under other names: those (not every registered experiment "without results")."""
    one = tmp_path / "one"
    assert invoke("run", "tiny-a", "--out", str(one)).exit_code == 0
    r = invoke("report", str(one))
    assert r.exit_code == 0, r.output
    assert (
        r.stdout.strip()
        == f"{one / 'report.html'}: 3 claims — thesis: 1/3 reproduce (1 not evaluated)"
    )
    rep = parse_report(one / "report.html")
    assert list(rep.sections) == ["tiny-a"] and ("tiny-a", "x.png") in rep.images
    many = tmp_path / "many"
    for sub, name in (("first", "tiny-a"), ("second", "tiny-b")):
        assert invoke("run", name, "--out", str(many / sub)).exit_code == 0
    r = invoke("report", str(many))
    assert r.exit_code == 0 and "6 claims" in r.stdout and "without results" not in r.stdout, (
        r.output
    )
    assert sorted(parse_report(many / "report.html").sections) == ["first", "second"]
    (tmp_path / "empty").mkdir()
    r = invoke("report", str(tmp_path / "empty"))
    assert r.exit_code == 2 and "no results in it" in r.stderr and len(r.stderr.splitlines()) == 1
    assert not (tmp_path / "empty" / "report.html").exists()


def test_report_messages_name_dir_not_out(dummies, tmp_path):
    out = tmp_path / "res"
    assert invoke("reproduce", "--out", str(out)).exit_code == 0
    (out / "report.html").unlink()
    (out / "report.html").mkdir()
    r = invoke("report", str(out))
    assert r.stderr.splitlines() == [
        f"banach: error: DIR {out}: report.html exists and is not a file"
    ]
    r = invoke("report", str(tmp_path / "none"))
    assert r.exit_code == 2 and r.stderr.startswith(
        f"banach: error: DIR {tmp_path / 'none'}: not a directory"
    )


# ------------------------------------------------------------------------------ Δt/2 check
def test_default_halve_dt(dummies):
    e = dummies["tiny-a"]
    half = e.halve_dt(e.resolve({"steps": 40}))
    assert half == {"dt": 0.005, "steps": 80, "a": 1.0}
    assert e.step_size(half) == 0.005


def test_dt_check_run_block(dummies, tmp_path):
    out = tmp_path / "one"
    r = invoke("run", "tiny-a", "--out", str(out), "--dt-check")
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    chk = s["dt_check"]
    assert chk["dt"] == 0.005 and chk["dt_base"] == 0.01 and chk["threshold"] == 0.05
    assert chk["changed"] == {"dt": [0.01, 0.005], "steps": [100, 200]}
    # energy is a Riemann sum over the same duration: it barely changes (measured by hand:
    # slow 0.2727 -> 0.2715, fast 0.4948 -> 0.4933 over t in [0, 1])
    assert 0 < chk["max_rel_change"]["energy"] < 0.01
    assert chk["values"]["energy"]["run"] in ("slow", "fast")
    # peak_fast = metric "peak" of run "fast" (the <metric>_<run> form)
    assert chk["values"]["peak_fast"]["run"] == "fast"
    assert chk["flagged"] == []
    assert "dt/2 check: every key metric within 5 %" in r.output
    rep = parse_report_after_report(tmp_path, out)
    assert rep is not None


def parse_report_after_report(tmp_path, one):
    """A single `banach run` directory inside a reproduce DIR shows its dt-check in the report."""
    from banach.report import write_report

    text = write_report(one.parent).read_text()
    assert 'data-dt-metric="energy"' in text and "Δt/2 reliability check" in text
    return text


def test_dt_check_flags_a_step_dependent_metric(dummies):
    from banach.results import dt_check_block

    e = dummies["tiny-a"]
    p = e.resolve({})
    half = e.halve_dt(p)
    runs = {
        "slow": RunResult(metrics={"energy": 1.0, "peak": 2.0}),
        "fast": RunResult(metrics={"energy": 1.0, "peak": 0.0}),
    }
    half_runs = {
        "slow": RunResult(metrics={"energy": 1.2, "peak": 2.0}),
        "fast": RunResult(metrics={"energy": 1.01, "peak": 1.0}),
    }
    chk = dt_check_block(e, p, half, runs, half_runs)
    assert chk["max_rel_change"]["energy"] == pytest.approx(0.2)
    assert chk["values"]["energy"] == {"run": "slow", "dt": 1.0, "dt_half": 1.2}
    # peak_fast is 0 at dt and 1 at dt/2: not comparable, flagged with a note
    assert (
        chk["max_rel_change"]["peak_fast"] is None and "not comparable" in chk["notes"]["peak_fast"]
    )
    assert chk["flagged"] == ["energy", "peak_fast"]
    # a metric non-finite in both (a run diverging either way) is skipped; in one only: flagged
    runs["slow"].metrics["energy"] = math.nan
    half_runs["slow"].metrics["energy"] = math.nan
    assert dt_check_block(e, p, half, runs, half_runs)["max_rel_change"]["energy"] == pytest.approx(
        0.01
    )
    half_runs["fast"].metrics["energy"] = math.inf
    assert "energy" in dt_check_block(e, p, half, runs, half_runs)["flagged"]


def test_dt_check_leaves_diverged_runs_out(dummies):
    """A run that diverged at dt or at dt/2 is not compared (its metrics measure the blow-up):
    the largest change comes from the other runs, `left_out` names it and where it diverged."""
    from banach.results import dt_check_block

    e = dummies["tiny-a"]
    p = e.resolve({})
    half = e.halve_dt(p)
    runs = {
        "slow": RunResult(metrics={"energy": 1.0, "peak": 2.0}),
        "fast": RunResult(status="diverged", metrics={"energy": 1e30, "peak": 1.0}),
    }
    half_runs = {
        "slow": RunResult(metrics={"energy": 1.01, "peak": 2.0}),
        "fast": RunResult(metrics={"energy": 3.0, "peak": 1.0}),
    }
    chk = dt_check_block(e, p, half, runs, half_runs)
    assert chk["max_rel_change"]["energy"] == pytest.approx(0.01)
    assert chk["values"]["energy"]["run"] == "slow"
    assert chk["left_out"] == {"fast": "diverged at dt"}
    # peak_fast names the diverged run only: it cannot be compared, and says why
    assert chk["max_rel_change"]["peak_fast"] is None and "peak_fast" in chk["flagged"]
    assert chk["notes"]["peak_fast"] == "only runs that diverged have this metric (left out)"
    runs["fast"].status, half_runs["fast"].status = "ok", "diverged"
    assert dt_check_block(e, p, half, runs, half_runs)["left_out"] == {"fast": "diverged at dt/2"}
    runs["fast"].status = "diverged"
    assert dt_check_block(e, p, half, runs, half_runs)["left_out"] == {
        "fast": "diverged at dt and at dt/2"
    }


def test_dt_check_without_time_step_is_bad_input(dummies, tmp_path):
    e = dummies["tiny-a"]
    e.dt_param = None
    try:
        with pytest.raises(BadInput, match="has no Δt/2 check"):
            e.halve_dt(e.defaults())
        r = invoke("run", "tiny-a", "--out", str(tmp_path / "x"), "--dt-check")
        assert r.exit_code == 2 and not (tmp_path / "x").exists()
    finally:
        del e.dt_param


def test_reproduce_dt_check_column(dummies, tmp_path):
    out = tmp_path / "res"
    r = invoke("reproduce", "--out", str(out), "--dt-check", "--quick")
    assert r.exit_code == 0, r.output
    text = (out / "report.html").read_text()
    assert text.count("Δt/2 reliability check") == 2
    assert "within 5 %" in re.search(r'data-overview="tiny-a">(.*?)</tr>', text).group(1)


def test_run_help_lists_the_new_options(dummies):
    r = invoke("run", "--help")
    assert r.exit_code == 0
    for option in ("--dt-check", "--cohort N", "--seed S"):
        assert option in r.output


def test_cohort_options(dummies, tmp_path):
    r = invoke("run", "tiny-a", "--out", str(tmp_path / "x"), "--cohort", "10", "--seed", "1")
    assert r.exit_code == 2
    assert r.stderr.strip() == (
        "banach: error: experiment tiny-a has no cohort (--cohort 10: only "
        "for experiments with a 'cohort' parameter, e.g. t1dm-rhc)"
    )
    assert not (tmp_path / "x").exists()


def test_cohort_options_set_the_parameters(monkeypatch, tmp_path):
    from banach import experiments

    class WithCohort(Tiny):
        def __init__(self):
            super().__init__("tiny-cohort")
            self.params = self.params + (
                Param("cohort", 0, "", "patients", low=0, high=10_000),
                Param("seed", 0, "", "seed", low=0),
            )

        def run(self, params, quick, progress):
            result = super().run(params, quick, progress)
            result.cohort = {
                "n": params["cohort"],
                "seed": params["seed"],
                "metrics": {"tir": {"median": 0.9, "p5": 0.7, "p95": 0.99, "worst": 0.5}},
            }
            return result

    monkeypatch.setattr(experiments, "BUILTIN", ())
    experiments.register(WithCohort())
    try:
        out = tmp_path / "c"
        r = invoke("run", "tiny-cohort", "--out", str(out), "--cohort", "12", "--seed", "7")
        assert r.exit_code == 0, r.output
        s = json.loads((out / "summary.json").read_text())
        assert s["parameters"]["cohort"] == 12 and s["parameters"]["seed"] == 7
        assert s["cohort"]["n"] == 12
        from banach.report import write_report

        text = write_report(tmp_path, experiments.registry()).read_text()
        section = re.search(r'<section id="exp-c".*?</section>', text, flags=re.S).group(0)
        assert "<h3>Cohort</h3><p>12 virtual patients, seed 7.</p>" in section
        assert "<td><code>tir</code></td>" in section
        r = invoke("run", "tiny-cohort", "--out", str(out), "--cohort", "-1", "--force")
        assert r.exit_code == 2 and "parameter cohort=" in r.stderr
    finally:
        experiments.unregister("tiny-cohort")


# ------------------------------------------------------------------------------ the built-ins
@pytest.mark.parametrize(
    "heading, anchor",
    [
        ("float64 at import", "float64-at-import"),
        ("Horizon lengths: G = N + 2", "horizon-lengths-g--n--2"),
        (
            "The initial iterate of a horizon: the controls given, positions shot, λ = 0 "
            '(`init="shoot"`)',
            "the-initial-iterate-of-a-horizon-the-controls-given-positions-shot-λ--0-initshoot",
        ),
        ("§3.7: tamed tracking term only", "37-tamed-tracking-term-only"),
        ("Jᵀ step by a Hessian-vector product", "jᵀ-step-by-a-hessian-vector-product"),
        (
            "ik-8axis: A from suggest_A at q_ini, φ_atanh",
            "ik-8axis-a-from-suggest_a-at-q_ini-φ_atanh",
        ),
    ],
)
def test_github_anchor(heading, anchor):
    from banach.report import github_anchor

    assert github_anchor(heading) == anchor


def test_duplicate_headings_get_numbered_anchors(tmp_path):
    from banach.report import decision_headings

    doc = tmp_path / "d.md"
    doc.write_text("# A\n## Notes\n```\n# not a heading\n```\n### Notes!\n")
    assert decision_headings(doc) == {"A": "a", "Notes": "notes", "Notes!": "notes-1"}


def test_builtin_decisions_exist_in_docs():
    """Every heading an experiment links in the report is a heading of docs/decisions.md."""
    from banach.experiments import registry
    from banach.report import decision_headings

    headings = decision_headings(ROOT / "docs" / "decisions.md")
    for name, exp in registry().items():
        for h in exp.decisions:
            assert h in headings, f"{name}: decisions heading {h!r} is not in docs/decisions.md"


def test_builtin_halve_dt_follows_spec():
    """The Δt/2 check (thesis §1.3): the same horizon duration, the same iteration counts and A; the
    s step halves."""
    from banach.experiments import registry

    exps = registry()
    checks = {
        "lti-rhc": {"dt": 5e-4, "horizon": 40, "sweep_horizons": "20,40,80,160", "cost_scale": 0.5},
        "vdp-fpi-rhc": {"dt": 5e-4, "horizon": 16, "cost_scale": 0.5},
        "vdp-sigma-rhc": {"dt": 5e-4, "horizon": 20, "horizon_long": 44, "cost_scale": 0.5},
        "ik-8axis": {"s_step": 5e-4, "n_first": 20},
        "ik-2dof-jacobian-free": {"points": 20001, "dq_max": 4e-3},
    }
    for name, expect in checks.items():
        if name not in exps:
            continue
        exp = exps[name]
        p = exp.defaults()
        half = exp.halve_dt(p)
        changed = {k: half[k] for k in half if half[k] != p[k]}
        assert changed == pytest.approx(expect), name
        assert exp.step_size(half) == pytest.approx(exp.step_size(p) / 2), name


def test_every_experiment_has_a_dt_check():
    """Thesis §1.3's reliability check: every experiment also runs at Δt/2 on request (`halve_dt`,
    or `dt_param`)."""
    from banach.experiments import registry

    missing = []
    for name, exp in registry().items():
        try:
            half = exp.halve_dt(exp.defaults())
        except BadInput:
            missing.append(name)
            continue
        assert half != exp.defaults(), f"{name}: halve_dt changed nothing"
    unexpected = [n for n in missing if n not in DT_CHECK_PENDING]
    assert not unexpected, f"no Δt/2 check (define halve_dt or dt_param): {', '.join(unexpected)}"
    if missing:  # known and owned elsewhere: reported, not failed (remove the entry when done)
        pytest.xfail(
            "no Δt/2 check yet: " + "; ".join(f"{n} ({DT_CHECK_PENDING[n]})" for n in missing)
        )


DT_CHECK_PENDING: dict[str, str] = {
    # not pending but not applicable: its step is the Dexcom CGM's fixed 3-min sample and the
    # plant is simglucose's ODE under its own error-controlled solver (halve_dt says so)
    "t1dm-simglucose": "not applicable: the CGM's 3-min sample, simglucose's own ODE solver",
    # not applicable either: single-pose IK solves, no time or path step (halve_dt says so)
    "ik-map": "not applicable: single-pose IK solves, no time or path step",
    # as t1dm-simglucose: the CGM's fixed 3-min sample, simglucose's own solver (halve_dt says so)
    "t1dm-map": "not applicable: the CGM's 3-min sample, simglucose's own ODE solver",
}


# ------------------------------------------------------------------------------ every run diverged
class _NaNMetrics(dict):
    """A diverged run's metrics: every metric NaN (as a run that diverged at once has them)."""

    def __missing__(self, key):
        return math.nan

    def get(self, key, default=None):
        return math.nan


def _nan(*shape):
    return np.full(shape, math.nan)


#: what a claims function reads from ``result.extra`` besides the runs, as an all-diverged run
#: leaves it (NaN data); experiments not listed read only the runs
_DIVERGED_EXTRA = {
    "lti-rhc": lambda p: {"sweep": [int(n) for n in p["sweep_horizons"].split(",")]},
    "ik-8axis": lambda p: {
        "raw": {n: {"q": _nan(5, 8)} for n in ("identity", "pose-half", "block-q7q8")}
    },
    "ik-compare": lambda p: {
        "paths": {
            "panda": {"model_err": _nan(5), "sigma_min_q_a": math.nan, "sigma_min_q_b": math.nan}
        },
        "sweep": [1.0, 5.0, 20.0],
    },
}


def _diverged() -> RunResult:
    return RunResult(
        status="diverged", diverged_at={"horizon": 0, "step": 0}, metrics=_NaNMetrics()
    )


def _claims_with_every_run_diverged(exp):
    """``exp.claims`` on a result whose every run diverged with NaN metrics: the runs its
    ``plans``/``plan`` or its module's ``RUNS`` name; a run the claims ask for that is not there
    yet is added (the KeyError names it) and the claims are called again."""
    params = exp.defaults()
    plans = getattr(exp, "plans", None) or getattr(exp, "plan", None)
    names = (
        plans(params)
        if plans is not None
        else getattr(sys.modules[type(exp).__module__], "RUNS", ())
    )
    runs = {n: _diverged() for n in names}
    extra = _DIVERGED_EXTRA.get(exp.name, lambda p: {})(params)
    for _ in range(1000):
        result = ExperimentResult(runs=dict(runs), extra=extra)
        try:
            return exp.claims(result, params), runs
        except KeyError as e:
            name = e.args[0]
            if not isinstance(name, str) or name in runs:
                raise
            runs[name] = _diverged()
    raise AssertionError(f"{exp.name}: the claims kept asking for more runs")


def test_every_experiment_claims_survive_every_run_diverging():
    """Every built-in experiment's claims, with every run diverged and every metric NaN: no
    exception, no warning, claims of the contract (``holds`` null where ``measured`` is)."""
    import warnings

    from banach.experiments import registry
    from banach.results import _claims

    for name, exp in registry().items():
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            claims, runs = _claims_with_every_run_diverged(exp)
        assert runs, f"{name}: the claims read no run"
        checked = _claims(claims, name)  # what write_experiment checks: ids, holds, strict JSON
        assert checked, f"{name}: no claims"
        for c in checked:
            assert c["measured"] is not None or c["holds"] is None, (name, c["id"])


def test_t1dm_metrics_of_a_run_without_a_valid_step_have_every_key():
    """A T1DM run that diverges at once (no valid step) has the metrics of one that did not, NaN:
    its claims read them (it was `KeyError: 'min_G'`, exit 3)."""
    from types import SimpleNamespace

    from banach.control.t1dm import insulin_bounds
    from banach.experiments import t1dm_rhc

    exp = t1dm_rhc.EXPERIMENT
    p = exp.defaults()
    plant, bounds = exp.patient(p, 1), insulin_bounds(p["s1_u_bias"])
    n = 4
    reports = {
        "status": np.array([3]),
        "iterations": np.array([7]),
        "constraint_residual": np.array([0.0]),
    }
    ok = SimpleNamespace(
        valid=np.ones(n, bool),
        x=np.full((n, 7), 100.0),
        t=np.arange(n, dtype=float),
        u=np.ones((n, 1)),
        reports=reports,
        compile_s=0.0,
        run_s=0.0,
    )
    dead = SimpleNamespace(**{**vars(ok), "valid": np.zeros(n, bool), "x": _nan(n, 7)})
    good, bad = (t1dm_rhc.clinical_metrics(r, plant, bounds, p) for r in (ok, dead))
    assert set(bad) == set(good)
    assert (
        math.isnan(bad["min_G"]) and math.isnan(bad["time_in_range_pct"]) and good["min_G"] == 100.0
    )


# ------------------------------------------------------------------------------ --jobs
def _extra_modules(tmp_path, monkeypatch, **modules) -> None:
    """Experiment modules ``name -> source`` importable by `banach run` children
    (PYTHONPATH, BANACH_EXTRA_EXPERIMENTS); the built-ins are left out in this process."""
    from banach import experiments

    pkg = tmp_path / "mods"
    pkg.mkdir()
    for name, source in modules.items():
        (pkg / f"{name}.py").write_text(source)
    monkeypatch.setattr(experiments, "BUILTIN", ())
    monkeypatch.setenv(
        "PYTHONPATH", os.pathsep.join([str(pkg), str(HERE), os.environ.get("PYTHONPATH", "")])
    )
    monkeypatch.setenv("BANACH_EXTRA_EXPERIMENTS", ",".join(modules))
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    monkeypatch.syspath_prepend(str(pkg))


TINY_MODULE = "from test_reproduce import Tiny\nEXPERIMENT = Tiny({name!r}, amplitude={a})\n"
BROKEN_MODULE = """from test_reproduce import Tiny


class Broken(Tiny):
    def run(self, params, quick, progress):
        raise RuntimeError("broken on purpose")


EXPERIMENT = Broken("tiny-broken")
"""


def test_parallel_schedule_is_longest_first():
    from banach.cli import _longest_first

    class Timed(Tiny):
        def __init__(self, name, seconds):
            super().__init__(name)
            self.typical_seconds = seconds

    plans = [
        (Timed(n, t), None, None, n)
        for n, t in (("a", 5.0), ("b", None), ("c", 50.0), ("d", 5.0), ("e", 20.0))
    ]
    assert [p[3] for p in _longest_first(plans)] == ["b", "c", "e", "a", "d"]


def test_builtin_experiments_have_a_typical_time():
    from banach.experiments import BUILTIN, _builtin

    for module in BUILTIN:
        t = _builtin(module).typical_seconds
        assert t is not None and t > 0, module


@pytest.mark.parametrize("value", ["0", "-1", "two", "1.5"])
def test_reproduce_bad_jobs(dummies, tmp_path, value):
    r = invoke("reproduce", "--out", str(tmp_path / "res"), "--jobs", value)
    assert r.exit_code == 2
    assert (
        r.stderr.strip() == f"banach: error: --jobs {value}: expected a positive integer or 'auto'"
    )
    assert not (tmp_path / "res").exists()


def test_reproduce_jobs_runs_children_side_by_side(tmp_path, monkeypatch):
    """`--jobs 2`: two `banach run` children write the same directories as `--jobs 1` does."""
    _extra_modules(
        tmp_path,
        monkeypatch,
        tiny_one=TINY_MODULE.format(name="tiny-one", a=1.0),
        tiny_two=TINY_MODULE.format(name="tiny-two", a=2.0),
    )
    par, seq = tmp_path / "par", tmp_path / "seq"
    r = invoke("reproduce", "--out", str(par), "--quick", "--jobs", "2")
    assert r.exit_code == 0, r.output
    assert invoke("reproduce", "--out", str(seq), "--quick", "--jobs", "1").exit_code == 0
    for name in ("tiny-one", "tiny-two"):
        assert f"{par / name}: thesis: 1/3 reproduce" in r.stdout
        a, b = (json.loads((d / name / "summary.json").read_text()) for d in (par, seq))
        assert a["claims"] == b["claims"] and a["runs"] == b["runs"] and a["quick"] is True
        # a child compiles its quick run for compile speed; this process, whose JAX backend
        # existed before the command ran, is left as it was (tests/conftest.py)
        assert all(f in a["provenance"]["xla_flags"].split() for f in QUICK_XLA_FLAGS)
        assert b["provenance"]["xla_flags"] == os.environ.get("XLA_FLAGS", "")
    check_report(par, ["tiny-one", "tiny-two"])
    assert r.stdout.strip().splitlines()[-1].startswith(f"{par / 'report.html'}: 6 claims")
    assert not [p for p in par.rglob(".*")]


def test_reproduce_jobs_child_failure(tmp_path, monkeypatch):
    """A child that fails (exit 3): the other experiment is written, the failed one's previous
    results stay, reproduce exits with the child's status and its message."""
    _extra_modules(
        tmp_path,
        monkeypatch,
        tiny_one=TINY_MODULE.format(name="tiny-one", a=1.0),
        tiny_broken=BROKEN_MODULE,
    )
    out = tmp_path / "res"
    r = invoke("reproduce", "--out", str(out), "--jobs", "2")
    assert r.exit_code == 3
    assert "banach: internal error: RuntimeError: broken on purpose" in r.stderr
    assert (out / "tiny-one" / "summary.json").is_file()
    assert not (out / "tiny-broken").exists()
    assert "tiny-one" in parse_report(out / "report.html").sections
    assert not [p for p in out.rglob(".*")]


def _two_tiny_results(tmp_path, monkeypatch):
    """``res/`` with the results of tiny-one and tiny-two (importable by children), and its
    files."""
    _extra_modules(
        tmp_path,
        monkeypatch,
        tiny_one=TINY_MODULE.format(name="tiny-one", a=1.0),
        tiny_two=TINY_MODULE.format(name="tiny-two", a=2.0),
    )
    out = tmp_path / "res"
    assert invoke("reproduce", "--out", str(out), "--jobs", "1").exit_code == 0
    return out, {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}


@pytest.mark.skipif(os.name != "posix", reason="POSIX signals")
@pytest.mark.parametrize(
    "sig, code, word", [("SIGINT", 130, "interrupted"), ("SIGTERM", 143, "terminated")]
)
def test_signal_during_parallel_reproduce(tmp_path, monkeypatch, sig, code, word):
    """A real Ctrl-C (or SIGTERM) to `banach reproduce --jobs 2` while its children run: each
    child cleans up, the parent exits 130 (143) with one line, DIR exactly as before."""
    import signal
    import subprocess

    out, before = _two_tiny_results(tmp_path, monkeypatch)
    marker = tmp_path / "started"
    cmd = [
        sys.executable,
        "-m",
        "banach",
        "reproduce",
        "--out",
        str(out),
        "--force",
        "--jobs",
        "2",
        "--only",
        "tiny-one,tiny-two",
    ]  # the built-ins are visible to this process
    if sig == "SIGINT":
        returncode, stderr = sigint_when_started(
            cmd, marker, cwd=tmp_path, env=dict(os.environ, **{SLEEP_MARKER: str(marker)})
        )
    else:
        p = subprocess.Popen(
            cmd,
            cwd=tmp_path,
            env=dict(os.environ, **{SLEEP_MARKER: str(marker)}),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            deadline = time.monotonic() + 180
            while not marker.exists():
                assert p.poll() is None and time.monotonic() < deadline, p.communicate()
                time.sleep(0.02)
            p.send_signal(signal.SIGTERM)
            stderr = p.communicate(timeout=120)[1]
        finally:
            if p.poll() is None:
                p.kill()
        returncode = p.returncode
    assert returncode == code, stderr
    assert stderr.splitlines() == [f"banach: {word}"]
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before
    assert sorted(q.name for q in out.iterdir()) == ["report.html", "tiny-one", "tiny-two"]
    assert not _processes_mentioning(str(out)), "a `banach run` child outlived reproduce"


def _children(pid: int) -> list[int]:
    """The live (not zombie) processes whose parent is ``pid`` (Linux /proc)."""
    out = []
    for stat in pathlib.Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError, ValueError, IndexError):
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if fields[0] != "Z" and int(fields[1]) == pid:
                out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    with contextlib.suppress(OSError, IndexError):
        return pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux /proc")
def test_children_die_with_a_killed_reproduce(tmp_path, monkeypatch):
    """`kill -9` of `banach reproduce --jobs 2`: its `banach run` children end too (they do not
    finish and replace DIR/<name> behind a stale report.html); DIR stays as it was."""
    import signal
    import subprocess

    out, before = _two_tiny_results(tmp_path, monkeypatch)
    marker = tmp_path / "started"
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "banach",
            "reproduce",
            "--out",
            str(out),
            "--force",
            "--jobs",
            "2",
            "--only",
            "tiny-one,tiny-two",
        ],
        cwd=tmp_path,
        env=dict(os.environ, **{SLEEP_MARKER: str(marker)}),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 180
        while not marker.exists() or len(_children(p.pid)) < 2:
            assert p.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        children = _children(p.pid)
        p.send_signal(signal.SIGKILL)
        p.wait()
        deadline = time.monotonic() + 60
        while any(_alive(c) for c in children):
            assert time.monotonic() < deadline, "a `banach run` child outlived its killed parent"
            time.sleep(0.05)
    finally:
        if p.poll() is None:
            p.kill()
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before
    assert sorted(q.name for q in out.iterdir()) == ["report.html", "tiny-one", "tiny-two"]


def _processes_mentioning(text: str) -> list[str]:
    """Command lines of the live processes that contain ``text`` (Linux /proc; [] elsewhere)."""
    found = []
    for cmdline in pathlib.Path("/proc").glob("[0-9]*/cmdline"):
        try:
            args = cmdline.read_bytes().split(b"\0")
        except OSError:
            continue
        if any(text.encode() in a for a in args):
            found.append(b" ".join(args).decode(errors="replace"))
    return found


def test_metrics_of_a_blown_up_or_empty_run_warn_nothing():
    """The RMS of a run that blew up is inf and that of no step NaN, without a NumPy warning
    (a run that exits 0 leaves stderr empty)."""
    import warnings

    from banach.experiments import common, lti_rhc

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for rms in (lti_rhc._rms, common._rms):
            assert rms(np.array([1e200, 1.0])) == math.inf
            assert math.isnan(rms(np.array([])))


def test_claims_are_counted_by_kind():
    from banach.experiments import claim
    from banach.report import _verdict, tally

    claims = [
        claim("a", "", "", "", 2.0, ">", 1.0),
        claim("b", "", "", "", 0.0, ">", 1.0),
        claim("c", "", "", "", float("nan"), ">", 1.0, kind="measured"),
        claim("d", "", "", "", 2.0, ">", 1.0, kind="check"),
    ]
    assert [c["kind"] for c in claims] == ["thesis", "thesis", "measured", "check"]
    assert (
        tally(claims)
        == "thesis: 1/2 reproduce; measured: 0/1 reproduce (1 not evaluated); checks: 1/1 hold"
    )
    assert tally([{"holds": True}]) == "thesis: 1/1 reproduce"  # a summary from before kinds
    assert tally([]) == "no claims"
    assert ">reproduces<" in _verdict(True) and ">does not reproduce<" in _verdict(
        False, "measured"
    )
    assert ">holds<" in _verdict(True, "check") and ">fails<" in _verdict(False, "check")
    with pytest.raises(ValueError, match="kind='claim'"):
        claim("e", "", "", "", 1.0, ">", 0.0, kind="claim")
