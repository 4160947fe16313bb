"""Matplotlib figures for tables and the site, rendered off-screen to PNG bytes."""
from __future__ import annotations

__all__ = ["new_figure", "figure_png"]


def new_figure(width: float, height: float):
    """A figure and axes on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(figsize=(width, height), dpi=100)


def figure_png(fig, ax, ylabel: str, title: str, title_size: int = 10) -> bytes:
    """Label, lay out, encode and close ``fig``."""
    import io

    import matplotlib.pyplot as plt

    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=title_size)
    ax.legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()
