"""Training-data augmentation for the registration and image methods (LVD and its regressor).

LVD trains on a few hundred scans, so its supplementary (Sec. 2) multiplies them: every scan is
re-posed and re-shaped into 6 versions (the original included), and the official data loader
(``data/voxels_SMPL.py``) turns each scan, with its ground-truth body, about the vertical axis
in 60-degree steps. This module gives the pieces:

* `rotate_yaw` / `yaw_matrix`: a rotation about the vertical axis (model axes: y up) through a
  centre; a scan and its ground-truth vertices are turned together.
* `frame_variant`: a training `Frame` in another pose and body shape. The paper re-poses a scan
  by giving each scan vertex the skinning weights of its nearest SMPL vertex and re-shapes it
  by that vertex's shape displacement. Our clothed meshes are registered to the body topology
  (clothed vertex i corresponds to body vertex i), so the nearest body vertex of clothed vertex
  i is vertex i itself: each vertex is un-skinned with its own blended bone transform, moved by
  its own rest-shape displacement between the old and the new shape, and skinned again with
  the new pose's bone transforms. The garment's offset from the body in the rest pose is kept;
  its pose-dependent deformation stays the source pose's, as in the paper.
* `draw_pose` / `draw_shape` / `training_variants`: how a variant's pose and shape are drawn
  (seeded): the pose of another training frame with Gaussian noise on the non-root parts (the
  paper draws from labelled walking and running poses plus noise; our training frames are
  such poses), the frame's own root rotation and translation kept, so the body stays where the
  scan was; the shape moved towards another training subject's by t ~ U(0, 1). The paper moves
  SMPL's first PCA coefficient; Anny's shape is a phenotype vector (gender, age, muscle,
  weight, height, proportions), not a PCA basis, so the move is an interpolation between two
  real subjects, which stays inside the phenotypes' [0, 1] range.

A variant carries no observations (scan, views, depth): the harness's `observe` simulates
them again from the variant's clothed mesh; its action is named ``f"{action}+aug{k}"`` so the
observation's seed differs from the source frame's.
"""
from __future__ import annotations

import dataclasses
import zlib
from typing import Any, Iterator, Sequence

import numpy as np

from avatarbench.datasets.frame import Frame

__all__ = ["yaw_matrix", "rotate_yaw", "unskin", "frame_variant", "draw_pose", "draw_shape", "training_variants",
           "augmentation_rng", "variant_action", "check_augmentation"]


def yaw_matrix(degrees: float) -> np.ndarray:
    """(3, 3) rotation by ``degrees`` about the vertical (+y) axis: +z turns towards +x."""
    a = np.deg2rad(float(degrees))
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rotate_yaw(points: np.ndarray, degrees: float, centre: np.ndarray | Sequence[float] = (0.0, 0.0, 0.0)
               ) -> np.ndarray:
    """``points`` (..., 3) turned by ``degrees`` about the vertical axis through ``centre``
    (only its x and z matter: heights are unchanged). float64."""
    c = np.asarray(centre, dtype=np.float64)
    return (np.asarray(points, dtype=np.float64) - c) @ yaw_matrix(degrees).T + c


def unskin(vertices: np.ndarray, weights: np.ndarray, transforms: np.ndarray) -> np.ndarray:
    """Rest positions (V, 3) of posed ``vertices`` (V, 3) skinned by ``weights`` (V, J) and
    bone ``transforms`` (J, 4, 4): each vertex through the inverse of its own blended transform
    ``sum_k w_ik A_k`` (the inverse of `datasets.lbs.skin`)."""
    blended = np.einsum("vj,jrc->vrc", np.asarray(weights, dtype=np.float64), np.asarray(transforms, np.float64))
    rhs = np.asarray(vertices, dtype=np.float64) - blended[:, :3, 3]
    return np.linalg.solve(blended[:, :3, :3], rhs[..., None])[..., 0]


def _rest_body(body, shape, pose: np.ndarray):
    """(V, 3) rest vertices of ``shape`` with the body model's pose correctives for ``pose``
    (what `BodyModel.pose` skins), float64."""
    import torch

    with torch.no_grad():
        rest = body.rest_vertices(torch.as_tensor(np.asarray(shape, dtype=np.float64)).reshape(1, -1))
    rest = rest[0].detach().cpu().numpy().astype(np.float64)
    offsets = body.pose_offsets(shape, pose)
    return rest if offsets is None else rest + offsets


def frame_variant(frame: Frame, body, shape, new_shape, new_pose: np.ndarray, *, action: str | None = None
                  ) -> Frame:
    """``frame`` (its body of ``shape``, (S,) or (1, S), in ``body``'s model) re-posed to
    ``new_pose`` (24, 3) and re-shaped to ``new_shape``, the frame's translation kept.

    The body, joints, bone transforms and pose are ``body.pose(new_shape, new_pose,
    frame.transl)``'s. The clothed mesh (registered: vertex i is body vertex i) is un-skinned
    by the frame's bone transforms, moved by each vertex's rest displacement between the two
    bodies (shape and pose correctives, `_rest_body`), and skinned by the new transforms.
    ``canonical`` is that re-shaped rest clothed mesh: skinning it by the variant's bone
    transforms gives the variant's clothed mesh. Observations (scan, views, depth) are dropped,
    to be simulated again from the new clothed mesh; ``action`` (default: the frame's) names
    it, which seeds those observations.
    """
    import torch

    from avatarbench.datasets.lbs import skin

    weights = np.asarray(body.skinning_weights, dtype=np.float64)
    new_pose = np.asarray(new_pose, dtype=np.float64).reshape(-1, 3)
    new_shape = np.asarray(new_shape, dtype=np.float64).reshape(1, -1)
    old_rest = _rest_body(body, shape, frame.pose)
    new_rest = _rest_body(body, new_shape, new_pose)
    canonical = unskin(frame.clothed.vertices, weights, frame.bone_transforms) + (new_rest - old_rest)
    with torch.no_grad():
        posed = body.pose(torch.as_tensor(new_shape), torch.as_tensor(new_pose)[None],
                          torch.as_tensor(np.asarray(frame.transl, dtype=np.float64))[None])
        transforms = posed.bone_transforms.double()
        clothed = skin(torch.as_tensor(canonical)[None], torch.as_tensor(weights), transforms)[0].cpu().numpy()
    action = frame.action if action is None else action
    name = f"{frame.subject}/{frame.cloth_type}/{action}/{frame.index}"
    return dataclasses.replace(
        frame, action=action,
        clothed=frame.clothed.with_vertices(clothed, name=f"{name} clothed"),
        body=frame.body.with_vertices(posed.vertices[0].detach().cpu().numpy().astype(np.float64), name=f"{name} body"),
        canonical=frame.canonical.with_vertices(canonical, name=f"{name} canonical"),
        pose=new_pose.copy(), transl=np.asarray(frame.transl, dtype=np.float64).copy(),
        bone_transforms=transforms[0].cpu().numpy(), joints=posed.joints[0].detach().cpu().numpy().astype(np.float64),
        depth_points=None, depth_normals=None, scan_points=None, views=None,
        pose_offsets=body.pose_offsets(new_shape, new_pose),
    )


def draw_pose(rng: np.random.Generator, own_pose: np.ndarray, pool: Sequence[np.ndarray], sigma_rad: float
              ) -> np.ndarray:
    """(24, 3) a variant's pose: one of ``pool`` (the other training frames' poses, drawn
    uniformly) plus N(0, ``sigma_rad``) on each axis-angle component of the non-root parts,
    with ``own_pose``'s root rotation. An empty pool gives ``own_pose`` plus the noise."""
    own = np.asarray(own_pose, dtype=np.float64)
    base = own if not len(pool) else np.asarray(pool[int(rng.integers(len(pool)))], dtype=np.float64)
    out = base + np.concatenate([np.zeros((1, 3)), rng.normal(0.0, sigma_rad, (len(own) - 1, 3))])
    out[0] = own[0]  # the scan keeps its orientation; yaw is a separate augmentation
    return out


def draw_shape(rng: np.random.Generator, own_shape, others: Sequence) -> np.ndarray:
    """(S,) a variant's shape: ``own_shape`` moved towards one of ``others`` (drawn uniformly)
    by t ~ U(0, 1), i.e. a point on the segment between two subjects; no others: unchanged."""
    own = np.asarray(own_shape, dtype=np.float64).reshape(-1)
    if not len(others):
        return own.copy()
    other = np.asarray(others[int(rng.integers(len(others)))], dtype=np.float64).reshape(-1)
    return own + rng.uniform() * (other - own)


def variant_action(action: str, k: int) -> str:
    """The action name of variant ``k`` (1-based) of a frame of ``action``."""
    return f"{action}+aug{k}"


def augmentation_rng(seed: int, stream: str) -> np.random.Generator:
    """A generator for one augmentation stream (``"variants"``, ``"epochs"``) of a method's
    seed, independent of the method's other draws."""
    return np.random.default_rng([int(seed), zlib.crc32(stream.encode())])


def training_variants(subjects: Sequence[Any], n_variants: int, pose_noise_rad: float, seed: int
                      ) -> Iterator[tuple[int, int, Frame]]:
    """``(i, k, variant)`` for k = 1..``n_variants`` of every training frame, i its index in
    ``[f for s in subjects for f in s.frames]``; ``subjects``: `methods.base.SubjectData`-like
    (``subject_id``, ``body``, ``shape``, ``frames``). Poses by `draw_pose` from the other
    frames of all subjects, shapes by `draw_shape` towards the other training subjects'
    shapes; deterministic for a seed (`augmentation_rng`, stream ``"variants"``). The variants
    carry no observations (see the module docstring)."""
    if n_variants <= 0:
        return
    rng = augmentation_rng(seed, "variants")
    owners = [s for s in subjects for _ in s.frames]
    frames = [f for s in subjects for f in s.frames]
    shapes = {}
    for s in subjects:
        shapes.setdefault(s.subject_id, np.asarray(s.shape, dtype=np.float64).reshape(-1))
    for i, (subject, frame) in enumerate(zip(owners, frames)):
        pool = [f.pose for j, f in enumerate(frames) if j != i]
        others = [v for sid, v in shapes.items() if sid != subject.subject_id]
        for k in range(1, n_variants + 1):
            pose = draw_pose(rng, frame.pose, pool, pose_noise_rad)
            shape = draw_shape(rng, subject.shape, others)
            yield i, k, frame_variant(frame, subject.body, subject.shape, shape, pose,
                                      action=variant_action(frame.action, k))


def check_augmentation(variants: int, pose_noise_rad: float, yaw_step_deg: float = 0.0) -> None:
    """ValueError naming the key unless ``augment_variants`` >= 0, ``augment_pose_noise_rad``
    finite and >= 0, ``augment_yaw_step_deg`` 0 (no yaw) or in (0, 360] dividing 360."""
    if variants < 0:
        raise ValueError(f"augment_variants must be >= 0 (0: no pose / shape variants), got {variants}")
    if not (np.isfinite(pose_noise_rad) and pose_noise_rad >= 0.0):
        raise ValueError(f"augment_pose_noise_rad must be a finite angle >= 0 (radians), got {pose_noise_rad}")
    if yaw_step_deg == 0.0:
        return
    steps = 360.0 / yaw_step_deg if np.isfinite(yaw_step_deg) and 0.0 < yaw_step_deg <= 360.0 else float("nan")
    if not (np.isfinite(steps) and abs(steps - round(steps)) < 1e-9):
        raise ValueError(f"augment_yaw_step_deg must be 0 (no yaw) or in (0, 360] and divide 360 (e.g. 60), "
                         f"got {yaw_step_deg}")
