"""Progress bars for training loops."""
from __future__ import annotations

import sys
from typing import Iterable

__all__ = ["progress"]


def progress(iterable: Iterable, desc: str, total: int | None = None, enabled: bool | None = None):
    """A transient tqdm bar over ``iterable``; by default shown only on an interactive terminal
    (training stages take minutes), silent in logs, CI and worker processes."""
    from tqdm.auto import tqdm

    shown = sys.stderr.isatty() if enabled is None else enabled
    return tqdm(iterable, desc=desc, total=total, leave=False, disable=not shown)
