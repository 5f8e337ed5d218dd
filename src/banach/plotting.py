"""Shared figure helpers (matplotlib). The core never plots; figures take results.

The module leaves matplotlib's backend to the user (a notebook shows :func:`plot_rhc`'s figure
inline); the command line writes its figures headless (it sets ``MPLBACKEND=Agg``), and
:func:`save` closes every figure it writes.
"""

from __future__ import annotations

import matplotlib.pyplot as plt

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


# ------------------------------------------------------------------------------------------------
# figures of results produced in Python
# ------------------------------------------------------------------------------------------------
def plot_rhc(
    result, title: str = "receding-horizon control", coordinate: int = 0, u_index: int = 0
):
    """The figure of one :class:`banach.control.RHCResult` (a library run): the tracked output
    with the nominal and the optimised trajectory, the realisation gap x_opt − x, and the exerted
    and optimised inputs, against time; steps after a divergence (``valid`` False) are left out.

    ``coordinate`` picks the state component shown (0: the first position), ``u_index`` the
    input. Returns the matplotlib ``Figure``; :func:`save` writes it (or ``fig.savefig``).
    """
    import numpy as np

    for name in ("t", "x", "x_opt", "y_ref", "u", "u_opt", "valid"):
        if not hasattr(result, name):
            raise TypeError(
                f"plot_rhc: result={type(result).__name__}: must be an RHCResult (no {name!r})"
            )
    n_x, n_u = np.shape(result.x)[1], np.shape(result.u)[1]
    for name, value, n in (("coordinate", coordinate, n_x), ("u_index", u_index, n_u)):
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < n:
            raise ValueError(f"plot_rhc: {name}={value!r}: must be an int in [0, {n})")
    ok = np.asarray(result.valid, dtype=bool)
    t = np.asarray(result.t)[ok]
    x, x_opt = np.asarray(result.x)[ok, coordinate], np.asarray(result.x_opt)[ok, coordinate]
    fig, axes = grid(3, 1, title, size=(9.0, 8.5))
    ax = axes[0, 0]
    if coordinate < np.shape(result.y_ref)[1]:
        ax.plot(
            t,
            np.asarray(result.y_ref)[ok, coordinate],
            color=COLORS["nominal"],
            ls="--",
            label="nominal",
        )
    ax.plot(t, x_opt, color=COLORS["optimised"], label="optimised x_opt")
    ax.plot(t, x, color=COLORS["realised"], label="realised x")
    ax.set_ylabel(f"x[{coordinate}]")
    ax.legend(loc="best", fontsize=8)
    axes[1, 0].plot(t, x_opt - x, color=COLORS["realised"])
    axes[1, 0].set_ylabel("x_opt − x")
    ax = axes[2, 0]
    ax.plot(t, np.asarray(result.u_opt)[ok, u_index], color=COLORS["optimised"], label="u_opt")
    ax.plot(t, np.asarray(result.u)[ok, u_index], color=COLORS["realised"], label="u exerted")
    ax.set_ylabel(f"u[{u_index}]")
    ax.set_xlabel("t")
    ax.legend(loc="best", fontsize=8)
    return fig
