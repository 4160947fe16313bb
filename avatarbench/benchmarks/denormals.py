"""Flushing denormal floats to zero for the harness's CPU work.

The SDF losses and activations of the MetaAvatar family underflow to denormal floats:
SIREN's off-surface term exp(-100 |f|) for |f| > 0.87 and IGR's softplus (beta 100) far
below zero, and every product their gradients feed through the network's backward pass. x86
CPUs handle denormals in microcode, 10-100x slower than normal floats. Measured on the smoke
suite's MLP ablation (2 cores), its meta-learning took 132 s with them and 56 s flushed.
Flushing changes values below 1.2e-38 (float32) to zero, far below anything a loss resolves.

The flag belongs to a thread, and a thread inherits it when it is created: it must be set
before torch's intra-op thread pool starts, that is, before the process's first parallel
torch operation. `run_suite` (so `avatarbench run`) sets it before it generates data, each
worker process before its first cell, and the test suite when it starts; code that drives
methods directly can call `flush_denormals` at its start.

Flushing is not safe for every library: SciPy's `cKDTree` (1.17, balanced and compact nodes,
its defaults) can recurse until the stack overflows while it builds a tree on some meshes'
vertices with the flag set (a NASA mesh of `metaavatar-cpu` did; without the flag the same
points build in milliseconds). `denormals_kept` clears the flag for a block, and
`avatarbench.geometry.kd_tree` builds every KD-tree of the package inside one.
"""
from __future__ import annotations

import sys
from contextlib import contextmanager
from typing import Iterator

import numpy as np

__all__ = ["flush_denormals", "denormals_flushed", "denormals_kept"]


def flush_denormals() -> bool:
    """Set flush-to-zero / denormals-are-zero for this thread and the threads it starts
    later; returns whether the CPU supports it (x86 with SSE3; elsewhere a no-op)."""
    import torch

    return bool(torch.set_flush_denormal(True))


def denormals_flushed() -> bool:
    """Whether this thread flushes denormals: half the smallest normal float64 computed here
    (a denormal) comes out as zero."""
    tiny = np.finfo(np.float64).tiny
    return float(np.divide(np.float64(tiny), np.float64(2.0))) == 0.0


@contextmanager
def denormals_kept() -> Iterator[None]:
    """Keep denormals (clear flush-to-zero) in this thread for the block, then restore the
    flag as it was; threads started inside the block inherit the cleared flag."""
    flushed = denormals_flushed()
    torch = sys.modules.get("torch")  # only torch sets the flag here; without it there is nothing to clear
    if flushed and torch is not None:
        torch.set_flush_denormal(False)
    try:
        yield
    finally:
        if flushed and torch is not None:
            torch.set_flush_denormal(True)
