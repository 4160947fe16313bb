"""Training samples for implicit methods: surface points with normals, near-surface points
(Gaussian offsets of surface points with a given sigma) and uniform points in a padded box,
labelled with signed distance (libigl, sign by fast winding number: negative inside) and
occupancy. Scan-like inputs for registration methods are in `avatarbench.datasets.scan`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avatarbench.geometry import Mesh, sample_surface

__all__ = ["ImplicitSamples", "implicit_samples", "signed_distance"]


def signed_distance(points: np.ndarray, mesh: Mesh) -> np.ndarray:
    """(N,) signed distance in metres: |d| is the exact point-to-surface distance (libigl
    AABB), negative where the fast winding number is >= 0.5 (inside).

    (libigl's own ``signed_distance`` with the fast-winding-number sign type returns
    magnitudes that are off by up to ~1e-3 m relative to the exact distance, measured here;
    so magnitude and sign are computed separately.)
    """
    from avatarbench.metrics.distances import point_to_surface
    from avatarbench.metrics.volume import inside

    d = point_to_surface(points, mesh)
    return np.where(inside(mesh, points), -d, d)


@dataclass(frozen=True)
class ImplicitSamples:
    """Points (N, 3) with ``sdf`` (N,) metres (negative inside), ``occupancy`` (N,) bool, and
    ``normals`` (N, 3) (unit for surface points, zero elsewhere); ``kind`` (N,) is 0 for
    surface, 1 for near-surface, 2 for uniform points."""

    points: np.ndarray
    sdf: np.ndarray
    occupancy: np.ndarray
    normals: np.ndarray
    kind: np.ndarray


def implicit_samples(
    mesh: Mesh,
    *,
    n_surface: int = 5000,
    n_near: int = 5000,
    n_uniform: int = 2000,
    sigma: float = 0.01,
    padding: float = 0.1,
    seed: int = 0,
) -> ImplicitSamples:
    """Sample training points for an SDF / occupancy network.

    Near-surface points are surface samples moved by N(0, ``sigma``^2) per axis (metres);
    uniform points fill the mesh's bounding box scaled by ``1 + padding`` about its centre.
    Surface points get sdf exactly 0 and occupancy True (the boundary counts as inside).
    """
    rng = np.random.default_rng(seed)
    surf, face = sample_surface(mesh, n_surface, seed=rng)
    near_src, _ = sample_surface(mesh, n_near, seed=rng)
    near = near_src + rng.normal(0.0, sigma, near_src.shape)
    lo, hi = mesh.bounds()
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * (1 + padding)
    uniform = centre + half * rng.uniform(-1, 1, (n_uniform, 3))
    off = np.concatenate([near, uniform])
    sdf_off = signed_distance(off, mesh)
    points = np.concatenate([surf, off])
    sdf = np.concatenate([np.zeros(n_surface), sdf_off])
    normals = np.zeros_like(points)
    normals[:n_surface] = mesh.face_normals()[face]
    kind = np.repeat([0, 1, 2], [n_surface, n_near, n_uniform])
    return ImplicitSamples(points, sdf, sdf <= 0, normals, kind)
