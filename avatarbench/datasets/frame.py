"""The frame a dataset yields: a registered clothed mesh, its body, pose and skeleton state."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from avatarbench.geometry import Mesh

__all__ = ["Frame", "FRAME_KEYS", "load_frame_npz"]

# keys of a frame file (CAPE's per-frame npz, extended)
FRAME_KEYS = ("v_posed", "v_body", "v_cano", "pose", "transl", "bone_transforms", "joints")


@dataclass(frozen=True, eq=False)
class Frame:
    """One frame of a clothed subject.

    Attributes:
        clothed: the posed clothed mesh, registered to the body topology (CAPE's SMPL+D).
        body: the posed minimally-clothed body (same topology).
        canonical: the clothed mesh in the canonical (rest) pose, pose-dependent clothing included:
            skinning it by ``bone_transforms`` (plain LBS) gives ``clothed``.
        pose: (24, 3) axis-angle part rotations; transl: (3,) metres.
        bone_transforms: (24, 4, 4) rest -> posed transforms; joints: (24, 3) posed joints.
        depth_points / depth_normals: (N, 3) a depth-derived point cloud, when rendered.
        scan_points: (N, 3) a simulated scan of the clothed mesh (`avatarbench.datasets.scan`),
            when the task registers scans.
        views: {yaw degrees: `avatarbench.datasets.views.ViewImage`} normal-map / silhouette
            images of the clothed mesh, when the task estimates bodies from images.
        pose_offsets: (V, 3) the body model's pose blend shapes for ``pose`` (SMPL's posedirs
            term) in the rest pose, which ``canonical`` includes; None for a model without them
            (Anny). ``canonical - pose_offsets`` is the pose-independent clothed shape (CAPE's
            ``v_cano``): moving a frame's clothing to another pose swaps the offsets
            (`avatarbench.datasets.lbs_numpy.repose_canonical`).
    """

    subject: str
    cloth_type: str
    action: str
    index: int
    clothed: Mesh
    body: Mesh
    canonical: Mesh
    pose: np.ndarray
    transl: np.ndarray
    bone_transforms: np.ndarray
    joints: np.ndarray
    depth_points: np.ndarray | None = None
    depth_normals: np.ndarray | None = None
    scan_points: np.ndarray | None = None
    views: dict | None = None
    pose_offsets: np.ndarray | None = None


def load_frame_npz(path: str | Path, faces: np.ndarray, *, subject: str = "", cloth_type: str = "",
                   action: str = "", index: int = -1) -> Frame:
    """Read one frame file; errors name the file and the missing keys."""
    from avatarbench.datasets.errors import DatasetError

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such frame file")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in FRAME_KEYS if k not in z.files]
            if missing:
                raise DatasetError(f"{path}: frame lacks key(s) {missing}")
            d = {k: z[k] for k in FRAME_KEYS}
    except DatasetError:
        raise
    except Exception as exc:
        raise DatasetError(f"{path}: cannot read frame ({type(exc).__name__}: {exc})") from exc
    name = f"{subject}/{cloth_type}/{action}/{index}"
    return Frame(
        subject, cloth_type, action, index,
        clothed=Mesh(d["v_posed"], faces, name=f"{name} clothed"),
        body=Mesh(d["v_body"], faces, name=f"{name} body"),
        canonical=Mesh(d["v_cano"], faces, name=f"{name} canonical"),
        pose=d["pose"].astype(np.float64), transl=d["transl"].astype(np.float64),
        bone_transforms=d["bone_transforms"].astype(np.float64), joints=d["joints"].astype(np.float64),
    )
