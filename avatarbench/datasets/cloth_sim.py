"""Garments simulated as cloth by MuJoCo against the moving body.

A cloth type's garments (`avatarbench.datasets.cloth`) become cloth pieces cut from a coarse
body mesh: each vertex that a garment covers belongs to the outermost garment covering it, and
is placed off the rest body by the garment's thickness plus its ease (the slack of a loose
garment). Each piece is a MuJoCo 2D flex whose vertices are particles with three slide joints,
held together by edge-length equality constraints (cloth barely stretches), pulled by gravity
along the world's -Y, and held where garments hold: an upper garment's collar band to the
neck, collar and chest bones, a lower garment's waistband to the pelvis and lower spine, a
leg piece under a coat at its top (each held vertex to its own part's bone). The body is a set of kinematic (mocap) bones, one per part, each carrying the
convex hull of its part's rest vertices; the simulator moves them along the action every step,
and the cloth collides with them, with friction, so it slides over the body and is dragged by
it. What comes out per recorded frame is every garment vertex's world position; the dataset
builder (`avatarbench.datasets.synthetic`) carries it onto the body topology.

A sequence starts from the rest pose, where the cloth settles under gravity, then blends into
the action's first pose and holds it briefly, so every recorded frame starts from settled cloth.
Everything is deterministic: MuJoCo on the CPU with a fixed step, inputs built in a fixed order.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avatarbench.datasets.cloth import CLEARANCE_SHARE, GARMENT_KINDS
from avatarbench.datasets.skeleton import N_PARTS, part_index

__all__ = ["GarmentPiece", "GarmentRig", "SimulatedSequence", "drive_schedule", "SIM_TIMESTEP"]

SIM_TIMESTEP = 0.004  # seconds; edge constraints keep 4 ms steps stable at these masses
SETTLE_SECONDS = 0.3  # at rest, under gravity
BLEND_SECONDS = 0.5  # rest pose -> the action's first pose
HOLD_SECONDS = 0.2  # the first pose held before the first recorded frame
CLOTH_DENSITY = 0.25  # kg per m^2 of cloth (a shirt is 0.12-0.2, a coat 0.3-0.5)
FRICTION = 0.8  # cloth on skin and cloth
EDGE_SOLREF = 0.008  # time constant of the edge constraints (>= 2 steps for stability)
PIN_SOLREF = 0.008
# Each cloth vertex is tethered to where the body would carry it rigidly (its cut position,
# moving with its part's bone), by a rope of this length plus TETHER_PER_EASE x the garment's
# ease: tight garments stay within a centimetre or two of the body, loose ones hang and swing
# by up to about a decimetre, and a vertex that a fast limb knocks through its collider is
# pulled back instead of being left behind.
# The slack is gathered where the free space is small (inner thighs, armpits: the rope
# shortens with the clearance below CLEARANCE_FOR_FULL_SLACK) and at the open edges of a
# garment that meet bare skin (cuffs, collars), which are sewn narrow: no slack on the edge
# ring, half on the next.
TETHER_LENGTH = 0.015
TETHER_PER_EASE = 4.0
CLEARANCE_FOR_FULL_SLACK = 0.15
SELF_COLLIDE = "none"  # no cloth self-collision: it doubles the cost and the crossings that matter are not in the cloth
COLLAR_BAND = 0.08  # metres below an upper garment's top that hold it to the body
WAIST_BAND = 0.04  # metres below a lower garment's top


@dataclass(frozen=True)
class GarmentPiece:
    """One simulated cloth piece.

    ``vertices`` (G,) body-vertex indices it covers; ``faces`` (F, 3) into those; ``pinned``
    (G,) vertices held to the body, ``pin_parts`` (G,) the part each one is held to (-1 for
    free vertices); ``offset`` (G,) metres off the rest body where it is cut (thickness plus
    ease); ``radius`` its collision radius.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    pinned: np.ndarray
    pin_parts: np.ndarray
    offset: np.ndarray
    tether: np.ndarray
    radius: float
    ease: float


@dataclass(frozen=True)
class SimulatedSequence:
    """``positions`` (R, G, 3) world positions of every garment vertex (pieces concatenated
    in `GarmentRig.vertices` order) at each recorded step; ``max_step_move`` the largest
    distance any cloth vertex moved in one step; ``steps`` the number of steps taken."""

    positions: np.ndarray
    max_step_move: float
    steps: int


def _pieces(layer, rest: np.ndarray, faces: np.ndarray, weights: np.ndarray) -> list[GarmentPiece]:
    """Cut the cloth pieces of a `ClothLayer` from its body mesh."""
    import scipy.sparse
    from scipy.sparse.csgraph import connected_components

    part = weights.argmax(axis=1)
    owner = layer.garment_owner()  # each covered vertex belongs to the outermost garment
    trunk_parts = [part_index(p) for p in ("pelvis", "spine1", "spine2", "spine3", "neck", "left_collar", "right_collar")]
    # rings from the open edges that meet bare skin: 0 on the edge, 1 next to it, 2 beyond
    edges_all = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    ring = np.where(owner >= 0, 2, -1)
    for level in (0, 1):
        frontier = ring == -1 if level == 0 else ring == 0
        touch = np.zeros(len(rest), dtype=bool)
        np.logical_or.at(touch, edges_all[:, 0], frontier[edges_all[:, 1]])
        np.logical_or.at(touch, edges_all[:, 1], frontier[edges_all[:, 0]])
        ring[touch & (ring == 2)] = level
    # free space for slack: the layer's clearance, and for the trunk the distance to the other
    # side's leg, which the layer's clearance leaves out (the crotch hangs between the thighs)
    from avatarbench.geometry import kd_tree

    free = layer.clearance.copy()
    legs = np.isin(part, [part_index(f"{s}_{p}") for s in ("left", "right") for p in ("hip", "knee")])
    trunk = np.isin(part, trunk_parts)
    for sign in (1, -1):
        other = legs & (np.sign(rest[:, 0]) == -sign)
        mine = trunk & (np.sign(rest[:, 0]) != -sign)
        if other.any() and mine.any():
            dist, _ = kd_tree(rest[other]).query(rest[mine])
            free[mine] = np.minimum(free[mine], dist)
    pieces = []
    for gi, garment in enumerate(layer.garments):
        members = np.flatnonzero(owner == gi)
        if len(members) < 3:
            continue
        local = -np.ones(len(rest), dtype=np.int64)
        local[members] = np.arange(len(members))
        tri = local[faces]
        tri = tri[(tri >= 0).all(axis=1)]
        edges = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
        graph = scipy.sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])),
                                        shape=(len(members), len(members)))
        n_comp, label = connected_components(graph, directed=False)
        heights = rest[members, 1]
        pinned = np.zeros(len(members), dtype=bool)
        for c in range(n_comp):
            sel = label == c
            if sel.sum() < 3:
                continue
            on_trunk = sel & np.isin(part[members], trunk_parts)
            # a piece reaching the trunk hangs from it; a leg piece under a coat from its top
            holder = on_trunk if on_trunk.any() else sel
            band = COLLAR_BAND if garment.torso in ("upper", "both") and on_trunk.any() else WAIST_BAND
            pinned |= holder & (heights >= heights[holder].max() - band)
        used = np.unique(tri)
        keep = np.zeros(len(members), dtype=bool)
        keep[used] = True  # a vertex in no triangle of the piece cannot be simulated
        remap = -np.ones(len(members), dtype=np.int64)
        remap[keep] = np.arange(keep.sum())
        # where parts of the body face each other closely (inner thighs, armpits) the slack
        # would put the two sides' cloth through each other: cap it by the free space there
        offset = np.minimum(layer.thickness[members] + garment.ease, CLEARANCE_SHARE * layer.clearance[members])
        taper = np.minimum(free[members] / CLEARANCE_FOR_FULL_SLACK, 1.0) * (ring[members] / 2.0)
        tether = TETHER_LENGTH + TETHER_PER_EASE * garment.ease * taper
        name = GARMENT_KINDS[garment.torso]
        pieces.append(GarmentPiece(
            name=f"{name}{gi}", vertices=members[keep], faces=remap[tri], pinned=pinned[keep],
            pin_parts=np.where(pinned[keep], part[members[keep]], -1), offset=offset[keep], tether=tether[keep],
            radius=float(max(0.5 * garment.thickness, 0.003)), ease=garment.ease,
        ))
    return pieces


def _fmt(a) -> str:
    return " ".join(f"{x:.6g}" for x in np.ravel(a))


class GarmentRig:
    """The MuJoCo model of one subject's garments in one cloth type, on a body mesh.

    ``layer`` is the subject's `ClothLayer` on ``rest`` (V, 3) rest vertices with ``faces``,
    ``weights`` (V, 24) and rest ``joints`` (24, 3). `vertices` are the body-vertex indices of
    the simulated garment vertices, in the order `simulate` returns them.
    """

    def __init__(self, layer, rest: np.ndarray, faces: np.ndarray, weights: np.ndarray, joints: np.ndarray,
                 *, timestep: float = SIM_TIMESTEP):
        import mujoco
        import trimesh

        self.timestep = float(timestep)
        self.pieces = _pieces(layer, rest, faces, weights)
        self.vertices = (np.concatenate([p.vertices for p in self.pieces]) if self.pieces
                         else np.zeros(0, dtype=np.int64))
        normals = layer.normals
        part = weights.argmax(axis=1)
        assets, bodies, flexes, equalities, bones = [], [], [], [], []
        for k in range(N_PARTS):
            sel = part == k
            geom = ""
            if sel.sum() >= 8:
                hull = trimesh.convex.convex_hull(rest[sel])
                assets.append(f'<mesh name="hull{k}" vertex="{_fmt(hull.vertices)}"/>')
                geom = f'<geom type="mesh" mesh="hull{k}" friction="{FRICTION}"/>'
            bones.append([geom])
        tendons = []
        for pi, piece in enumerate(self.pieces):
            pos = rest[piece.vertices] + normals[piece.vertices] * piece.offset[:, None]
            tri = pos[piece.faces]
            area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
            mass = np.zeros(len(pos))
            np.add.at(mass, piece.faces.ravel(), np.repeat(area / 3.0, 3))
            mass = np.maximum(mass * CLOTH_DENSITY, 1e-5)
            names = []
            for i, (p, m) in enumerate(zip(pos, mass)):
                name = f"p{pi}_{i}"
                names.append(name)
                bodies.append(
                    f'<body name="{name}" pos="{_fmt(p)}">'
                    '<joint type="slide" axis="1 0 0"/><joint type="slide" axis="0 1 0"/>'
                    '<joint type="slide" axis="0 0 1"/>'
                    f'<inertial pos="0 0 0" mass="{m:.6g}" diaginertia="1e-8 1e-8 1e-8"/>'
                    f'<site name="s{name}"/></body>')
                bones[part[piece.vertices[i]]].append(f'<site name="a{name}" pos="{_fmt(p)}"/>')
                tendons.append(f'<spatial limited="true" range="0 {piece.tether[i]:.6g}" '
                               f'solreflimit="{PIN_SOLREF} 1"><site site="s{name}"/><site site="a{name}"/></spatial>')
                if piece.pinned[i]:
                    equalities.append(f'<connect body1="{name}" body2="bone{piece.pin_parts[i]}" anchor="0 0 0" '
                                      f'solref="{PIN_SOLREF} 1"/>')
            flexes.append(
                f'<flex name="{piece.name}" dim="2" radius="{piece.radius:.6g}" body="{" ".join(names)}" '
                f'element="{" ".join(map(str, piece.faces.ravel()))}">'
                f'<edge damping="0.002"/><contact selfcollide="{SELF_COLLIDE}" friction="{FRICTION}" condim="3" '
                f'margin="0.003"/></flex>')
            equalities.append(f'<flex flex="{piece.name}" solref="{EDGE_SOLREF} 1"/>')
        bodies = [f'<body name="bone{k}" mocap="true">{"".join(b)}</body>' for k, b in enumerate(bones)] + bodies
        xml = (f'<mujoco model="garments"><option timestep="{self.timestep}" gravity="0 -9.81 0" '
               'integrator="implicitfast"/>'
               f'<asset>{"".join(assets)}</asset><worldbody>{"".join(bodies)}</worldbody>'
               f'<deformable>{"".join(flexes)}</deformable><equality>{"".join(equalities)}</equality>'
               f'<tendon>{"".join(tendons)}</tendon></mujoco>')
        self.model = mujoco.MjModel.from_xml_string(xml)
        self._mocap = np.array([self.model.body(f"bone{k}").mocapid[0] for k in range(N_PARTS)])

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    def simulate(self, bone_transforms: np.ndarray, record: np.ndarray) -> SimulatedSequence:
        """Step the cloth with the bones at ``bone_transforms`` (S, 24, 4, 4) (rest -> posed, one
        per step) and return the garment at the steps ``record`` (R,) (sorted step indices)."""
        import mujoco
        from scipy.spatial.transform import Rotation

        steps = len(bone_transforms)
        record = np.asarray(record, dtype=np.int64)
        if (np.diff(record) <= 0).any() or record.min() < 0 or record.max() >= steps:
            raise ValueError(f"record steps must be increasing within 0..{steps - 1}")
        data = mujoco.MjData(self.model)
        quat = Rotation.from_matrix(bone_transforms[:, :, :3, :3].reshape(-1, 3, 3)).as_quat()
        quat = quat.reshape(steps, N_PARTS, 4)[..., [3, 0, 1, 2]]  # MuJoCo: w, x, y, z
        out = np.zeros((len(record), self.n_vertices, 3))
        mujoco.mj_forward(self.model, data)
        prev = data.flexvert_xpos.copy()
        largest, r = 0.0, 0
        for s in range(steps):
            data.mocap_pos[self._mocap] = bone_transforms[s, :, :3, 3]
            data.mocap_quat[self._mocap] = quat[s]
            mujoco.mj_step(self.model, data)
            x = data.flexvert_xpos
            if len(x):
                largest = max(largest, float(np.linalg.norm(x - prev, axis=1).max()))
            prev = x.copy()
            if r < len(record) and s == record[r]:
                out[r] = x
                r += 1
        if not np.isfinite(out).all():
            raise FloatingPointError("cloth simulation diverged (non-finite positions)")
        return SimulatedSequence(out, largest, steps)


def drive_schedule(action: str, n_frames: int, rest_joints: np.ndarray, *, cycles: int = 1, phase: float = 0.0,
                   timestep: float = SIM_TIMESTEP) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The body's motion for a simulated sequence, one pose per step.

    Returns rotations (S, 24, 3), translations (S, 3), the steps (n_frames,) at which the
    frames of `avatarbench.datasets.actions.action_poses` (same arguments) are recorded, and the
    frame rate. Before the first frame: `SETTLE_SECONDS` at rest, `BLEND_SECONDS` easing from
    rest into the first pose, `HOLD_SECONDS` holding it.
    """
    from avatarbench.datasets.actions import ACTION_SECONDS, action_pose_at

    seconds = ACTION_SECONDS[action] * cycles
    if seconds <= 0:
        raise ValueError(f"action {action!r} is not a motion (independent poses); it cannot be simulated")
    frame_dt = seconds / n_frames
    lead = SETTLE_SECONDS + BLEND_SECONDS + HOLD_SECONDS
    first_step = int(round(lead / timestep))
    frame_steps = first_step + np.round(np.arange(n_frames) * frame_dt / timestep).astype(np.int64)
    steps = int(frame_steps[-1]) + 1
    rot = np.zeros((steps, N_PARTS, 3))
    transl = np.zeros((steps, 3))
    first_rot, first_tr = action_pose_at(action, phase, rest_joints)
    blend_start = int(round(SETTLE_SECONDS / timestep))
    blend_end = int(round((SETTLE_SECONDS + BLEND_SECONDS) / timestep))
    for s in range(steps):
        if s < blend_start:
            continue
        if s < blend_end:
            a = (s - blend_start) / (blend_end - blend_start)
            a = a * a * (3 - 2 * a)
            rot[s], transl[s] = a * first_rot, a * first_tr  # along the geodesic from rest
        elif s < first_step:
            rot[s], transl[s] = first_rot, first_tr
        else:
            t = (s - first_step) * timestep
            rot[s], transl[s] = action_pose_at(action, phase + cycles * t / seconds, rest_joints)
    return rot, transl, frame_steps, n_frames / seconds
