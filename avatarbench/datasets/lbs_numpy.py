"""Linear blend skinning and pose distances in numpy, for code that must not import torch
(method listing, data statistics); `avatarbench.datasets.lbs` is the torch counterpart."""
from __future__ import annotations

import numpy as np

__all__ = ["skin_numpy", "repose_canonical", "pose_distance"]


def skin_numpy(vertices: np.ndarray, weights: np.ndarray, transforms: np.ndarray) -> np.ndarray:
    """`skin` for one mesh in numpy: rest ``vertices`` (V, 3), ``weights`` (V, J), bone
    ``transforms`` (J, 4, 4) -> posed (V, 3)."""
    blended = np.einsum("vj,jrc->vrc", weights, transforms)
    return np.einsum("vrc,vc->vr", blended[:, :3, :3], vertices) + blended[:, :3, 3]


def repose_canonical(canonical: np.ndarray, weights: np.ndarray, transforms: np.ndarray, *,
                     own_offsets: np.ndarray | None = None, target_offsets: np.ndarray | None = None
                     ) -> np.ndarray:
    """A frame's canonical clothing (V, 3) posed by another pose's bone ``transforms`` (J, 4, 4).

    ``canonical`` includes its own frame's pose blend shapes ``own_offsets`` (V, 3; `Frame`);
    they are swapped for the target pose's ``target_offsets`` before skinning, as SMPL and CAPE
    pose a clothed template: ``LBS(canonical - own + target)``. None means zero (a model without
    pose blend shapes, such as Anny), which is plain `skin_numpy`."""
    rest = np.asarray(canonical, dtype=np.float64)
    if own_offsets is not None:
        rest = rest - own_offsets
    if target_offsets is not None:
        rest = rest + target_offsets
    return skin_numpy(rest, weights, transforms)


def pose_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Sum over the 23 non-root parts of the geodesic angle between rotations (radians).

    ``a`` (24, 3) against ``b`` (N, 24, 3) axis-angle; returns (N,)."""
    from scipy.spatial.transform import Rotation

    ra = Rotation.from_rotvec(np.asarray(a)[1:])
    out = np.empty(len(b))
    for i, pose in enumerate(b):
        out[i] = (Rotation.from_rotvec(pose[1:]) * ra.inv()).magnitude().sum()
    return out
