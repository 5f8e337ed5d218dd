"""report.html in a real browser: headless Chromium loads it without console messages and shows
every figure listed in the summaries with a non-zero size.

The report of a quick `banach reproduce` over two dummy experiments (tests/test_reproduce.py;
real matplotlib PNGs, milliseconds to make) is copied with a small script appended that, on
``load``, writes each image's experiment, file and natural size into the page; Chromium's
``--dump-dom`` prints the page after ``--virtual-time-budget`` (so the script has run) and
``--enable-logging=stderr`` prints every console message. A ``console.error`` probe in that
script proves the console is really captured, so the "no console errors" check cannot pass
vacuously. Skipped when no Chromium is installed (``.ci/run`` installs Debian's ``chromium``).
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import pytest

from test_reproduce import dummies, invoke  # noqa: F401  (the fixture is used by name)

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
PROBE = "banach-console-probe"
SCRIPT = f"""<script>
console.error("{PROBE}");
window.addEventListener("load", function () {{
  var out = Array.prototype.map.call(document.images, function (img) {{
    var s = img.closest("section");
    return {{experiment: s ? s.dataset.experiment : null, file: img.dataset.file,
             width: img.naturalWidth, height: img.naturalHeight, complete: img.complete}};
  }});
  var pre = document.createElement("pre");
  pre.id = "banach-check";
  pre.textContent = JSON.stringify(out);
  document.body.appendChild(pre);
}});
</script>"""


def _browser() -> str | None:
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    return None


def _render(browser: str, page, profile) -> tuple[list[dict], list[str]]:
    """(the images as the page saw them, the console lines) for ``page`` in headless Chromium."""
    proc = subprocess.run(
        [
            browser,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            "--no-default-browser-check",
            f"--user-data-dir={profile}",
            "--enable-logging=stderr",
            "--v=0",
            "--virtual-time-budget=10000",
            "--dump-dom",
            page.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=90,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    m = re.search(r'<pre id="banach-check">(.*?)</pre>', proc.stdout, flags=re.S)
    assert m, "the check script did not run (no banach-check element in the DOM)"
    import html

    images = json.loads(html.unescape(m.group(1)))
    console = [line for line in proc.stderr.splitlines() if ":CONSOLE" in line]
    return images, console


@pytest.mark.skipif(
    _browser() is None, reason="no Chromium found (install Debian's chromium; .ci/run does)"
)
def test_report_in_headless_chromium(dummies, tmp_path):  # noqa: F811
    out = tmp_path / "res"
    r = invoke("reproduce", "--out", str(out), "--quick")
    assert r.exit_code == 0, r.output
    page = tmp_path / "check.html"
    text = (out / "report.html").read_text(encoding="utf-8")
    assert text.count("</body>") == 1
    page.write_text(text.replace("</body>", SCRIPT + "</body>"), encoding="utf-8")

    images, console = _render(_browser(), page, tmp_path / "profile")
    assert any(PROBE in line for line in console), "console messages are not captured"
    errors = [line for line in console if PROBE not in line]
    assert not errors, errors

    expected = set()
    for name in dummies:
        summary = json.loads((out / name / "summary.json").read_text())
        expected |= {(name, f["file"]) for f in summary["figures"]}
    assert expected, "the dummies list no figures"
    seen = {(i["experiment"], i["file"]): i for i in images}
    for key in sorted(expected):
        assert key in seen, f"figure {key} is not in the page"
        img = seen[key]
        assert img["complete"] and img["width"] > 0 and img["height"] > 0, img
