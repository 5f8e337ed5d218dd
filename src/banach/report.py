"""``DIR/report.html``: every experiment of a ``banach reproduce`` output directory in one page.

One self-contained HTML file — figures embedded as ``data:`` URIs, the style inline, no script,
nothing fetched from the network — built from the ``DIR/<experiment>/summary.json`` files
(``docs/output.md``) and the figures beside them:

- at the top, the summary: per experiment its claims that hold / do not hold / could not be
  evaluated, diverged runs and the Δt/2 check, then every claim of every experiment in one table;
- per experiment: thesis section and figures, what ``--quick`` shortened, the claims table
  (statement, what the thesis says, measured, criterion, holds), the figures, the Δt/2 check, the
  cohort block, the runs, the parameters, timings and provenance, and links to the entries of
  ``docs/decisions.md`` it depends on (:attr:`Experiment.decisions`, or the headings that name
  it).

Plain string building with :func:`html.escape` (no template engine: one page, no loops a
template would make clearer). Machine-readable hooks for tests and checkers: each experiment's
``<section id="exp-NAME" data-experiment="NAME">``, each claim row ``data-claim="ID"`` with a
``data-holds`` of ``true``/``false``/``null``, each figure ``<img data-file="FILE">``.
"""

from __future__ import annotations

import base64
import contextlib
import html
import json
import math
import os
import pathlib
import re
import tempfile
import unicodedata
from collections.abc import Mapping
from typing import Any

from .experiments.base import Experiment
from .experiments.base import BadInput
from .results import SCHEMA, SUMMARY, disk_full_named, summary_problem

__all__ = [
    "REPORT",
    "Entry",
    "collect",
    "count_claims",
    "render",
    "write_report",
    "github_anchor",
    "decision_headings",
    "decisions_path",
]

REPORT = "report.html"
"""The report's file name inside the output directory."""


# ------------------------------------------------------------------------------------- inputs
class Entry:
    """One experiment of the report: its name, the experiment (None if not registered here),
    its summary (None if ``DIR/<name>`` holds no readable run) and its directory."""

    def __init__(
        self,
        name: str,
        experiment: Experiment | None,
        summary: dict | None,
        directory: pathlib.Path,
        problem: str = "",
    ) -> None:
        self.name, self.experiment, self.summary = name, experiment, summary
        self.directory, self.problem = directory, problem


def _load(path: pathlib.Path, strict: bool = False) -> tuple[dict | None, str]:
    """``(summary, "")`` of ``path/summary.json``, else ``(None, why)``: not run, unreadable, or
    not following the summary's JSON Schema (:func:`banach.results.summary_problem`). With
    ``strict`` a file that is there but broken raises :class:`BadInput` instead."""
    try:
        with open(path / SUMMARY, encoding="utf-8") as f:
            data = json.load(f)
    except FileNotFoundError:
        return None, "not run: no results in this directory"
    except (OSError, ValueError) as e:
        problem = f"unreadable {SUMMARY}: {e}"
    else:
        why = summary_problem(data)
        if why is None:
            return data, ""
        problem = f"{SUMMARY} does not follow its schema ({SCHEMA}): {why}"
    if strict:
        raise BadInput(f"{path / SUMMARY}: {problem.removeprefix(SUMMARY + ' ')}")
    return None, problem


def collect(
    outdir: os.PathLike | str,
    experiments: Mapping[str, Experiment] | None = None,
    *,
    strict: bool = False,
) -> list[Entry]:
    """The report's entries.

    ``DIR`` itself holding a ``summary.json`` (a `banach run --out DIR`): that one experiment.
    Otherwise every experiment of ``experiments`` (registry order, present or not), then any
    other ``DIR/<name>/summary.json`` (its experiment looked up by the summary's name) — the
    registered ones only when at least one of them has a directory in ``DIR``, so a folder of
    `banach run` outputs under other names lists just those. ``strict``: see :func:`_load`.
    """
    out = pathlib.Path(outdir)
    experiments = dict(experiments or {})

    def entry(name: str, directory: pathlib.Path, exp: Experiment | None = None) -> Entry:
        summary, problem = _load(directory, strict)
        if exp is None and summary is not None:
            exp = experiments.get(str(summary.get("experiment")))
        return Entry(name, exp, summary, directory, problem)

    if (out / SUMMARY).is_file():
        only = entry(out.name, out)
        if only.summary is not None:
            only.name = str(only.summary["experiment"])
        return [only]
    registered = [entry(name, out / name, exp) for name, exp in experiments.items()]
    others = []
    if out.is_dir():
        for sub in sorted(p for p in out.iterdir() if p.is_dir() and not p.name.startswith(".")):
            if sub.name not in experiments and (sub / SUMMARY).is_file():
                other = entry(sub.name, sub)
                if other.summary is not None:
                    others.append(other)
    if others and not any(e.directory.is_dir() for e in registered):
        return others
    return registered + others


#: per claim kind: its label in tallies, the verb of a claim that holds, and the verdicts
#: (holds, does not hold); a summary written before kinds existed counts as "thesis"
KIND_WORDS = {
    "thesis": ("thesis", "reproduce", "reproduces", "does not reproduce"),
    "measured": ("measured", "reproduce", "reproduces", "does not reproduce"),
    "check": ("checks", "hold", "holds", "fails"),
}


def claim_kind(c: dict) -> str:
    """The claim's kind (``"thesis"`` when absent or unknown)."""
    k = c.get("kind")
    return k if k in KIND_WORDS else "thesis"


def tally(claims: list[dict]) -> str:
    """The claims counted by kind: ``"thesis: 5/6 reproduce (1 not evaluated); checks: 1/1
    hold"``."""
    parts = []
    for kind, (label, verb, _, _) in KIND_WORDS.items():
        mine = [c for c in claims if claim_kind(c) == kind]
        if not mine:
            continue
        text = f"{label}: {sum(c.get('holds') is True for c in mine)}/{len(mine)} {verb}"
        unknown = sum(c.get("holds") is None for c in mine)
        parts.append(text + (f" ({unknown} not evaluated)" if unknown else ""))
    return "; ".join(parts) or "no claims"


def count_claims(entries: list[Entry]) -> dict[str, int]:
    """Claims over every entry: ``total``, ``holds``, ``fails``, ``unknown``; ``missing``
    entries."""
    c = {"total": 0, "holds": 0, "fails": 0, "unknown": 0, "missing": 0}
    for e in entries:
        if e.summary is None:
            c["missing"] += 1
            continue
        for cl in e.summary.get("claims", []):
            c["total"] += 1
            c[
                "holds"
                if cl.get("holds") is True
                else "fails"
                if cl.get("holds") is False
                else "unknown"
            ] += 1
    return c


# ------------------------------------------------------------------------------------- decisions
def decisions_path() -> pathlib.Path | None:
    """``docs/decisions.md`` of banach's source checkout, or None.

    The checkout banach is imported from (an editable install), else the one in the current
    directory (``make run`` installs a wheel into ``.venv`` and runs from the checkout's root);
    a ``docs/decisions.md`` that is not banach's (its first line is not "# Design decisions")
    does not count.
    """
    for root in (pathlib.Path(__file__).resolve().parents[2], pathlib.Path.cwd()):
        path = root / "docs" / "decisions.md"
        if path.is_file():
            with open(path, encoding="utf-8") as f:
                if f.readline().strip() == "# Design decisions":
                    return path.resolve()
    return None


def github_anchor(heading: str) -> str:
    """The anchor GitHub gives a Markdown heading: lower case; every character that is not a
    letter, mark, number, connector (``_``), space or ``-`` dropped; spaces -> ``-``.

    >>> github_anchor("Horizon lengths: G = N + 2")
    'horizon-lengths-g--n--2'
    """
    text = heading.strip().lower()
    kept = (
        c
        for c in text
        if c in " -" or unicodedata.category(c)[0] in "LMN" or unicodedata.category(c) == "Pc"
    )
    return "".join(kept).replace(" ", "-")


def decision_headings(path: pathlib.Path | None = None) -> dict[str, str]:
    """``{heading text: anchor}`` of every heading of ``docs/decisions.md`` (duplicates get -1,
    -2)."""
    path = path or decisions_path()
    if path is None:
        return {}
    out: dict[str, str] = {}
    seen: dict[str, int] = {}
    in_code = False
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("```"):
            in_code = not in_code
        m = None if in_code else re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m:
            text = m.group(1)
            anchor = github_anchor(text)
            n = seen.get(anchor, 0)
            seen[anchor] = n + 1
            out.setdefault(text, anchor if n == 0 else f"{anchor}-{n}")
    return out


def _decisions_for(entry: Entry, headings: dict[str, str]) -> list[str]:
    declared = list(getattr(entry.experiment, "decisions", ()) or ())
    if declared:
        return declared
    return [h for h in headings if entry.name in h]


# ------------------------------------------------------------------------------------- formatting
def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _num(x: Any) -> str:
    if x is None:
        return "—"
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, int):
        return str(x)
    if isinstance(x, float):
        if not math.isfinite(x):
            return str(x)
        return f"{x:.4g}"
    return str(x)


def _value(x: Any) -> str:
    if isinstance(x, (dict, list)):
        return _e(json.dumps(x, ensure_ascii=False))
    return _e(_num(x))


def _verdict(holds: Any, kind: str = "thesis") -> str:
    """The verdict of a claim of ``kind``: reproduces / does not reproduce (thesis, measured) or
    holds / fails (checks) — words and colours that say whether the thesis's statement came
    out, not whether the outcome is good."""
    _, _, yes, no = KIND_WORDS.get(kind, KIND_WORDS["thesis"])
    if holds is True:
        return f'<span class="v holds">{yes}</span>'
    if holds is False:
        return f'<span class="v fails">{no}</span>'
    return '<span class="v unknown">could not be evaluated</span>'


def _slug(name: str) -> str:
    return "exp-" + re.sub(r"[^A-Za-z0-9_-]", "-", name)


_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0 auto;max-width:1200px;
padding:1rem 2rem;color:#1b1b1b;line-height:1.4}
h1{font-size:1.6rem;margin-bottom:.2rem} h2{margin-top:2.5rem;border-bottom:2px solid #ccc}
h3{margin-top:1.5rem;font-size:1.1rem}
table{border-collapse:collapse;margin:.5rem 0;font-size:.9rem} th,td{border:1px solid #ccc;
padding:.25rem .5rem;vertical-align:top;text-align:left} th{background:#f2f2f2}
td.n{text-align:right;font-variant-numeric:tabular-nums;white-space:nowrap}
.v{font-weight:600;white-space:nowrap} .holds{color:#1a4f8b} .fails{color:#9a5300}
.unknown{color:#8a5a00} .flag{color:#b00020;font-weight:600} .muted{color:#666;font-size:.85rem}
figure{margin:1rem 0;max-width:100%} figure img{max-width:100%;height:auto;border:1px solid #ddd}
figcaption{font-size:.85rem;color:#333} .missing{color:#b00020;font-weight:600}
details{margin:.5rem 0} summary{cursor:pointer;font-weight:600}
dl.kv{display:grid;grid-template-columns:max-content auto;gap:.1rem 1rem;font-size:.85rem}
dl.kv dt{font-weight:600} dl.kv dd{margin:0}
"""


# ------------------------------------------------------------------------------------- sections
def _figure(entry: Entry, fig: dict) -> str:
    file = str(fig.get("file", ""))
    path = entry.directory / file
    thesis = fig.get("thesis_figure")
    label = f"thesis Fig {thesis}" if thesis else "beyond the thesis"
    caption = (
        f"<figcaption><b>{_e(file)}</b> ({_e(label)}): {_e(fig.get('caption', ''))}</figcaption>"
    )
    try:
        data = path.read_bytes()
    except OSError:
        return (
            f'<figure><p class="missing" data-missing-file="{_e(file)}">figure {_e(file)} '
            f"is listed in {SUMMARY} but missing from "
            f"{_e(entry.directory.name)}/</p>{caption}</figure>"
        )
    mime = (
        "image/png"
        if data[:8] == b"\x89PNG\r\n\x1a\n"
        else "image/svg+xml"
        if file.endswith(".svg")
        else "application/octet-stream"
    )
    uri = f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"
    return (
        f'<figure><img src="{uri}" alt="{_e(fig.get("caption", file))}" data-file="{_e(file)}"'
        f' loading="eager">{caption}</figure>'
    )


def _claims_table(entry: Entry, claims: list[dict]) -> str:
    head = (
        "<tr><th>claim</th><th>statement</th><th>thesis says</th><th>measured</th>"
        "<th>criterion</th><th>kind</th><th>verdict</th></tr>"
    )
    return f'<table class="claims">{head}{"".join(_claim_rows(entry, claims, False))}</table>'


def _claim_rows(entry: Entry, claims: list[dict], overview: bool) -> list[str]:
    """One row per claim; the overview's rows name the experiment and leave out the thesis's
    words."""
    rows = []
    for c in claims:
        cid = str(c.get("id", ""))
        thesis = c.get("thesis") or {}
        crit = c.get("criterion") or {}
        measured = c.get("measured")
        note = str(c.get("note") or "")
        if measured is None:
            cell = (
                '<td class="n not-evaluated">not evaluated'
                + (f'<br><span class="muted">{_e(note)}</span>' if note else "")
                + "</td>"
            )
        else:
            cell = f'<td class="n measured">{_e(_num(measured))}</td>'
        note_html = (
            f'<br><span class="muted">{_e(note)}</span>' if note and measured is not None else ""
        )
        holds = c.get("holds")
        rows.append(
            f'<tr data-claim="{_e(cid)}" data-experiment="{_e(entry.name)}" '
            f'data-holds="{"true" if holds is True else "false" if holds is False else "null"}" '
            f'data-kind="{claim_kind(c)}">'
            + (f'<td><a href="#{_slug(entry.name)}">{_e(entry.name)}</a></td>' if overview else "")
            + f"<td><code>{_e(cid)}</code></td>"
            + (
                f"<td>{_e(c.get('statement', ''))}</td>"
                if overview
                else f"<td>{_e(c.get('statement', ''))}{note_html}</td>"
                f"<td><i>{_e(thesis.get('ref', ''))}</i>: “{_e(thesis.get('says', ''))}”</td>"
            )
            + f'{cell}<td class="n">{_e(crit.get("op", ""))} {_e(_num(crit.get("threshold")))}</td>'
            f"<td>{_e(claim_kind(c))}</td><td>{_verdict(holds, claim_kind(c))}</td></tr>"
        )
    return rows


def _dt_check(block: dict) -> str:
    thr = block.get("threshold", 0.05)
    flagged = set(block.get("flagged") or [])
    values = block.get("values") or {}
    notes = block.get("notes") or {}
    rows = []
    for key, rel in (block.get("max_rel_change") or {}).items():
        v = values.get(key) or {}
        flag = '<span class="flag">flagged</span>' if key in flagged else "within"
        rows.append(
            f'<tr data-dt-metric="{_e(key)}"><td><code>{_e(key)}</code></td>'
            f"<td>{_e(v.get('run', '—'))}</td>"
            f'<td class="n">{_e(_num(v.get("dt")))}</td>'
            f'<td class="n">{_e(_num(v.get("dt_half")))}</td>'
            f'<td class="n">{_e("—" if rel is None else f"{100 * rel:.3g} %")}</td><td>{flag}'
            + (f'<br><span class="muted">{_e(notes[key])}</span>' if key in notes else "")
            + "</td></tr>"
        )
    left_out = block.get("left_out") or {}
    gone = "; ".join(f"{run}: {why}" for run, why in left_out.items())
    changed = block.get("changed") or {}
    what = (
        "; ".join(f"{k}: {_num(a)} → {_num(b)}" for k, (a, b) in changed.items()) if changed else ""
    )
    return (
        f"<h3>Δt/2 reliability check (thesis §1.3)</h3><p>Step {_e(_num(block.get('dt_base')))} → "
        f"{_e(_num(block.get('dt')))}; a key metric is flagged above {_e(_num(100 * thr))} % "
        f"relative change (largest over the runs that have it).</p>"
        + (f'<p class="muted">Parameters changed: {_e(what)}</p>' if what else "")
        + (
            '<p class="muted" data-dt-left-out>Left out of the comparison (diverged): '
            f"{_e(gone)}</p>"
            if gone
            else ""
        )
        + "<table><tr><th>key metric</th><th>run</th><th>at Δt</th><th>at Δt/2</th>"
        "<th>largest relative change</th><th></th></tr>" + "".join(rows) + "</table>"
    )


def _cohort(block: dict) -> str:
    rows = []
    for name, stats in (block.get("metrics") or {}).items():
        stats = stats or {}
        rows.append(
            f"<tr><td><code>{_e(name)}</code></td>"
            + "".join(
                f'<td class="n">{_e(_num(stats.get(k)))}</td>'
                for k in ("median", "p5", "p95", "worst")
            )
            + "</tr>"
        )
    return (
        f"<h3>Cohort</h3><p>{_e(block.get('n'))} virtual patients, seed "
        f"{_e(block.get('seed'))}.</p>"
        "<table><tr><th>metric</th><th>median</th><th>p5</th><th>p95</th><th>worst</th></tr>"
        + "".join(rows)
        + "</table>"
    )


def _runs(summary: dict) -> str:
    rows = []
    for name, r in (summary.get("runs") or {}).items():
        at = r.get("diverged_at")
        status = _e(r.get("status"))
        if r.get("status") == "diverged":
            status = f'<span class="fails">diverged</span> at {_e(json.dumps(at))}'
        rows.append(
            f"<tr><td>{_e(name)}</td><td>{status}</td><td>{_e(r.get('file') or '—')}</td></tr>"
        )
    return (
        "<details><summary>Runs</summary><table><tr><th>run</th><th>status</th><th>data "
        "file</th></tr>" + "".join(rows) + "</table></details>"
    )


def _parameters(summary: dict) -> str:
    units = summary.get("parameter_units") or {}
    rows = "".join(
        f"<tr><td><code>{_e(k)}</code></td><td "
        f'class="n">{_value(v)}</td><td>{_e(units.get(k, ""))}</td></tr>'
        for k, v in (summary.get("parameters") or {}).items()
    )
    return (
        f'<details><summary>Parameters used</summary><p class="muted">parameters_hash '
        f"{_e(summary.get('parameters_hash', ''))}</p>"
        "<table><tr><th>key</th><th>value</th><th>unit</th></tr>"
        f"{rows}</table></details>"
    )


def _provenance(summary: dict) -> str:
    timing = summary.get("timing") or {}
    prov = summary.get("provenance") or {}
    items = [
        ("compile", f"{_num(timing.get('compile_s'))} s"),
        ("run", f"{_num(timing.get('run_s'))} s"),
    ]
    items += [(k, _num(v)) for k, v in prov.items()]
    return (
        '<h3>Timings and provenance</h3><dl class="kv">'
        + "".join(f"<dt>{_e(k)}</dt><dd>{_e(v)}</dd>" for k, v in items)
        + "</dl>"
    )


def _decisions(
    entry: Entry, outdir: pathlib.Path, headings: dict[str, str], path: pathlib.Path | None
) -> str:
    wanted = _decisions_for(entry, headings)
    if not wanted:
        return ""
    href = None
    if path is not None:
        href = os.path.relpath(path, outdir.resolve()).replace(os.sep, "/")
    items = []
    for h in wanted:
        anchor = headings.get(h)
        if href is not None and anchor is not None:
            items.append(
                f'<li><a href="{_e(href)}#{_e(anchor)}" '
                f'data-decision="{_e(anchor)}">{_e(h)}</a></li>'
            )
        else:
            items.append(
                f"<li>docs/decisions.md, “{_e(h)}”"
                + ("" if path is None else ' <span class="flag">(heading not found)</span>')
                + "</li>"
            )
    return "<h3>Design decisions it depends on</h3><ul>" + "".join(items) + "</ul>"


def _section(
    entry: Entry, outdir: pathlib.Path, headings: dict[str, str], path: pathlib.Path | None
) -> str:
    exp, s = entry.experiment, entry.summary
    title = f"<h2>{_e(entry.name)}</h2>"
    what = f"<p>{_e(exp.summary)}</p>" if exp is not None else ""
    if s is None:
        return (
            f'<section id="{_slug(entry.name)}" data-experiment="{_e(entry.name)}" '
            'data-missing="true">'
            f'{title}{what}<p class="missing">{_e(entry.problem)}</p></section>'
        )
    figs = ", ".join(s.get("thesis_figures") or []) or "—"
    quick = ""
    if s.get("quick"):
        note = exp.quick_note if exp is not None and exp.quick_note else "shorter simulated time"
        quick = (
            f'<p class="unknown">Quick run (--quick): {_e(note)}. '
            "The claims are those of the quick run.</p>"
        )
    parts = [
        f'<section id="{_slug(entry.name)}" data-experiment="{_e(entry.name)}">',
        title,
        what,
        f"<p>Thesis §{_e(s.get('thesis_section', ''))}, figures {_e(figs)}.</p>",
        quick,
        "<h3>Claims</h3>",
        _claims_table(entry, s.get("claims") or []) if s.get("claims") else "<p>no claims</p>",
        "<h3>Figures</h3>",
        "".join(_figure(entry, f) for f in s.get("figures") or []) or "<p>no figures</p>",
    ]
    if s.get("dt_check"):
        parts.append(_dt_check(s["dt_check"]))
    if s.get("cohort"):
        parts.append(_cohort(s["cohort"]))
    parts += [
        _runs(s),
        _parameters(s),
        _provenance(s),
        _decisions(entry, outdir, headings, path),
        "</section>",
    ]
    return "".join(parts)


def _overview(entries: list[Entry]) -> str:
    rows = []
    for e in entries:
        link = f'<a href="#{_slug(e.name)}">{_e(e.name)}</a>'
        if e.summary is None:
            rows.append(
                f'<tr data-overview="{_e(e.name)}"><td>{link}</td><td colspan="7" '
                f'class="missing">{_e(e.problem)}</td></tr>'
            )
            continue
        c = count_claims([e])
        runs = e.summary.get("runs") or {}
        div = sum(r.get("status") == "diverged" for r in runs.values())
        chk = e.summary.get("dt_check")
        if chk:
            dt = (
                ('<span class="flag">' + _e(", ".join(chk["flagged"])) + "</span>")
                if chk.get("flagged")
                else "within 5 %"
            )
        else:
            dt = "not run"
        rows.append(
            f'<tr data-overview="{_e(e.name)}"><td>{link}</td>'
            f"<td>§{_e(e.summary.get('thesis_section', ''))}</td>"
            f'<td class="n holds">{c["holds"]}</td><td class="n fails">{c["fails"]}</td>'
            f'<td class="n unknown">{c["unknown"]}</td><td class="n">{c["total"]}</td>'
            f"<td>{_e(tally(e.summary.get('claims') or []))}</td>"
            f'<td class="n">{div}/{len(runs)}</td>'
            f"<td>{dt}{' (quick)' if e.summary.get('quick') else ''}</td></tr>"
        )
    t = count_claims(entries)
    rows.append(
        '<tr data-overview-total="true"><th colspan="2">all experiments</th><th class="n '
        f'holds">{t["holds"]}</th>'
        f'<th class="n fails">{t["fails"]}</th><th class="n unknown">{t["unknown"]}</th>'
        f'<th class="n">{t["total"]}</th><th>{_e(_all_tally(entries))}</th><th></th><th></th></tr>'
    )
    return (
        '<table class="overview"><tr><th>experiment</th><th>thesis</th><th>reproduce / hold</th>'
        "<th>do not</th><th>could not be evaluated</th><th>claims</th><th>by kind</th><th>runs "
        "diverged</th>"
        "<th>Δt/2 check</th></tr>" + "".join(rows) + "</table>"
    )


def _all_tally(entries: list[Entry]) -> str:
    return tally([c for e in entries if e.summary for c in e.summary.get("claims") or []])


def render(entries: list[Entry], outdir: os.PathLike | str) -> str:
    """The report as one HTML string (see the module docstring)."""
    out = pathlib.Path(outdir)
    path = decisions_path()
    headings = decision_headings(path) if path is not None else {}
    t = count_claims(entries)
    started = sorted(
        str((e.summary.get("provenance") or {}).get("started", "")) for e in entries if e.summary
    )
    versions = sorted(
        {str((e.summary.get("provenance") or {}).get("banach", "")) for e in entries if e.summary}
    )
    rows = [
        r for e in entries if e.summary for r in _claim_rows(e, e.summary.get("claims") or [], True)
    ]
    all_claims = (
        (
            '<table class="claims overview-claims"><tr><th>experiment</th><th>claim</th>'
            "<th>statement</th><th>measured</th><th>criterion</th><th>kind</th><th>verdict</th></tr>"
            + "".join(rows)
            + "</table>"
        )
        if rows
        else ""
    )
    return "".join(
        [
            '<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">',
            '<meta name="viewport" content="width=device-width, initial-scale=1">',
            "<title>banach — reproduction report</title><style>",
            _CSS,
            "</style></head><body>",
            "<h1>banach — reproduction of the thesis experiments</h1>",
            (
                f'<p class="muted">banach {_e(", ".join(versions) or "?")}; runs started '
                f"{_e(started[0] if started else '?')} … {_e(started[-1] if started else '?')} "
                "(UTC). "
                "Each claim is computed by the experiment's own code; “holds” is never typed "
                "in.</p>"
            ),
            f"<p><b>{t['total']} claims</b> — {_e(_all_tally(entries))}"
            + (
                f'; <span class="missing">{t["missing"]} experiment(s) without results</span>'
                if t["missing"]
                else ""
            )
            + '. <span class="muted">thesis: statements of the thesis; measured: runs in the '
            "thesis's setting "
            "whose outcome the thesis reports; checks: properties of this "
            "implementation.</span></p>",
            _overview(entries),
            "<details open><summary>Every claim</summary>",
            all_claims or "<p>no claims</p>",
            "</details>",
            "".join(_section(e, out, headings, path) for e in entries),
            "</body></html>\n",
        ]
    )


def write_report(
    outdir: os.PathLike | str,
    experiments: Mapping[str, Experiment] | None = None,
    *,
    strict: bool = False,
) -> pathlib.Path:
    """Write ``DIR/report.html`` atomically (a temporary file beside it, then renamed); return it.
    ``strict``: a broken ``summary.json`` is :class:`BadInput` (:func:`collect`); no results at
    all too."""
    out = pathlib.Path(outdir)
    entries = collect(out, experiments, strict=strict)
    if strict and not any(e.summary is not None for e in entries):
        raise BadInput(
            f"{outdir}: no results in it (no {SUMMARY} in {outdir} or in its "
            "subdirectories; expected the --out of `banach reproduce` or `banach run`)"
        )
    text = render(entries, out)
    with disk_full_named(str(out / REPORT)):
        out.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{REPORT}.tmp-", dir=out)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            mask = os.umask(0o022)
            os.umask(mask)
            os.chmod(tmp, 0o666 & ~mask)
            os.replace(tmp, out / REPORT)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
    return out / REPORT
