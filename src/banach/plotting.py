"""Shared figure helpers (matplotlib, headless ``Agg``). The core never plots; figures take
results."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402

#: the thesis's curve names and a fixed colour per role
COLORS = {
    "nominal": "0.35",
    "optimised": "tab:blue",
    "realised": "tab:red",
    "desired": "tab:green",
    "deformed": "tab:purple",
}

#: Fixed margins in inches: left (y tick labels and label), right, bottom (x tick labels and
#: label), top (the suptitle and an axes title), and the gaps between axes. A constrained layout
#: measured every text of a figure twice before drawing it, half of a figure's cost
#: (docs/decisions.md, "Figures with fixed margins"); tests check that no text is cut or overlaps.
MARGINS = {"left": 1.1, "right": 0.25, "bottom": 0.7, "top": 0.72, "wspace": 1.15, "hspace": 0.85}
#: extra room right of each column for a twin y axis (``grid(..., twin=True)``)
TWIN_ROOM = 0.75


def grid(rows: int, cols: int, title: str, size=(11.0, 7.5), twin: bool = False, margins=None):
    """A figure with a rows × cols axes grid and a suptitle, laid out by :data:`MARGINS`
    (``twin``: room for a second y axis on the right of every column, ``Axes.twinx``;
    ``margins``: entries of :data:`MARGINS` to replace, in inches)."""
    width, height = size
    m = MARGINS | (margins or {})
    right = m["right"] + (TWIN_ROOM if twin else 0.0)
    wgap = m["wspace"] + (TWIN_ROOM if twin else 0.0)
    ax_w = (width - m["left"] - right - (cols - 1) * wgap) / cols
    ax_h = (height - m["bottom"] - m["top"] - (rows - 1) * m["hspace"]) / rows
    fig, axes = plt.subplots(
        rows,
        cols,
        figsize=size,
        squeeze=False,
        gridspec_kw={
            "left": m["left"] / width,
            "right": 1 - right / width,
            "bottom": m["bottom"] / height,
            "top": 1 - m["top"] / height,
            "wspace": wgap / ax_w,
            "hspace": m["hspace"] / ax_h,
        },
    )
    fig.suptitle(title)
    return fig, axes


def save(fig, path) -> None:
    """Write a PNG and close the figure."""
    fig.savefig(path, dpi=110)
    plt.close(fig)


def zoom_window(t, centre: float, width: float):
    """Boolean mask of samples of ``t`` inside [centre − width/2, centre + width/2]."""
    return (t >= centre - width / 2) & (t <= centre + width / 2)
