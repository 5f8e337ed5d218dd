"""Every code block of the user guide (docs/guide/*.md) runs, or is checked where it cannot.

- ```python blocks run, in order, in one namespace per page, from the repository root (so the
  robot page finds tests/data/panda); the blocks assert what they claim.
- ```sh blocks run in bash (the venv's ``banach`` first on PATH, in a temporary directory),
  except those marked ``<!-- not run: reason -->`` on the line before (they install software
  or run whole experiments, minutes each): those are syntax-checked by ``bash -n``, and each of
  their ``banach`` command lines is parsed by the real click command (subcommand, options,
  experiment name and ``--set`` keys must exist) and each ``make`` target must be in the Makefile.
- Any other kind of fenced block fails the test: nothing in the guide escapes these checks.
"""

from __future__ import annotations

import os
import pathlib
import re
import shlex
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
GUIDE = ROOT / "docs" / "guide"
PAGES = sorted(GUIDE.glob("*.md"))
BLOCK = re.compile(
    r"(?:^<!--\s*(not run[^>]*?)\s*-->\n)?^```([A-Za-z0-9_-]*)\n(.*?)^```\s*$", re.M | re.S
)


def blocks(page: pathlib.Path) -> list[tuple[str, str, str | None]]:
    """(language, code, not-run note or None) of every fenced block of ``page``."""
    return [
        (m.group(2), m.group(3), m.group(1))
        for m in BLOCK.finditer(page.read_text(encoding="utf-8"))
    ]


def test_guide_exists_and_every_block_is_checked():
    names = {p.name for p in PAGES}
    assert {
        "README.md",
        "installation.md",
        "cli.md",
        "own-plant.md",
        "own-robot.md",
        "methods.md",
        "report.md",
    } <= names
    fences = sum(p.read_text(encoding="utf-8").count("\n```") for p in PAGES)
    found = [b for p in PAGES for b in blocks(p)]
    assert 2 * len(found) == fences, "a fenced block was not recognised"
    for lang, _, _ in found:
        assert lang in ("python", "sh"), f"a ```{lang} block would not be checked"
    for lang, _, note in found:
        assert note is None or lang == "sh", "only shell blocks may be marked 'not run'"


@pytest.mark.parametrize(
    "page", [p for p in PAGES if any(b[0] == "python" for b in blocks(p))], ids=lambda p: p.name
)
def test_python_blocks_run(page, monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    namespace: dict = {"__name__": f"guide_{page.stem.replace('-', '_')}"}
    for i, (lang, code, _) in enumerate(blocks(page)):
        if lang == "python":
            exec(
                compile(code, f"{page.name} (block {i + 1})", "exec", dont_inherit=True), namespace
            )


def _env() -> dict:
    env = dict(os.environ)
    env["PATH"] = os.pathsep.join([os.path.dirname(sys.executable), env.get("PATH", "")])
    env.setdefault("JAX_PLATFORMS", "cpu")
    return env


def _known_experiments() -> set[str]:
    from banach.experiments import BUILTIN, registry

    return set(registry()) | {m.replace("_", "-") for m in BUILTIN}


def _check_banach_line(words: list[str], line: str) -> None:
    """Parse a ``banach`` command line with the real click commands (nothing runs)."""
    import click

    from banach.cli import cli
    from banach.experiments import get, registry

    if not words or words[0].startswith("-"):
        assert set(words) <= {"--version", "--help", "-h"}, f"{line!r}: unknown banach option"
        return
    name = words[0]
    assert name in cli.commands, f"{line!r}: no command banach {name}"
    try:
        sub = cli.commands[name].make_context(name, words[1:])
    except click.exceptions.Exit:
        return
    known = _known_experiments()
    if name == "run":
        exp_name = sub.params["name"]
        assert exp_name in known, f"{line!r}: no experiment {exp_name!r}"
        if exp_name in registry():
            exp = get(exp_name)
            for item in sub.params["sets"]:
                key = item.partition("=")[0]
                assert exp.param(key) is not None, f"{line!r}: {exp_name} has no parameter {key!r}"
    if name == "reproduce":
        for item in sub.params["only"]:
            for n in item.split(","):
                assert n in known, f"{line!r}: no experiment {n!r}"


def _check_not_run(code: str) -> None:
    subprocess.run(["bash", "-n"], input=code, text=True, check=True)
    targets = set(
        re.findall(r"^([A-Za-z][A-Za-z0-9_-]*):", (ROOT / "Makefile").read_text(), flags=re.M)
    )
    for raw in code.splitlines():
        line = re.sub(r"\s+#.*$", "", raw).strip()
        if not line or line.startswith("#"):
            continue
        words = shlex.split(line)
        extra = False
        while words and re.fullmatch(r"[A-Z_][A-Z0-9_]*=.*", words[0]):
            extra = extra or words[0].startswith("BANACH_EXTRA_EXPERIMENTS=")
            words.pop(0)
        if not words:  # an assignment only
            continue
        prog = os.path.basename(words[0])
        if prog == "make":
            for t in words[1:]:
                assert t in targets, f"{line!r}: no make target {t!r}"
        elif prog == "banach" and not extra:
            _check_banach_line(words[1:], line)


SH = [
    (p, i, code, note)
    for p in PAGES
    for i, (lang, code, note) in enumerate(blocks(p))
    if lang == "sh"
]


@pytest.mark.parametrize(
    "page, index, code, note", SH, ids=[f"{p.name}-{i + 1}" for p, i, _, _ in SH]
)
def test_shell_blocks(page, index, code, note, tmp_path):
    if note is not None:
        _check_not_run(code)
        return
    proc = subprocess.run(
        ["bash", "-euo", "pipefail", "-c", code],
        cwd=tmp_path,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, f"{page.name} block {index + 1}:\n{proc.stdout}\n{proc.stderr}"
