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
"""
from __future__ import annotations

__all__ = ["flush_denormals"]


def flush_denormals() -> bool:
    """Set flush-to-zero / denormals-are-zero for this thread and the threads it starts
    later; returns whether the CPU supports it (x86 with SSE3; elsewhere a no-op)."""
    import torch

    return bool(torch.set_flush_denormal(True))
