"""Every Python code block of README.md runs, and the pendulum example really adapts."""

import pathlib
import re

import numpy as np

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_blocks_run():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, str(README), "exec"), namespace)
    ns = namespace
    nominal = np.asarray(ns["nominal"])

    def late_error(x):
        err = np.abs(np.asarray(x)[1:, 0] - nominal[:, 0, 0])
        return err[len(err) // 2 :].max()

    assert np.all(np.isfinite(ns["x"]))
    # the same law without the deformation (the non-adaptive loop) on the same model
    plain = ns["AdaptiveController"](ns["model"], ns["TrackingLaw"](5.0, order=2), None)
    x_plain, _ = ns["simulate_tracking"](plain, ns["exact"], np.zeros(2), ns["nominal"], ns["dt"])
    assert late_error(ns["x"]) < 0.1 * late_error(x_plain)  # measured: 1.1e-3 vs 2.2e-2 rad
