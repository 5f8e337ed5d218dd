"""Shared figure helpers (matplotlib, headless ``Agg``). The core never plots; figures take results."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402

#: the thesis's curve names and a fixed colour per role
COLORS = {"nominal": "0.35", "optimised": "tab:blue", "realised": "tab:red",
          "desired": "tab:green", "deformed": "tab:purple"}


def grid(rows: int, cols: int, title: str, size=(11.0, 7.5)):
    """A figure with a rows × cols axes grid and a suptitle."""
    fig, axes = plt.subplots(rows, cols, figsize=size, squeeze=False, constrained_layout=True)
    fig.suptitle(title)
    return fig, axes


def save(fig, path) -> None:
    """Write a PNG and close the figure."""
    fig.savefig(path, dpi=110)
    plt.close(fig)


def zoom_window(t, centre: float, width: float):
    """Boolean mask of samples of ``t`` inside [centre − width/2, centre + width/2]."""
    return (t >= centre - width / 2) & (t <= centre + width / 2)
