"""Normal consistency between two meshes, in the Occupancy Networks and MetaAvatar variants."""
from __future__ import annotations

from typing import Literal

import numpy as np

from avatarbench.geometry import Mesh
from avatarbench.metrics.distances import DirectionalValues, match_surface_samples, nearest_neighbor

__all__ = ["normal_consistency"]


def normal_consistency(
    pred: Mesh,
    gt: Mesh,
    *,
    variant: Literal["occnet", "metaavatar"] = "occnet",
    n_samples: int = 100_000,
    seed: int = 0,
) -> DirectionalValues:
    """Per-point normal agreement between ``pred`` and ``gt``. Unitless; higher is better.

    ``variant="occnet"`` (Occupancy Networks): ``n_samples`` area-uniform surface samples of
    each mesh (pred with ``seed``, gt with ``seed + 1``) carry their face's unit normal; for each
    sample, ``c = |n . n_nn|`` with ``n_nn`` the normal of the nearest sample of the other mesh.
    Both directions are returned (``a_to_b``: pred samples, ``b_to_a``: gt samples);
    `DirectionalValues.mean` gives ``0.5 * (mean_pred + mean_gt)``, in [0, 1]. The absolute
    value makes it insensitive to orientation.

    ``variant="metaavatar"`` (MetaAvatar): unit angle-weighted vertex normals (trimesh's); for
    each GT vertex ``g_j``, ``c_j = 1 - ||n_pred(nn(g_j)) - n_gt(g_j)||_2`` with ``nn`` the nearest predicted
    vertex. Only ``b_to_a`` (one value per GT vertex) is returned; its mean is the paper's
    normal consistency, in [-1, 1] (1 for identical normals; flipped normals give -1).
    """
    pred.validate()
    gt.validate()
    if variant == "occnet":
        return match_surface_samples(pred, gt, n_samples=n_samples, seed=seed).normal_consistency()
    if variant == "metaavatar":
        p_n = pred.vertex_normals(weighting="angle")
        g_n = gt.vertex_normals(weighting="angle")
        _, g_to_p = nearest_neighbor(gt.vertices, pred.vertices)
        return DirectionalValues(None, 1.0 - np.linalg.norm(p_n[g_to_p] - g_n, axis=1))
    raise ValueError(f"variant must be 'occnet' or 'metaavatar', got {variant!r}")
