"""Matplotlib figures for tables and the site, rendered off-screen to PNG bytes."""
from __future__ import annotations

__all__ = ["new_figure", "figure_png"]


def new_figure(width: float, height: float, ncols: int = 1):
    """A figure and axes (an array of ``ncols`` side by side) on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(1, ncols, figsize=(width, height), dpi=100)


def figure_png(fig, ax, ylabel: str, title: str, title_size: int = 10) -> bytes:
    """Label, lay out, encode and close ``fig``; with several axes the first gets the label and
    the figure the title, the last the legend."""
    import io

    import matplotlib.pyplot as plt
    import numpy as np

    axes = np.atleast_1d(ax)
    axes[0].set_ylabel(ylabel)
    if len(axes) == 1:
        axes[0].set_title(title, fontsize=title_size)
    else:
        fig.suptitle(title, fontsize=title_size)
    axes[-1].legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()
