"""Every Python code block of README.md runs, and the pendulum example really tracks."""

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
    x, nominal = np.asarray(namespace["x"]), np.asarray(namespace["nominal"])
    err = np.abs(x[1:, 0] - nominal[:, 0, 0])
    assert np.all(np.isfinite(x))
    assert err[len(err) // 2:].max() < 1e-3  # the adaptive loop tracks the nominal
