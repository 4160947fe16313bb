"""CUDA determinism for the harness: the same cell gives the same numbers run twice on a GPU.

On the CPU, torch's kernels are deterministic for a fixed thread count. On a GPU, cuBLAS picks
reduction orders by workspace, cuDNN benchmarks and picks convolution algorithms per run, and
some kernels accumulate with atomics (the backward passes of ``grid_sample`` and
``interpolate``, ``index_add_``, ``scatter_add_``), so two runs of one cell can differ in the
last bits, which training amplifies. `deterministic_cuda` asks for the deterministic
variants: a fixed cuBLAS workspace (``CUBLAS_WORKSPACE_CONFIG``, read when cuBLAS first
initialises, so it is set before any CUDA work), cuDNN's deterministic algorithms without
benchmarking, full float32 instead of TF32 in matrix products and convolutions (TF32 would
move a GPU's scores away from the CPU's that the device check compares them with), and
``torch.use_deterministic_algorithms`` with ``warn_only``: a kernel that has
no deterministic implementation warns instead of stopping the run (the gate's tolerances then
absorb what it changes; docs/performance.md lists the ones the methods reach).
"""
from __future__ import annotations

import os

__all__ = ["deterministic_cuda"]


def deterministic_cuda(device: str) -> bool:
    """Ask torch for deterministic CUDA kernels when ``device`` is a CUDA device; returns
    whether it did (nothing changes on the CPU)."""
    if not str(device).startswith("cuda"):
        return False
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    import torch

    torch.backends.cudnn.benchmark = False
    torch.backends.cudnn.deterministic = True
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    torch.use_deterministic_algorithms(True, warn_only=True)
    return True
