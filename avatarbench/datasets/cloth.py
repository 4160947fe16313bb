"""Clothing as per-vertex displacements on the body topology (CAPE's SMPL+D, made here).

A cloth type is a set of garments; each garment covers a region defined by part weights and by
the position of each vertex along its limb (shoulder -> wrist, hip -> ankle), with soft edges,
and has a thickness pushed out along the rest-pose normals. Pose-dependent wrinkles appear on
the compressed side of bending joints (inside of the elbow, back of the knee, front of the hip)
with an amplitude that follows the bend angle, are smoothed over the mesh, and are added in the
canonical pose; the clothed canonical mesh is then posed by the body's own skinning, as CAPE's
clothing is. The result keeps the body's faces: clothed frames are registered and watertight.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse

from avatarbench.datasets.skeleton import part_index
from avatarbench.geometry import Mesh
from avatarbench.metrics.volume import self_intersecting_vertices

__all__ = ["CLOTH_TYPES", "LOOSE_CLOTH_TYPES", "GARMENT_KINDS", "Garment", "ClothLayer", "limb_coordinates"]

MM = 1e-3


@dataclass(frozen=True)
class Garment:
    """A garment's coverage, thickness and fit.

    ``torso``: covers the trunk (pelvis to collars; ``"upper"`` from the hips up, ``"lower"``
    from the waist down, ``"both"``); ``sleeve``/``leg``: how far down the arm (shoulder 0 ->
    wrist 1) or the leg (hip 0 -> ankle 1) it reaches, 0 for none; ``thickness`` in metres.
    ``ease``: metres of slack between the body and the simulated cloth (0: a tight garment
    that follows the body; a few centimetres: a loose one that hangs and swings,
    `avatarbench.datasets.cloth_sim`).
    """

    torso: str
    sleeve: float
    leg: float
    thickness: float
    ease: float = 0.0


# CAPE's cloth types plus two loose ones: a long coat over trousers (standing in for the
# blazer) and `baggy`, an oversized long-sleeved top over wide-legged trousers.
CLOTH_TYPES: dict[str, tuple[Garment, ...]] = {
    "minimal": (Garment("lower", 0.0, 0.12, 3 * MM),),
    "shortshort": (Garment("upper", 0.35, 0.0, 6 * MM), Garment("lower", 0.0, 0.38, 7 * MM)),
    "shortlong": (Garment("upper", 0.35, 0.0, 6 * MM), Garment("lower", 0.0, 1.0, 7 * MM)),
    "longshort": (Garment("upper", 1.0, 0.0, 6 * MM), Garment("lower", 0.0, 0.38, 7 * MM)),
    "longlong": (Garment("upper", 1.0, 0.0, 6 * MM), Garment("lower", 0.0, 1.0, 7 * MM)),
    "coat": (Garment("lower", 0.0, 1.0, 7 * MM), Garment("both", 1.0, 0.5, 20 * MM, ease=25 * MM)),
    "baggy": (Garment("upper", 1.0, 0.0, 8 * MM, ease=25 * MM), Garment("lower", 0.0, 1.0, 8 * MM, ease=30 * MM)),
}
GARMENT_KINDS = {"upper": "top", "lower": "trousers", "both": "coat"}  # a garment's name by its torso coverage
LOOSE_CLOTH_TYPES = tuple(name for name, garments in CLOTH_TYPES.items() if any(g.ease > 0 for g in garments))

MIN_OFFSET, MAX_OFFSET = 3 * MM, 30 * MM
EDGE_WIDTH = 0.04  # soft garment edges, as a fraction of the limb length
WRINKLE_JOINTS = ("left_elbow", "right_elbow", "left_knee", "right_knee", "left_hip", "right_hip")
WRINKLE_AMPLITUDE = 24 * MM  # before smoothing; about 10-15 mm remain at a 90 degree bend
WRINKLE_WAVELENGTH = 0.035
WRINKLE_REACH = 0.12  # metres from the joint


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def limb_coordinates(vertices: np.ndarray, joints: np.ndarray, weights: np.ndarray) -> dict[str, np.ndarray]:
    """Per-vertex position along each limb, 0 at its root joint and 1 at its end joint.

    Returns ``arm`` and ``leg`` (V,) arrays (the side is chosen by the vertex's x sign) and
    ``membership`` masses: the summed skinning weight of the arm parts, the leg parts and the
    trunk. Positions are arc lengths along shoulder -> elbow -> wrist and hip -> knee -> ankle.
    """

    def along(chain: tuple[str, str, str]) -> np.ndarray:
        """Arc-length position along a two-segment chain (e.g. shoulder-elbow-wrist), using
        the nearer segment, so a bent elbow or knee does not skew it."""
        left = vertices[:, 0] >= 0
        out = np.empty(len(vertices))
        for side, sel in (("left", left), ("right", ~left)):
            a, b, c = (joints[part_index(f"{side}_{n}")] for n in chain)
            p = vertices[sel]
            l1, l2 = np.linalg.norm(b - a), np.linalg.norm(c - b)
            t1 = np.clip((p - a) @ (b - a) / l1**2, -np.inf, 1.0)
            t2 = np.clip((p - b) @ (c - b) / l2**2, 0.0, np.inf)
            d1 = np.linalg.norm(p - (a + t1[:, None] * (b - a)), axis=1)
            d2 = np.linalg.norm(p - (b + t2[:, None] * (c - b)), axis=1)
            out[sel] = np.where(d1 <= d2, t1 * l1, l1 + t2 * l2) / (l1 + l2)
        return out

    def mass(names):
        return weights[:, [part_index(n) for n in names]].sum(axis=1)

    sides = ("left", "right")
    return {
        "arm": along(("shoulder", "elbow", "wrist")),
        "leg": along(("hip", "knee", "ankle")),
        "arm_mass": mass([f"{s}_{p}" for s in sides for p in ("shoulder", "elbow", "wrist", "hand")]),
        "leg_mass": mass([f"{s}_{p}" for s in sides for p in ("hip", "knee", "ankle", "foot")]),
        "trunk_mass": mass(["pelvis", "spine1", "spine2", "spine3", "left_collar", "right_collar"]),
    }


def _coverage(g: Garment, limb: dict, heights: np.ndarray, waist: float, hips: float, neckline: float) -> np.ndarray:
    """Soft (V,) coverage of one garment in [0, 1]."""
    cover = np.zeros_like(heights)
    if g.sleeve > 0:
        cover += limb["arm_mass"] * _smoothstep((g.sleeve - limb["arm"]) / EDGE_WIDTH + 0.5)
    if g.leg > 0:
        cover += limb["leg_mass"] * _smoothstep((g.leg - limb["leg"]) / EDGE_WIDTH + 0.5)
    if g.torso in ("upper", "both"):
        # from just below the hip joints up; "both" reaches down the thighs with `leg`
        trunk = _smoothstep((heights - (hips - 0.06)) / 0.03)
    else:
        trunk = np.zeros_like(heights)
    if g.torso in ("lower", "both"):
        trunk = np.maximum(trunk, _smoothstep(((waist + 0.02) - heights) / 0.03))
    cover += limb["trunk_mass"] * trunk
    # nothing covers the neck and head (the rest pose's arms hang below the neckline)
    return np.clip(cover * _smoothstep((neckline - heights) / 0.03), 0.0, 1.0)


CLEARANCE_SHARE = 0.4
NORMAL_SMOOTHING_RADIUS = 0.1  # metres over which the rest normals are averaged


def _clearance(vertices: np.ndarray, normals: np.ndarray, faces: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(V,) free space in front of each vertex: the smaller of the distance along its outward
    normal to the next surface of the body (embree ray) and the distance to the nearest vertex
    of another limb (arm against trunk, leg against leg), which rays along normals miss."""
    from avatarbench.geometry import kd_tree

    from avatarbench.datasets.render import _Scene

    origins = vertices + 1e-4 * normals
    face, t = _Scene(Mesh(vertices, faces)).first_hits(origins, normals)
    clearance = np.where(face >= 0, t + 1e-4, np.inf)
    region = np.zeros(len(vertices), dtype=np.int64)  # 0 trunk and head
    for r, limb in enumerate(("left_arm", "right_arm", "left_leg", "right_leg"), start=1):
        side, kind = limb.split("_")
        parts = ("shoulder", "elbow", "wrist", "hand") if kind == "arm" else ("hip", "knee", "ankle", "foot")
        region[np.isin(weights.argmax(axis=1), [part_index(f"{side}_{p}") for p in parts])] = r
    for r in range(5):
        mine, others = region == r, region != r
        if r == 0:  # the trunk meets the arms, not the legs (hips are continuous with them)
            others = np.isin(region, (1, 2))
        if mine.any() and others.any():
            d, _ = kd_tree(vertices[others]).query(vertices[mine], workers=-1)
            clearance[mine] = np.minimum(clearance[mine], d)
    return clearance


def _uniform_laplacian(faces: np.ndarray, n: int) -> scipy.sparse.csr_matrix:
    """Row-normalised adjacency (mean of neighbours) of the mesh graph."""
    e = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    a = scipy.sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    a = ((a + a.T) > 0).astype(np.float64)
    return scipy.sparse.diags(1.0 / np.maximum(np.asarray(a.sum(axis=1)).ravel(), 1)) @ a


class ClothLayer:
    """The clothing of one subject in one cloth type, on one body shape's rest mesh.

    Built once per subject and cloth type (static thickness and coverage); `displacement`
    adds the pose-dependent wrinkles of a pose.
    """

    def __init__(self, cloth_type: str, rest_vertices: np.ndarray, rest_normals: np.ndarray,
                 joints: np.ndarray, weights: np.ndarray, faces: np.ndarray, seed: int = 0):
        if cloth_type not in CLOTH_TYPES:
            raise KeyError(f"unknown cloth type {cloth_type!r}; known: {', '.join(CLOTH_TYPES)}")
        self.cloth_type = cloth_type
        self.rest_vertices, self.joints = rest_vertices, joints
        self._smooth = _uniform_laplacian(faces, len(rest_vertices))
        # Cloth is pushed out along smoothed normals: in creases (crotch, armpits, gluteal
        # fold) raw normals point at each other and the offset surfaces would cross.
        edges = rest_vertices[faces[:, [0, 1, 2]]] - rest_vertices[faces[:, [1, 2, 0]]]
        mean_edge = float(np.linalg.norm(edges, axis=2).mean())
        # diffusion spreads over ~ edge * sqrt(passes): aim at NORMAL_SMOOTHING_RADIUS on any mesh
        passes = int(min(400, np.ceil((NORMAL_SMOOTHING_RADIUS / mean_edge) ** 2)))
        smoothed = rest_normals
        for _ in range(passes):
            smoothed = self._smooth @ smoothed
        self.normals = smoothed / np.maximum(np.linalg.norm(smoothed, axis=1, keepdims=True), 1e-12)
        limb = limb_coordinates(rest_vertices, joints, weights)
        heights = rest_vertices[:, 1]
        waist, hips = joints[part_index("spine1"), 1], joints[part_index("left_hip"), 1]
        neckline = joints[part_index("neck"), 1] - 0.03
        rng = np.random.default_rng(seed)
        # Low-frequency looseness: +-30% thickness variation, different per subject.
        k = rng.normal(0, 6.0, (3, 3))
        phase = rng.uniform(0, 2 * np.pi, 3)
        loose = 1.0 + 0.1 * np.sin(rest_vertices @ k + phase).sum(axis=1)
        thickness = np.zeros(len(rest_vertices))
        coverage = np.zeros(len(rest_vertices))
        self.garments = CLOTH_TYPES[cloth_type]
        self.garment_coverage = []  # (V,) soft coverage of each garment, in `garments` order
        for g in self.garments:
            c = _coverage(g, limb, heights, waist, hips, neckline)
            self.garment_coverage.append(c)
            thickness = np.maximum(thickness, c * g.thickness)
            coverage = np.maximum(coverage, c)
        self.coverage = coverage
        # Where body parts face each other closely (inner thighs, armpits), two garments
        # thickening towards each other would interpenetrate: cap the offset at a share of
        # the free space in front of each vertex.
        self.clearance = _clearance(rest_vertices, self.normals, faces, weights)
        # a handful of the body model's own vertices sit inside it (e.g. in tight folds):
        # only vertices crossing beyond those count as self-intersection
        self.crossing_at_rest = self_intersecting_vertices(Mesh(rest_vertices, faces))
        full = np.clip(thickness * loose, MIN_OFFSET, MAX_OFFSET)
        # fully covered vertices get a thickness in [MIN_OFFSET, MAX_OFFSET]; edges fade out
        self.thickness = np.where(coverage > 0, full * np.minimum(coverage / 0.99, 1.0), 0.0)

    def fit_to_body(self, faces: np.ndarray, *, shrink: float = 0.75, max_tries: int = 8) -> int:
        """Thin the garment (towards `MIN_OFFSET`) until no vertex of the clothed rest mesh
        crosses its own body; returns the number of thinning steps. Heavier bodies need
        thinner garments where thighs and arms nearly touch."""
        rest_pose = np.zeros((24, 3))
        for step in range(max_tries + 1):
            clothed = Mesh(self.rest_vertices + self.displacement(rest_pose), faces)
            if not (self_intersecting_vertices(clothed) & ~self.crossing_at_rest).any():
                return step
            thick = self.thickness > MIN_OFFSET
            self.thickness[thick] = MIN_OFFSET + shrink * (self.thickness[thick] - MIN_OFFSET)
        return max_tries

    def _smooth_field(self, field: np.ndarray, iterations: int) -> np.ndarray:
        for _ in range(iterations):
            field = 0.5 * field + 0.5 * (self._smooth @ field)
        return field

    def wrinkles(self, rotations: np.ndarray) -> np.ndarray:
        """(V,) outward wrinkle height for a pose (24, 3) axis-angle, before the thickness."""
        from scipy.spatial.transform import Rotation

        height = np.zeros(len(self.rest_vertices))
        for name in WRINKLE_JOINTS:
            j = part_index(name)
            angle = float(np.linalg.norm(rotations[j]))
            if angle < 1e-3:
                continue
            child = {"elbow": "wrist", "knee": "ankle", "hip": "knee"}[name.split("_")[1]]
            joint = self.joints[j]
            bone = self.joints[part_index(f"{name.split('_')[0]}_{child}")] - joint
            bone /= np.linalg.norm(bone)
            moved = Rotation.from_rotvec(rotations[j]).apply(bone)
            toward = moved - (moved @ bone) * bone  # where the bone swings: the compressed side
            if np.linalg.norm(toward) < 1e-6:
                continue  # pure twist: nothing compresses
            toward /= np.linalg.norm(toward)
            rel = self.rest_vertices - joint
            s = rel @ bone  # position along the bone
            radial = np.linalg.norm(rel - s[:, None] * bone, axis=1)
            window = _smoothstep(1 - np.abs(s) / WRINKLE_REACH) * (radial < 0.12)
            side = np.clip(self.normals @ toward, 0.0, None)
            ripple = 0.5 * (1 + np.sin(2 * np.pi * s / WRINKLE_WAVELENGTH))
            amplitude = WRINKLE_AMPLITUDE * min(angle / (np.pi / 2), 1.3)
            height += amplitude * window * side * ripple
        return self._smooth_field(height * self.coverage, 2)

    def garment_owner(self) -> np.ndarray:
        """(V,) int: index into `garments` of the outermost (thickest) garment covering each
        vertex at least half, -1 for bare skin."""
        coverage = np.stack(self.garment_coverage)
        thickness = np.array([g.thickness for g in self.garments])
        covering = coverage >= 0.5
        return np.where(covering.any(axis=0), np.argmax(np.where(covering, thickness[:, None], -1.0), axis=0), -1)

    def _along_normals(self, offset: np.ndarray) -> np.ndarray:
        """(V,) outward offsets capped at `MAX_OFFSET` and a share of the clearance, as (V, 3)."""
        offset = np.minimum(np.minimum(offset, MAX_OFFSET), CLEARANCE_SHARE * self.clearance)
        return offset[:, None] * self.normals

    def static_displacement(self) -> np.ndarray:
        """(V, 3) the garments' thickness alone (no wrinkles), along the rest normals, capped
        like `displacement`: what a vertex outside the simulated cloth pieces keeps."""
        return self._along_normals(self.thickness)

    def displacement(self, rotations: np.ndarray) -> np.ndarray:
        """(V, 3) canonical-pose clothing displacement for a pose: thickness plus wrinkles,
        along the rest normals, capped at `MAX_OFFSET`."""
        return self._along_normals(self.thickness + self.wrinkles(rotations))
