"""Volumetric IoU (exact by mesh booleans, or sampled by winding numbers) and watertight repair.

Exact IoU uses manifold3d's boolean intersection and union. manifold3d trusts its input: on a
mesh that intersects itself it returns wrong volumes without an error, and a mesh made of
several overlapping closed bodies (eyeballs through a face) has its overlap counted twice. So
each mesh's bodies are first united with each other, and the result is accepted only if the
volumes are additive, ``vol(A u B) + vol(A n B) = vol(A) + vol(B)``. Otherwise the caller
chooses: raise, or fall back to sampled IoU with many points, flagged in the result.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from avatarbench.geometry import Mesh, MeshError

__all__ = [
    "IoUResult",
    "iou",
    "inside",
    "mesh_volume",
    "self_overlap_share",
    "self_intersecting_vertices",
    "repair_watertight",
    "ADDITIVITY_RTOL",
    "FALLBACK_POINTS",
]

ADDITIVITY_RTOL = 1e-6
FALLBACK_POINTS = 1_000_000


@dataclass(frozen=True)
class IoUResult:
    """Volumetric IoU of two closed meshes and how it was obtained.

    ``method`` is ``"exact"``, ``"sampled"`` or ``"sampled-fallback"`` (exact was asked for
    but the additivity check failed; ``reason`` says why). Volumes are in m^3 (exact only);
    ``n_points`` and ``seed`` are set when sampling was used.
    """

    iou: float
    method: str
    n_points: int | None = None
    seed: int | None = None
    volume_intersection: float | None = None
    volume_union: float | None = None
    reason: str | None = None


_INSIDE_METHODS = ("auto", "winding", "ray")


def inside(
    mesh: Mesh,
    points: np.ndarray,
    *,
    threshold: float = 0.5,
    method: Literal["auto", "winding", "ray"] = "auto",
) -> np.ndarray:
    """(N,) bool: whether each of ``points`` (N, 3), in metres, is inside ``mesh``.

    ``method`` says how:

    * ``"winding"``: the generalised winding number w (libigl's fast winding number) is
      >= ``threshold``. Defined for any mesh: robust to holes, and a region that a mesh
      intersecting itself covers twice (w = 2) is inside. Its tree is rebuilt on every call.
    * ``"ray"``: the nearest crossing, by embree. Two rays from each point, along a fixed
      direction d and along -d, each find the first triangle they hit; the point is inside
      when it lies behind that triangle (in float64, against the triangle's plane; normals by
      the right-hand rule). On a closed, consistently oriented surface that encloses a
      positive volume and does not intersect itself, w is 0 or 1 everywhere, so this is
      ``w >= threshold`` for any threshold in (0, 1]. A ray is not trusted when it hits within
      1e-3 (barycentric) of an edge or vertex, or within 1e-3 (cosine) of grazing. A point
      within 16 float32 ulps (of the mesh's largest centred coordinate) of a trusted hit's
      plane takes that ray's answer: its float32 copy may lie on the other side of the
      surface, which would mislead the other ray. A point whose two rays disagree, or are
      both untrusted, is cast again along two more direction pairs, and what is left gets the
      winding number. The embree scene (float32, centred on the bounding box) is built on a
      mesh's first query and kept for the 8 meshes queried last. Raises `MeshError` unless
      the mesh is a closed, consistently oriented manifold (each directed edge used once and
      its reverse once, no face repeating a vertex) enclosing a positive volume.
      Self-intersection is not checked: where the mesh passes through itself the nearest
      crossing is not the winding number. It is not ray parity either (trimesh's
      ``contains``), which calls a region covered twice outside: from there every first
      crossing leaves a body, so it is inside, as by the winding number; but a point inside
      one body and outside an overlapping one is called outside when its ray meets the other
      body first.
    * ``"auto"`` (default): ``"ray"`` where that agrees with the winding number by
      construction, up to self-intersection within one connected piece; ``"winding"``
      elsewhere. Rays are used when ``0 < threshold <= 1`` and the mesh is as ``"ray"``
      requires, every connected component enclosing a positive volume and the components'
      bounding boxes pairwise disjoint (not even touching), so that no two bodies can overlap
      or nest: an open mesh, eyeballs through a face, a garment over a body or two
      overlapping spheres in one mesh get the winding number. A connected piece passing
      through itself (an arm through the torso; the feet of the Anny body do, slightly) is not
      looked for up front, which would cost more than the query. It shows when a point's two
      rays are both trusted, far from the surface and disagree, which cannot happen on a
      surface that does not intersect itself: then the whole query is answered by the
      winding number, and so is every later query on that mesh. A query none of whose points
      witnesses the self-intersection keeps the nearest-crossing answers. Callers that need
      the winding number itself (`self_intersecting_vertices`) ask for ``"winding"``.

    Agreement: the ray and winding answers differ only within float precision of the
    surface. On 100k points uniform in the bounding box of icospheres of 5k to 328k faces and
    of the 27k- and 107k-face bodies of ``avatarbench bench metrics``, none differ. On points
    within ~1e-5 m of an icosphere (Gaussian offsets of surface samples), 2 to 4 in 10,000
    differ, and each time the ray's answer is the right one (the sign of the exact signed
    distance and of libigl's exact winding number): the fast winding number misjudges some
    points within ~1e-8 m of a face. A point exactly on the surface may get either answer
    from either test.
    """
    if method not in _INSIDE_METHODS:
        raise ValueError(f"method must be one of {', '.join(map(repr, _INSIDE_METHODS))}; "
                         f"got {method!r}")
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    if method == "winding":
        return _winding_inside(mesh.vertices, mesh.faces, p, threshold)
    if method == "ray":
        if not 0.0 < threshold <= 1.0:
            raise ValueError(f"method='ray' answers winding number >= threshold for "
                             f"0 < threshold <= 1 only, got threshold={threshold!r} "
                             "(use method='winding')")
        not_closed, _ = _ray_eligibility(mesh)
        if not_closed:
            raise MeshError(f"{mesh.name}: method='ray' needs a closed, consistently oriented "
                            f"manifold enclosing a positive volume: {not_closed} "
                            "(use method='winding')")
        return _RayInside.of(mesh).query(p, threshold, strict=False)
    if _auto_method(mesh, threshold) == "ray":
        result = _RayInside.of(mesh).query(p, threshold, strict=True)
        if result is not None:
            return result
    return _winding_inside(mesh.vertices, mesh.faces, p, threshold)


def _auto_method(mesh: Mesh, threshold: float = 0.5) -> Literal["ray", "winding"]:
    """The test that ``method="auto"`` of `inside` uses on ``mesh`` now (see there)."""
    if not 0.0 < threshold <= 1.0 or any(_ray_eligibility(mesh)):
        return "winding"
    return "winding" if mesh.__dict__.get("_inside_self_intersects") else "ray"


def _winding_inside(vertices: np.ndarray, faces: np.ndarray, p: np.ndarray,
                    threshold: float) -> np.ndarray:
    import igl

    if len(p) == 0:
        return np.zeros(0, dtype=bool)
    w = igl.fast_winding_number(
        np.ascontiguousarray(vertices),
        np.ascontiguousarray(faces),
        np.ascontiguousarray(p, dtype=np.float64),
    )
    return w >= threshold


def _ray_eligibility(mesh: Mesh) -> tuple[str | None, str | None]:
    """Why ``mesh`` may not be ray cast by `inside`: (a reason for ``"ray"`` and ``"auto"``, a
    further reason for ``"auto"``), None where there is none. O(F log F): 0.03 s for 82k faces,
    0.16 s for 328k on two busy cores; cached on the mesh (its arrays are immutable)."""
    cache = mesh.__dict__
    if "_inside_ray_eligibility" not in cache:
        cache["_inside_ray_eligibility"] = _check_ray_eligibility(mesh)
    return cache["_inside_ray_eligibility"]


def _check_ray_eligibility(mesh: Mesh) -> tuple[str | None, str | None]:
    try:
        mesh.check_content()  # empty, non-finite, indices out of range
    except MeshError as exc:
        return str(exc), None
    f, nv = mesh.faces, mesh.n_vertices
    if ((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])).any():
        return "a face repeats a vertex", None
    a, b = f.ravel(), f[:, [1, 2, 0]].ravel()
    # one sort: 2 * (undirected edge key) + direction; closed and consistently oriented means
    # every undirected edge comes once in each direction, i.e. the keys pair up as (2e, 2e + 1)
    key = np.sort(np.minimum(a, b) * (2 * nv) + 2 * np.maximum(a, b) + (a > b))
    if len(key) % 2 or not ((key[0::2] % 2 == 0).all() and (key[1::2] == key[0::2] + 1).all()):
        report = mesh.validate()
        if report.n_boundary_edges or report.n_nonmanifold_edges:
            return (f"{report.n_boundary_edges} boundary edges (holes), "
                    f"{report.n_nonmanifold_edges} edges used by more than two faces"), None
        return "neighbouring faces are oriented oppositely", None
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    ends = (np.concatenate([f[:, 0], f[:, 1]]), np.concatenate([f[:, 1], f[:, 2]]))  # span faces
    graph = csr_matrix((np.ones(2 * len(f), np.int8), ends), shape=(nv, nv))
    _, label = connected_components(graph, directed=False)
    used, comp = np.unique(label[f[:, 0]], return_inverse=True)  # the components with faces
    (ax, ay, az), (bx, by, bz), (cx, cy, cz) = _corners(mesh.vertices - _box_centre(mesh), f)
    vol = np.bincount(comp.ravel(), ax * (by * cz - bz * cy) - ay * (bx * cz - bz * cx)
                      + az * (bx * cy - by * cx)) / 6.0
    if vol.sum() <= 0:
        return f"the enclosed volume is {vol.sum():.3g} m^3 (faces point inwards?)", None
    if (vol <= 0).any():
        return None, f"{int((vol <= 0).sum())} of {len(used)} components enclose no positive volume"
    if len(used) > 2000:
        return None, f"{len(used)} components (too many to check their bounding boxes)"
    if len(used) > 1:
        keep = np.zeros(nv, dtype=bool)
        keep[a] = True  # vertices of faces; each used component has some
        order = np.argsort(label[keep], kind="stable")
        group, v = label[keep][order], mesh.vertices[keep][order]
        start = np.flatnonzero(np.r_[True, group[1:] != group[:-1]])
        lo, hi = np.minimum.reduceat(v, start), np.maximum.reduceat(v, start)
        overlap = ((lo[:, None] <= hi[None]) & (lo[None] <= hi[:, None])).all(axis=2)
        np.fill_diagonal(overlap, False)
        if overlap.any():
            return None, "the bounding boxes of two components overlap (bodies may overlap or nest)"
    return None, None


def _box_centre(mesh: Mesh) -> np.ndarray:
    return 0.5 * (mesh.vertices.min(axis=0) + mesh.vertices.max(axis=0))


def _corners(v: np.ndarray, faces: np.ndarray) -> list[list[np.ndarray]]:
    """The x, y, z (F,) of each face's three corners, as ``[corner][axis]``: nine 1-d gathers
    are several times faster than ``v[faces]`` with ``np.cross``."""
    columns = [np.ascontiguousarray(v[:, k]) for k in range(3)]
    return [[col[faces[:, corner]] for col in columns] for corner in range(3)]


# Three pairs of ray directions, far apart and along no axis or diagonal (rays along axes hit
# the edges of axis-aligned meshes exactly).
_RAY_DIRECTIONS = np.array([[0.5398, 0.6917, 0.4799],
                            [-0.8127, 0.1349, 0.5668],
                            [0.2013, -0.7339, 0.6487]])
_RAY_DIRECTIONS /= np.linalg.norm(_RAY_DIRECTIONS, axis=1, keepdims=True)
_EDGE_MARGIN = 1e-3  # barycentric: a hit closer to an edge is not trusted
_MIN_COSINE = 1e-3  # a hit more grazing than this is not trusted
_NEAR_ULPS = 16  # a point this many float32 ulps (of the largest coordinate) from the plane is near
_RAY_CHUNK = 16_384
_RAY_CACHE_SIZE = 8  # scenes kept, most recently used first: about 250 bytes per face each
_RAY_CACHE: dict = {}  # id(mesh) -> (weak reference to the mesh, _RayInside), oldest use first


class _RayInside:
    """An embree scene of a closed mesh (float32, centred on its bounding box) with float64
    face planes, answering the nearest-crossing inside test of `inside`. `of` keeps those of
    the last `_RAY_CACHE_SIZE` meshes queried (while they live), so repeated queries on a mesh
    build it once and a long sequence of meshes does not hold one scene each."""

    def __init__(self, mesh: Mesh):
        from embreex import mesh_construction, rtcore_scene

        from avatarbench.datasets.render import _embree_device

        self.vertices, self.faces = mesh.vertices, mesh.faces  # for points no ray pair settles
        self.lo, self.hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
        self.centre = _box_centre(mesh)
        v = mesh.vertices - self.centre
        self.scene = rtcore_scene.EmbreeScene(_embree_device())
        mesh_construction.TriangleMesh(self.scene, v.astype(np.float32),
                                       mesh.faces.astype(np.int32))
        # embreex commits on the first query; do it now, before queries run in threads
        self.scene.run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32))
        (ax, ay, az), (bx, by, bz), (cx, cy, cz) = _corners(v, mesh.faces)
        ux, uy, uz, wx, wy, wz = bx - ax, by - ay, bz - az, cx - ax, cy - ay, cz - az
        n = np.stack([uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx], axis=1)
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        self.normals = np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)  # 0: degenerate
        self.offsets = self.normals[:, 0] * ax + self.normals[:, 1] * ay + self.normals[:, 2] * az
        scale = max(float(np.abs(v).max()), 1e-30)
        self.near = _NEAR_ULPS * float(np.finfo(np.float32).eps) * scale
        self.mesh_flags = mesh.__dict__  # "_inside_self_intersects" is set there on a witness
        self.last_counts = (0, 0, 0, 0)  # last query: points cast, 2nd pair, 3rd pair, winding

    @classmethod
    def of(cls, mesh: Mesh) -> "_RayInside":
        import weakref

        key = id(mesh)
        entry = _RAY_CACHE.pop(key, None)
        if entry is None or entry[0]() is not mesh:
            # the callback runs when the mesh is freed, before its id can be reused
            entry = (weakref.ref(mesh, lambda _, key=key: _RAY_CACHE.pop(key, None)), cls(mesh))
        _RAY_CACHE[key] = entry  # now the most recent
        while len(_RAY_CACHE) > _RAY_CACHE_SIZE:
            _RAY_CACHE.pop(next(iter(_RAY_CACHE)))
        return entry[1]

    @staticmethod
    def cached(mesh: Mesh) -> "_RayInside | None":
        entry = _RAY_CACHE.get(id(mesh))
        return entry[1] if entry is not None and entry[0]() is mesh else None

    def _ray(self, o32: np.ndarray, pc: np.ndarray, d: np.ndarray):
        hit = self.scene.run(o32, d.astype(np.float32)[None], output=1)
        face = hit["primID"]
        is_hit = face >= 0
        face = np.where(is_hit, face, 0)
        n = self.normals[face]
        side = np.einsum("ij,ij->i", n, pc) - self.offsets[face]
        u, v = hit["u"], hit["v"]
        margin = np.minimum(np.minimum(u, v), 1.0 - u - v)
        bad = is_hit & ((margin < _EDGE_MARGIN) | (np.abs(n @ d) < _MIN_COSINE))
        near = is_hit & (np.abs(side) < self.near)
        return is_hit & (side <= 0.0), bad, near

    def _pair(self, pc: np.ndarray, d: np.ndarray):
        """Answer, unresolved and witness (both rays trusted, far from the surface, and
        disagreeing: impossible on a surface that does not intersect itself) per point."""
        o32 = pc.astype(np.float32)
        a1, bad1, near1 = self._ray(o32, pc, d)
        a2, bad2, near2 = self._ray(o32, pc, -d)
        n1, n2 = near1 & ~bad1, near2 & ~bad2
        far = ~n1 & ~n2
        witness = far & ~bad1 & ~bad2 & (a1 != a2)
        unresolved = ((near1 & bad1) | (near2 & bad2) | (n1 & n2 & (a1 != a2))
                      | (far & bad1 & bad2) | witness)
        return np.where(n1 | (far & ~bad1), a1, a2), unresolved, witness

    def query(self, p: np.ndarray, threshold: float, *, strict: bool) -> np.ndarray | None:
        """`inside` by rays; None when ``strict`` and a point witnesses self-intersection
        (the mesh is then flagged, and ``"auto"`` uses the winding number from then on)."""
        result = np.zeros(len(p), dtype=bool)
        # outside the bounding box (or not finite): outside, as the winding number says
        todo = np.flatnonzero(((p >= self.lo) & (p <= self.hi)).all(axis=1))
        counts = []
        for d in _RAY_DIRECTIONS:
            counts.append(len(todo))
            if len(todo) == 0:
                break
            pc = p[todo] - self.centre
            answer, unresolved, witness = self._pair_chunked(pc, d)
            if strict and witness.any():
                self.mesh_flags["_inside_self_intersects"] = True
                return None
            result[todo] = answer
            todo = todo[unresolved]
        if len(todo):  # trusted by no pair of rays: rare (a point on an edge, say)
            result[todo] = _winding_inside(self.vertices, self.faces, p[todo], threshold)
        self.last_counts = tuple(counts + [0] * (3 - len(counts)) + [len(todo)])
        return result

    def _pair_chunked(self, pc: np.ndarray, d: np.ndarray):
        n_threads, pool = _ray_workers()
        if n_threads == 1 or len(pc) < 2 * _RAY_CHUNK:
            return self._pair(pc, d)
        # embreex releases the GIL while it casts: one chunk per thread
        parts = list(pool.map(lambda c: self._pair(c, d), np.array_split(pc, n_threads)))
        return tuple(np.concatenate(x) for x in zip(*parts))


_RAY_POOLS: dict = {}  # process id -> (threads, pool)


def _ray_workers():
    """(threads, pool): one thread per usable core, at most 8; no pool on a single core.
    One per process: a forked child gets its own (the parent's threads are not in it)."""
    import os
    from concurrent.futures import ThreadPoolExecutor

    pid = os.getpid()
    if pid not in _RAY_POOLS:
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        n = min(n or 1, 8)
        pool = ThreadPoolExecutor(n, thread_name_prefix="avatarbench-rays") if n > 1 else None
        _RAY_POOLS[pid] = n, pool
    return _RAY_POOLS[pid]


def mesh_volume(mesh: Mesh) -> float:
    """Signed enclosed volume in m^3 by the divergence theorem (positive for outward faces)."""
    t = mesh.triangles()
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def self_intersecting_vertices(mesh: Mesh, *, offset: float = 1e-4) -> np.ndarray:
    """(V,) bool: vertices where the surface passes through itself.

    On a closed mesh that does not intersect itself, a point ``offset`` metres outside a
    vertex (along its normal) has winding number ~0 and a point just inside ~1. A vertex
    buried in another part of the body has >= 1 outside it; a vertex on an inverted fold has
    < 0.5 inside it. Fast (two fast-winding-number queries per vertex, ~20 ms for 13k
    vertices), so usable per frame; crossings that move no vertex off its side escape it,
    which `self_overlap_share` (exact, ~1 s) does not.
    """
    mesh.validate()
    step = offset * mesh.vertex_normals()
    # one query for both probe sets: the winding-number tree is built once. The winding number
    # itself, never rays: these probes are where a mesh intersecting itself is told apart
    probes = inside(mesh, np.concatenate([mesh.vertices + step, mesh.vertices - step]),
                    method="winding")
    return probes[: mesh.n_vertices] | ~probes[mesh.n_vertices :]


def self_overlap_share(mesh: Mesh) -> float:
    """Share of a closed mesh's volume that it covers twice (where it intersects itself).

    The divergence-theorem volume counts a doubly covered region twice; manifold3d's union of
    the mesh with itself resolves the overlap, so ``(vol(A) - vol(A u A)) / vol(A)`` is the
    doubled share (and, in absolute value, the share of inverted folds): about 1e-7 (round-off)
    for a mesh that does not intersect itself.
    """
    m = _to_manifold(mesh)
    volume = m.volume()
    # folds (inverted regions) make the union larger than the signed volume: count both
    return float(abs(volume - (m + m).volume()) / volume) if volume > 0 else 0.0


def _to_manifold(mesh: Mesh):
    import manifold3d

    m = manifold3d.Manifold(
        manifold3d.Mesh64(
            # nanobind wants writable arrays; Mesh arrays are read-only, so copy.
            vert_properties=np.array(mesh.vertices, dtype=np.float64, order="C"),
            tri_verts=np.array(mesh.faces, dtype=np.uint64, order="C"),
        )
    )
    status = m.status()
    if status != manifold3d.Error.NoError:
        raise MeshError(
            f"{mesh.name}: not a closed oriented 2-manifold ({status.name}); exact IoU needs "
            "a watertight mesh (see avatarbench.metrics.volume.repair_watertight for raw scans)"
        )
    if mesh_volume(mesh) < 0:
        raise MeshError(f"{mesh.name}: faces are oriented inwards (negative volume)")
    return m


def _self_union(m):
    """Unite a manifold's disconnected bodies, so overlapping bodies are counted once."""
    import manifold3d

    parts = m.decompose()
    if len(parts) <= 1:
        return m
    return manifold3d.Manifold.batch_boolean(parts, manifold3d.OpType.Add)


def _sampled_iou(a: Mesh, b: Mesh, n_points: int, padding: float, seed: int,
                 domain: str = "union-box", inside_method: str = "auto") -> float:
    """Sampled IoU of ``a`` (prediction) and ``b`` (ground truth) over ``domain``; see `iou`."""
    if domain == "union-box":
        lo = np.minimum(a.vertices.min(axis=0), b.vertices.min(axis=0))
        hi = np.maximum(a.vertices.max(axis=0), b.vertices.max(axis=0))
        centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * (1.0 + padding)
    else:  # "gt-cube": depends on the ground truth only, as Occupancy Networks' IoU points do
        lo, hi = b.vertices.min(axis=0), b.vertices.max(axis=0)
        centre, half = 0.5 * (lo + hi), np.full(3, 0.5 * float(np.max(hi - lo)) * (1.0 + padding))
    rng = np.random.default_rng(seed)
    points = centre + half * rng.uniform(-1.0, 1.0, size=(n_points, 3))
    in_a, in_b = inside(a, points, method=inside_method), inside(b, points, method=inside_method)
    union = np.count_nonzero(in_a | in_b)
    return float(np.count_nonzero(in_a & in_b) / union) if union else 0.0


def iou(
    pred: Mesh,
    gt: Mesh,
    *,
    method: Literal["exact", "sampled"] = "exact",
    n_points: int = 100_000,
    domain: Literal["union-box", "gt-cube"] = "union-box",
    padding: float = 0.1,
    seed: int = 0,
    on_failure: Literal["fallback", "raise"] = "fallback",
) -> IoUResult:
    """Volumetric intersection over union ``|P n G| / |P u G|`` of two closed meshes.

    ``method="sampled"``: ``n_points`` points x_k uniform in a box D, drawn with ``seed``; a
    point is inside a mesh when its winding number is >= 0.5 (`inside`: embree rays on a clean
    closed mesh, which give the same answer, libigl's fast winding number otherwise), and
    ``iou = #{x_k in P n G} / #{x_k in P u G}`` (0 when no point is in either), an estimate of
    ``|P n G n D| / |P u G n D|`` whose standard deviation is about
    ``sqrt(iou (1 - iou) / n_union)``. With ``lo``, ``hi`` (3,) bounding-box corners in
    metres, D is chosen by ``domain``:

    * ``"union-box"``: the bounding box of both meshes scaled about its centre by
      ``1 + padding``: ``D = c +- (1 + padding) (hi_PuG - lo_PuG) / 2``, ``c`` its centre. It
      contains both meshes, so the estimate is of the true IoU.
    * ``"gt-cube"`` (Occupancy Networks): the axis-aligned cube of side
      ``s = (1 + padding) * max(hi_G - lo_G)`` centred on the ground truth's bounding-box
      centre ``c_G = (lo_G + hi_G) / 2``: with ``padding=0.1`` the cube of side 1.1 in which
      Occupancy Networks draws its IoU points after scaling the ground truth's longest
      bounding-box side to 1. It does not depend on the prediction: a predicted part outside
      it is ignored, so this is IoU restricted to the cube, not the true IoU.

    ``method="exact"``: volumes of manifold3d's boolean intersection and union after uniting
    each mesh's own bodies; accepted only if ``vol(P u G) + vol(P n G)`` equals
    ``vol(P) + vol(G)`` to `ADDITIVITY_RTOL`. When it does not (a self-intersecting mesh), or
    a mesh is not a closed manifold, ``on_failure="fallback"`` returns sampled IoU with
    `FALLBACK_POINTS` points in the union box, inside by fast winding number
    (``method="sampled-fallback"``; it estimates the same, unrestricted IoU); ``"raise"`` raises `MeshError`. Exact IoU is over all of
    space, so it takes only ``domain="union-box"``.

    Args:
        pred, gt: closed meshes, vertices (V, 3) in metres.
        padding: relative growth of the sampling box, >= 0 (unitless).

    Returns:
        `IoUResult`, IoU unitless in [0, 1], higher is better.
    """
    pred.validate()
    gt.validate()
    if domain not in ("union-box", "gt-cube"):
        raise ValueError(f"domain must be 'union-box' or 'gt-cube', got {domain!r}")
    if not (np.isfinite(padding) and padding >= 0):
        raise ValueError(f"padding must be a finite number >= 0, got {padding!r}")
    if method == "sampled":
        if n_points <= 0:
            raise ValueError(f"n_points must be positive, got {n_points}")
        return IoUResult(_sampled_iou(pred, gt, n_points, padding, seed, domain), "sampled", n_points, seed)
    if method != "exact":
        raise ValueError(f"method must be 'exact' or 'sampled', got {method!r}")
    if domain != "union-box":
        raise ValueError(f"domain={domain!r} restricts sampled IoU to a box; exact IoU is over all "
                         "of space (use method='sampled' for a restricted domain)")
    try:
        result = _exact_iou(pred, gt)
    except MeshError as exc:
        if on_failure == "raise":
            raise
        # the booleans failed, most often on a mesh that crosses itself: winding numbers there
        value = _sampled_iou(pred, gt, FALLBACK_POINTS, padding, seed, inside_method="winding")
        return IoUResult(value, "sampled-fallback", FALLBACK_POINTS, seed, reason=str(exc))
    return result


def _exact_iou(pred: Mesh, gt: Mesh) -> IoUResult:
    a = _self_union(_to_manifold(pred))
    b = _self_union(_to_manifold(gt))
    va, vb = a.volume(), b.volume()
    vi, vu = (a ^ b).volume(), (a + b).volume()
    scale = max(va + vb, np.finfo(float).tiny)
    if abs(vu + vi - va - vb) > ADDITIVITY_RTOL * scale:
        raise MeshError(
            f"exact IoU of {pred.name} and {gt.name}: volumes are not additive "
            f"(|A u B| + |A n B| - |A| - |B| = {vu + vi - va - vb:.3e} m^3, relative "
            f"{(vu + vi - va - vb) / scale:.1e}); a mesh probably intersects itself"
        )
    if vu <= 0:
        raise MeshError(f"exact IoU of {pred.name} and {gt.name}: union has no volume")
    return IoUResult(vi / vu, "exact", volume_intersection=vi, volume_union=vu)


def repair_watertight(mesh: Mesh, *, edge_length_fac: float = 0.05, epsilon: float = 1e-3) -> Mesh:
    """Rebuild a closed, outward-oriented surface for a raw scan with fTetWild (pytetwild).

    An explicit, slow step (about 25 s for a full body mesh on two cores), never applied
    silently by the metrics: it tetrahedralises the input within an envelope of ``epsilon``
    times the bounding-box diagonal and returns the boundary of the tetrahedral mesh. The
    output is not guaranteed manifold where separate parts touch; check the report of
    `Mesh.validate` before using it for exact IoU. Vertex order and count change.
    """
    import os
    import tempfile

    import pytetwild

    mesh.validate()
    cwd = os.getcwd()
    with tempfile.TemporaryDirectory(prefix="avatarbench-tetwild-") as scratch:
        os.chdir(scratch)  # fTetWild writes __tracked_surface.stl into the working directory
        try:
            tv, tt = pytetwild.tetrahedralize(
                np.array(mesh.vertices, dtype=np.float64, order="C"),
                np.array(mesh.faces, dtype=np.uint32, order="C"),
                edge_length_fac=edge_length_fac,
                epsilon=epsilon,
                quiet=True,
            )
        finally:
            os.chdir(cwd)
    tt = np.asarray(tt, dtype=np.int64)
    if len(tt) == 0:
        raise MeshError(f"{mesh.name}: tetrahedralisation produced no cells")
    # Each tet's four faces, each listed with the vertex opposite to it.
    local = np.array([[1, 2, 3, 0], [0, 3, 2, 1], [0, 1, 3, 2], [0, 2, 1, 3]])
    faces = tt[:, local[:, :3]].reshape(-1, 3)
    opposite = tt[:, local[:, 3]].reshape(-1)
    key = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    boundary = counts[inverse.ravel()] == 1
    faces, opposite = faces[boundary], opposite[boundary]
    # Orient each boundary face away from the tet's fourth vertex.
    p = tv[faces]
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    flip = np.einsum("ij,ij->i", normal, tv[opposite] - p[:, 0]) > 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    used, remap = np.unique(faces, return_inverse=True)
    return Mesh(tv[used], remap.reshape(-1, 3), name=f"{mesh.name} (repaired)")
