"""What a number was computed with: package versions, the CPU, the lock file, torch's settings.

A score depends on the data and on the libraries that compute it, so every dataset manifest,
results row and gate baseline records these (docs/reproducibility.md). This module sits below
the data, the harness and the store so that all three read the same facts the same way, and it
imports nothing heavy: torch's settings are read only where torch is already loaded.
"""
from __future__ import annotations

import hashlib
import platform
import sys
from pathlib import Path

__all__ = ["SCORE_DEPENDENCIES", "DATA_DEPENDENCIES", "LOCK_FILE", "package_versions", "cpu_model",
           "lock_sha256", "torch_settings", "version_differences"]

# the distributions whose versions can change a score: numerics, meshes and booleans, ray
# casting, marching cubes, the body model (and its Warp skinning kernels), the cloth simulator
SCORE_DEPENDENCIES = ("numpy", "scipy", "torch", "kornia", "libigl", "manifold3d", "embreex", "trimesh", "pyvista",
                      "vtk", "anny", "warp-lang", "mujoco")
# the distributions that make synthetic-cape's arrays: the body model and its kernels, the cloth
# simulator, and the numerics between them
DATA_DEPENDENCIES = ("anny", "warp-lang", "mujoco", "torch", "numpy", "scipy", "trimesh", "libigl")
# the pinned versions of every package, beside setup.cfg in a clone of the repository
LOCK_FILE = "requirements.lock"


def package_versions(names: tuple[str, ...]) -> dict[str, str | None]:
    """``{distribution: installed version or None}`` for each of ``names``."""
    from importlib.metadata import PackageNotFoundError, version

    out: dict[str, str | None] = {}
    for name in names:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def cpu_model() -> str:
    """The CPU's model name as ``/proc/cpuinfo`` gives it (else what `platform` knows)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def lock_sha256() -> str | None:
    """sha256 of the lock file of the checkout this package runs from, or None (an install
    from a wheel has no lock beside it)."""
    path = Path(__file__).resolve().parent.parent / LOCK_FILE
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def torch_settings() -> dict:
    """torch's intra-op threads and whether deterministic algorithms are enforced, where torch
    is loaded (an empty dict where it is not: reading them must not import it)."""
    torch = sys.modules.get("torch")
    if torch is None:
        return {}
    return {"torch_threads": int(torch.get_num_threads()),
            "torch_deterministic_algorithms": bool(torch.are_deterministic_algorithms_enabled())}


def version_differences(now: dict, then: dict, *, what_now: str, what_then: str) -> list[str]:
    """One sentence per package whose version differs between two ``{name: version}`` maps,
    e.g. ``data made with mujoco 4.2.0, baseline with 4.1.0`` (``what_now`` = "data made",
    ``what_then`` = "baseline"); packages that only one side records are not compared."""
    out = []
    for name in sorted(set(now) & set(then)):
        if now[name] != then[name]:
            out.append(f"{what_now} with {name} {now[name] or 'absent'}, {what_then} with {then[name] or 'absent'}")
    return out
