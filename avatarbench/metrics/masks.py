"""Vertex masks by body part, as the papers apply them before averaging errors."""
from __future__ import annotations

import numpy as np

from avatarbench.datasets.skeleton import N_PARTS, SMPL_PART_NAMES

__all__ = ["METAAVATAR_PARTS", "BODY_REGIONS", "part_mask", "dominant_part"]

# MetaAvatar scores only these parts of the GT: hands, wrists, feet, ankles, neck and head are
# excluded (its networks do not model fingers or faces, and CAPE's scans there are poor).
METAAVATAR_PARTS: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 9, 13, 14, 16, 17, 18, 19)


# Body regions of LVD's convergence plot (error per region along the iterations), by part index.
BODY_REGIONS: dict[str, tuple[int, ...]] = {
    "torso": (0, 3, 6, 9, 13, 14),
    "head": (12, 15),
    "arms": (16, 17, 18, 19, 20, 21, 22, 23),
    "legs": (1, 2, 4, 5, 7, 8, 10, 11),
}


def dominant_part(weights: np.ndarray) -> np.ndarray:
    """(V,) index of the part with the largest skinning weight of each vertex.

    ``weights`` is (V, 24); ties go to the lower part index (numpy argmax).
    """
    w = np.asarray(weights)
    if w.ndim != 2 or w.shape[1] != N_PARTS:
        raise ValueError(f"skinning weights must have shape (V, {N_PARTS}), got {w.shape}")
    if not np.isfinite(w).all():
        raise ValueError("skinning weights contain NaN or inf")
    return np.argmax(w, axis=1)


def part_mask(weights_or_labels: np.ndarray, parts=METAAVATAR_PARTS) -> np.ndarray:
    """(V,) bool: vertices whose dominant part is in ``parts``.

    Accepts skinning weights (V, 24) or per-vertex part labels (V,) in SMPL order
    (`avatarbench.datasets.skeleton.SMPL_PART_NAMES`).
    """
    a = np.asarray(weights_or_labels)
    labels = a if a.ndim == 1 else dominant_part(a)
    if labels.size and (labels.min() < 0 or labels.max() >= N_PARTS):
        raise ValueError(f"part labels must lie in [0, {N_PARTS}), got {labels.min()}..{labels.max()}")
    parts = np.asarray(parts, dtype=np.int64)
    if parts.size and (parts.min() < 0 or parts.max() >= len(SMPL_PART_NAMES)):
        raise ValueError(f"parts must lie in [0, {N_PARTS}), got {parts.tolist()}")
    return np.isin(labels, parts)
