"""Dressing a subject for a sequence: the clothed canonical and posed meshes of every frame.

Two ways, chosen by the preset's ``garments``:

- `SimulatedOutfit`: the garments are cloth simulated by MuJoCo on a coarse body
  (`avatarbench.datasets.cloth_sim`) while the body performs the action in continuous time.
  Each simulated garment vertex's world position is unposed through its body vertex's blended
  skinning transform, giving a canonical displacement; vertices outside the simulated pieces
  keep the static layer's edge thickness. On a finer topology than the simulated one, each
  vertex takes the displacement of its closest point on the coarse rest mesh (barycentric).
  The clothed frame is then the canonical clothed mesh posed by the body's skinning, so on the
  simulated topology it is exactly the simulated cloth.
- `LayerOutfit`: a static layer plus bend wrinkles (`avatarbench.datasets.cloth.ClothLayer`)
  posed by the body's skinning; for independent poses, which have no motion to simulate.

Both keep the lowest point of the body on the floor of the rest pose (except in jumping jacks,
whose bounce is the point).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from avatarbench.datasets.cloth import ClothLayer
from avatarbench.datasets.lbs import axis_angle_to_matrix, forward_kinematics, skin
from avatarbench.geometry import Mesh

__all__ = ["DressedSequence", "SimulatedOutfit", "LayerOutfit", "UNTANGLE_STEPS"]

UNTANGLE_STEPS = 10  # halvings towards the static layer where the carried cloth crosses itself


@dataclass(frozen=True)
class DressedSequence:
    """Frames of one sequence: ``pose`` (T, 24, 3), ``transl`` (T, 3), ``bone_transforms``
    (T, 24, 4, 4), ``joints`` (T, 24, 3), ``v_body`` / ``v_cano`` / ``v_posed`` (T, V, 3);
    ``fps`` the frame rate (None for independent poses) and ``simulation`` facts (None
    unless simulated)."""

    pose: np.ndarray
    transl: np.ndarray
    bone_transforms: np.ndarray
    joints: np.ndarray
    v_body: np.ndarray
    v_cano: np.ndarray
    v_posed: np.ndarray
    fps: float | None
    simulation: dict | None


def _layer(cloth: str, rest: np.ndarray, joints: np.ndarray, weights: np.ndarray, faces: np.ndarray,
           seed: int) -> tuple[ClothLayer, int]:
    layer = ClothLayer(cloth, rest, Mesh(rest, faces).vertex_normals(), joints, weights, faces, seed=seed)
    return layer, layer.fit_to_body(faces)


def _blend(weights: np.ndarray, transforms: np.ndarray) -> np.ndarray:
    """(T, V, 4, 4) per-vertex blended skinning transforms."""
    return np.einsum("vj,tjrc->tvrc", weights, transforms)


class LayerOutfit:
    """The static clothing layer of one subject in one cloth type, posed by skinning."""

    def __init__(self, body, shape: torch.Tensor, cloth: str, *, seed: int):
        self.body, self.shape = body, shape
        v, j = body.rest_state(shape)
        self.rest, self.joints = v[0].numpy(), j[0].numpy()
        self.layer, self.thinning_steps = _layer(cloth, self.rest, self.joints, body.skinning_weights, body.faces, seed)
        self.crossing_at_rest = self.layer.crossing_at_rest
        self.garment_labels = self.layer.garment_owner()

    def sequence(self, action: str, n_frames: int, *, cycles: int = 1, phase: float = 0.0,
                 root_turn: np.ndarray | None = None) -> DressedSequence:
        """The frames of `avatarbench.datasets.actions.action_poses` (same arguments), dressed.
        ``root_turn`` (T, 3) axis-angle turns each frame's whole body about its root joint, in
        world axes, after the action's own root rotation (the clothing's wrinkles follow the
        joints' bends, not the body's orientation, so they are the same either way)."""
        from avatarbench.datasets.actions import action_poses

        rot, transl = action_poses(action, n_frames, self.joints, cycles=cycles, phase=phase)
        v_cano = np.stack([self.rest + self.layer.displacement(rot[t]) for t in range(len(rot))])
        if root_turn is not None:
            from scipy.spatial.transform import Rotation

            turn = np.asarray(root_turn, dtype=np.float64)
            if turn.shape != (len(rot), 3):
                raise ValueError(f"root_turn must be ({len(rot)}, 3) axis-angle, got shape {turn.shape}")
            rot = rot.copy()
            rot[:, 0] = (Rotation.from_rotvec(turn) * Rotation.from_rotvec(rot[:, 0])).as_rotvec()
        posed = self.body.pose(self.shape.expand(len(rot), -1), torch.as_tensor(rot), torch.as_tensor(transl))
        weights = torch.as_tensor(self.body.skinning_weights)
        floor = self.rest[:, 1].min()
        v_body = posed.vertices.numpy()
        v_posed = skin(torch.as_tensor(v_cano), weights, posed.bone_transforms).numpy()
        lowest = np.minimum(v_body[:, :, 1].min(axis=1), v_posed[:, :, 1].min(axis=1))
        lift = floor - lowest if action != "jumping_jacks" else np.zeros(len(rot))
        shift = np.stack([np.zeros_like(lift), lift, np.zeros_like(lift)], axis=1)
        tr = posed.bone_transforms.numpy().copy()
        tr[:, :, :3, 3] += shift[:, None]
        return DressedSequence(rot, transl + shift, tr, posed.joints.numpy() + shift[:, None], v_body + shift[:, None],
                               v_cano, v_posed + shift[:, None], None, None)


class SimulatedOutfit:
    """One subject in one cloth type with garments simulated by MuJoCo.

    ``body`` is the dataset's body model; ``coarse`` the body model on the simulated topology
    (the same object when the dataset uses that topology).
    """

    def __init__(self, body, coarse, shape: torch.Tensor, cloth: str, *, seed: int):
        from avatarbench.datasets.cloth_sim import GarmentRig

        self.body, self.coarse, self.shape = body, coarse, shape
        v, j = body.rest_state(shape)
        self.rest, self.joints = v[0].numpy(), j[0].numpy()
        if coarse is body:
            self.coarse_rest, coarse_joints = self.rest, self.joints
        else:
            cv, cj = coarse.rest_state(shape)
            self.coarse_rest, coarse_joints = cv[0].numpy(), cj[0].numpy()
            if np.abs(coarse_joints - self.joints).max() > 1e-4:
                raise ValueError("the simulated and the dataset topology disagree on the skeleton")
        self.layer, self.thinning_steps = _layer(cloth, self.coarse_rest, self.joints, coarse.skinning_weights,
                                                 coarse.faces, seed)
        self.rig = GarmentRig(self.layer, self.coarse_rest, coarse.faces, coarse.skinning_weights, self.joints)
        from avatarbench.metrics.volume import self_intersecting_vertices

        self.crossing_at_rest = (self.layer.crossing_at_rest if coarse is body
                                 else self_intersecting_vertices(Mesh(self.rest, body.faces)))
        self._fine = None if coarse is body else self._fine_map()
        owner = self.layer.garment_owner()
        if self._fine is None:
            self.garment_labels = owner
        else:  # the label of the nearest corner of the coarse triangle
            tri, bary = self._fine
            self.garment_labels = owner[tri[np.arange(len(tri)), bary.argmax(axis=1)]]
        import scipy.sparse

        f = coarse.faces
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        n = len(self.coarse_rest)
        self._adjacency = scipy.sparse.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                                                  shape=(n, n)).tocsr()
        self._static = self.layer.static_displacement()

    def _fine_map(self) -> tuple[np.ndarray, np.ndarray]:
        """For each dataset vertex, the coarse triangle its closest rest point lies on and its
        barycentric coordinates there."""
        import igl

        faces = np.ascontiguousarray(self.coarse.faces)
        cv = np.ascontiguousarray(self.coarse_rest)
        _, face, closest = igl.point_mesh_squared_distance(np.ascontiguousarray(self.rest), cv, faces)
        tri = cv[faces[face]]
        bary = igl.barycentric_coordinates(closest, np.ascontiguousarray(tri[:, 0]), np.ascontiguousarray(tri[:, 1]),
                                           np.ascontiguousarray(tri[:, 2]))
        bary = np.clip(np.nan_to_num(bary, nan=1 / 3), 0.0, None)
        return faces[face], bary / bary.sum(axis=1, keepdims=True)

    def _untangle(self, d: np.ndarray, transform: torch.Tensor, weights: torch.Tensor) -> tuple[np.ndarray, int]:
        """Pull the coarse displacement ``d`` (V_coarse, 3) back towards the static layer where
        the posed clothed coarse surface crosses itself; returns it and the number of vertices
        moved.

        One registered surface cannot hold a garment folded over another part (a cuff hanging
        past the hand, a coat's crotch sagging between the thighs); where the carried cloth
        would pass through the surface, the crossing vertices and two rings around them are
        moved halfway back to the static layer, up to `UNTANGLE_STEPS` times, then onto it.
        Crossings of the bare posed body itself (deep bends) are the body model's and left as
        they are. Done on the simulated (coarse) mesh, where the cloth lives, before carrying
        it onto a finer topology.
        """
        from avatarbench.metrics.volume import self_intersecting_vertices

        faces = self.coarse.faces
        moved = np.zeros(len(d), dtype=bool)
        bare = skin(torch.as_tensor(self.coarse_rest)[None], weights, transform)[0].numpy()
        own = self.layer.crossing_at_rest | self_intersecting_vertices(Mesh(bare, faces))  # the body's own
        for step in range(UNTANGLE_STEPS + 1):
            posed = skin(torch.as_tensor(self.coarse_rest + d)[None], weights, transform)[0].numpy()
            crossing = self_intersecting_vertices(Mesh(posed, faces)) & ~own
            if not crossing.any():
                break
            grow = crossing
            for _ in range(2):
                grow = grow | (self._adjacency @ grow.astype(np.float64) > 0)
            # halve towards the static layer; the last step puts it there
            d[grow] = self._static[grow] if step == UNTANGLE_STEPS else 0.5 * (d[grow] + self._static[grow])
            moved |= grow
        return d, int(moved.sum())

    def sequence(self, action: str, n_frames: int, *, cycles: int = 1, phase: float = 0.0,
                 root_turn: np.ndarray | None = None) -> DressedSequence:
        """Simulate the action (`avatarbench.datasets.cloth_sim.drive_schedule`, same arguments)
        and return its recorded frames, dressed in the simulated cloth. ``root_turn`` must be
        None: the simulation drives the body through the action's own poses."""
        from avatarbench.datasets.cloth_sim import drive_schedule

        if root_turn is not None:
            raise ValueError("simulated garments follow the action's own poses: root_turn is for layer garments")

        rot, transl, record, fps = drive_schedule(action, n_frames, self.joints, cycles=cycles, phase=phase,
                                                  timestep=self.rig.timestep)
        mats = axis_angle_to_matrix(torch.as_tensor(rot))
        rest_joints = torch.as_tensor(self.joints)[None].expand(len(rot), -1, -1)
        transforms, joints = (t.numpy() for t in forward_kinematics(mats, rest_joints, self.body.parents))
        transforms[:, :, :3, 3] += transl[:, None]
        joints = joints + transl[:, None]
        if action != "jumping_jacks":  # keep the body's lowest point on the rest pose's floor
            w = self.coarse.skinning_weights
            lowest = np.empty(len(rot))
            for a in range(0, len(rot), 256):
                bl = _blend(w, transforms[a : a + 256])
                y = np.einsum("tvc,vc->tv", bl[:, :, 1, :3], self.coarse_rest) + bl[:, :, 1, 3]
                lowest[a : a + 256] = y.min(axis=1)
            lift = self.coarse_rest[:, 1].min() - lowest
            transforms[:, :, 1, 3] += lift[:, None]
            transl = transl + np.stack([np.zeros_like(lift), lift, np.zeros_like(lift)], axis=1)
            joints[:, :, 1] += lift[:, None]
        sim = self.rig.simulate(transforms, record)
        tr = transforms[record]
        # canonical displacement on the coarse body: the static layer, replaced where simulated
        coarse_d = np.broadcast_to(self._static, (len(record),) + self.coarse_rest.shape).copy()
        g = self.rig.vertices
        bl = _blend(self.coarse.skinning_weights[g], tr)
        posed_body = np.einsum("tvrc,vc->tvr", bl[..., :3, :3], self.coarse_rest[g]) + bl[..., :3, 3]
        coarse_d[:, g] = np.linalg.solve(bl[..., :3, :3], (sim.positions - posed_body)[..., None])[..., 0]
        tr_t = torch.as_tensor(tr)
        coarse_weights = torch.as_tensor(self.coarse.skinning_weights)
        relaxed = []
        for t in range(len(record)):
            coarse_d[t], n = self._untangle(coarse_d[t], tr_t[t : t + 1], coarse_weights)
            relaxed.append(n)
        if self._fine is None:
            d = coarse_d
        else:
            tri, bary = self._fine
            d = np.einsum("vk,tvkc->tvc", bary, coarse_d[:, tri])
        weights = torch.as_tensor(self.body.skinning_weights)
        v_cano = self.rest[None] + d
        v_posed = skin(torch.as_tensor(v_cano), weights, tr_t).numpy()
        v_body = skin(torch.as_tensor(self.rest)[None].expand(len(record), -1, -1), weights, tr_t).numpy()
        import mujoco

        facts = {"engine": f"mujoco {mujoco.__version__}", "timestep": self.rig.timestep, "steps": sim.steps,
                 "max_step_move_m": round(sim.max_step_move, 6), "cloth_vertices": self.rig.n_vertices,
                 "untangled_vertices": relaxed}
        return DressedSequence(rot[record], transl[record], tr, joints[record], v_body, v_cano, v_posed, fps, facts)
