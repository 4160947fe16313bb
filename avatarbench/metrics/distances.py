"""Point, vertex and surface distances between meshes: point-to-surface, V2V, V2S, Chamfer.

All distances are Euclidean, in metres, and unsquared unless a name or an ``order=2`` argument
says otherwise. Every function returns per-point values; means and direction averaging are done
by the caller (`DirectionalValues.mean`, or a protocol).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from avatarbench.geometry import Mesh, MeshError, sample_surface

__all__ = [
    "DirectionalValues",
    "SurfaceIndex",
    "point_to_surface",
    "nearest_neighbor",
    "v2v",
    "v2s",
    "chamfer",
    "morton_order",
    "check_points",
    "SurfaceSampleMatch",
    "match_surface_samples",
]

Directions = Literal["both", "a_to_b", "b_to_a"]


@dataclass(frozen=True)
class DirectionalValues:
    """Per-point values of a metric measured from A to B and/or from B to A.

    ``a_to_b`` holds one value per point of A (its distance, squared distance, or cosine to B);
    ``b_to_a`` one per point of B. A direction that was not computed is None.
    """

    a_to_b: np.ndarray | None
    b_to_a: np.ndarray | None

    def directions(self) -> list[np.ndarray]:
        return [d for d in (self.a_to_b, self.b_to_a) if d is not None]

    def mean(self) -> float:
        """Mean of each computed direction, then the average of those means.

        With both directions this is the symmetric ``0.5 * (mean(a_to_b) + mean(b_to_a))`` of
        Occupancy Networks' Chamfer-L1 and normal consistency; with one it is that mean.
        """
        parts = self.directions()
        if not parts:
            raise ValueError("no direction was computed")
        return float(np.mean([p.mean() if p.size else np.nan for p in parts]))


def check_points(points: np.ndarray, name: str = "points") -> np.ndarray:
    """Return ``points`` as a C-contiguous (N, 3) float64 array or raise naming the problem."""
    p = np.ascontiguousarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError(f"{name}: {int((~np.isfinite(p).all(axis=1)).sum())} points are NaN or inf")
    return p


def _spread_bits_10(x: np.ndarray) -> np.ndarray:
    """Insert two zero bits between each of the low 10 bits of ``x`` (uint64)."""
    x = x & np.uint64(0x3FF)
    x = (x | (x << np.uint64(16))) & np.uint64(0x30000FF)
    x = (x | (x << np.uint64(8))) & np.uint64(0x300F00F)
    x = (x | (x << np.uint64(4))) & np.uint64(0x30C30C3)
    x = (x | (x << np.uint64(2))) & np.uint64(0x9249249)
    return x


def morton_order(points: np.ndarray) -> np.ndarray:
    """Permutation that sorts ``points`` (N, 3) along a Z-order (Morton) curve.

    Nearby queries then walk the same branches of a spatial tree one after another, which
    keeps them in cache. The curve is quantised to a 1024^3 grid over the points' bounding
    box (plenty for ordering).
    """
    lo = points.min(axis=0)
    extent = np.maximum(points.max(axis=0) - lo, 1e-12)
    q = ((points - lo) / extent * 1023.0).astype(np.uint64)
    code = (
        _spread_bits_10(q[:, 0])
        | (_spread_bits_10(q[:, 1]) << np.uint64(1))
        | (_spread_bits_10(q[:, 2]) << np.uint64(2))
    )
    return np.argsort(code, kind="stable")


class SurfaceIndex:
    """A libigl AABB tree over a mesh's triangles: build once, query many.

    >>> index = SurfaceIndex(mesh)
    >>> d = index.distance(points)          # (N,) metres
    """

    def __init__(self, mesh: Mesh):
        import igl

        mesh.validate()
        self.mesh = mesh
        self._v = np.ascontiguousarray(mesh.vertices)
        self._f = np.ascontiguousarray(mesh.faces)
        self._tree = igl.AABB()
        self._tree.init(self._v, self._f)

    def closest(
        self, points: np.ndarray, *, spatial_order: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Closest surface point of each query.

        Returns ``squared_distance`` (N,) in m^2, ``face_index`` (N,) and ``closest`` (N, 3).
        ``spatial_order`` sorts the queries along a Morton curve before asking the tree (and
        restores the input order after); it changes speed, never the result.
        """
        p = check_points(points)
        if len(p) == 0:
            return np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros((0, 3))
        if spatial_order and len(p) > 1024:
            perm = morton_order(p)
            sq, fi, cp = self._tree.squared_distance(self._v, self._f, p[perm])
            inv = np.empty_like(perm)
            inv[perm] = np.arange(len(perm))
            return sq[inv], fi[inv], cp[inv]
        return self._tree.squared_distance(self._v, self._f, p)

    def distance(self, points: np.ndarray, *, spatial_order: bool = True) -> np.ndarray:
        """(N,) unsigned Euclidean distance in metres from each point to the surface."""
        sq, _, _ = self.closest(points, spatial_order=spatial_order)
        return np.sqrt(np.maximum(sq, 0.0))


def point_to_surface(points: np.ndarray, mesh: Mesh | SurfaceIndex) -> np.ndarray:
    """Unsigned distance from each point to the triangle surface of ``mesh``.

    ``d_i = min_{x in S} ||p_i - x||_2`` over the union S of the mesh's triangles (faces,
    edges and corners included), computed exactly with libigl's AABB tree in float64.

    Args:
        points: (N, 3) query points in metres.
        mesh: the target surface, or a prebuilt `SurfaceIndex` to reuse across calls.

    Returns:
        (N,) distances in metres, not squared.
    """
    index = mesh if isinstance(mesh, SurfaceIndex) else SurfaceIndex(mesh)
    return index.distance(points)


def nearest_neighbor(
    queries: np.ndarray, reference: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest point of ``reference`` (M, 3) for each of ``queries`` (N, 3) by a KD-tree.

    Returns ``distance`` (N,) in metres (not squared) and ``index`` (N,) into ``reference``.
    """
    from avatarbench.geometry import kd_tree

    q = check_points(queries, "queries")
    r = check_points(reference, "reference")
    if len(r) == 0:
        raise ValueError("reference point set is empty")
    if len(q) == 0:
        return np.zeros(0), np.zeros(0, dtype=np.int64)
    dist, idx = kd_tree(r).query(q, k=1, workers=-1)
    return np.asarray(dist, dtype=np.float64), np.asarray(idx, dtype=np.int64)


def v2v(pred: Mesh, gt: Mesh, *, correspondence: bool = True) -> np.ndarray:
    """Vertex-to-vertex distance of each predicted vertex, in metres (not squared).

    With ``correspondence`` (registered meshes of one topology):
    ``d_i = ||pred_i - gt_i||_2``; the vertex counts must match, else `MeshError`.
    Without: ``d_i = min_j ||pred_i - gt_j||_2`` (nearest ground-truth vertex), the
    reconstruction-to-scan V2V of LVD; swap the arguments for the other direction.

    Returns:
        (V_pred,) distances.
    """
    pred.validate(require_faces=False)
    gt.validate(require_faces=False)
    if correspondence:
        if pred.n_vertices != gt.n_vertices:
            raise MeshError(
                f"v2v with correspondence needs equal vertex counts: {pred.name} has "
                f"{pred.n_vertices}, {gt.name} has {gt.n_vertices} "
                "(use correspondence=False for meshes of different topology)"
            )
        return np.linalg.norm(pred.vertices - gt.vertices, axis=1)
    dist, _ = nearest_neighbor(pred.vertices, gt.vertices)
    return dist


def v2s(source: Mesh, target: Mesh | SurfaceIndex) -> np.ndarray:
    """Vertex-to-surface distance: each vertex of ``source`` to the triangles of ``target``.

    ``d_i = min_{x in S_target} ||source_i - x||_2`` in metres (not squared). LVD reports both
    ``v2s(recon, scan)`` and ``v2s(scan, recon)``; MetaAvatar's point-to-surface is
    ``v2s(gt, pred)``.

    Returns:
        (V_source,) distances.
    """
    source.validate(require_faces=False)
    return point_to_surface(source.vertices, target)


def chamfer(
    a: Mesh,
    b: Mesh,
    *,
    order: Literal[1, 2] = 1,
    directions: Directions = "both",
    on: Literal["vertices", "samples"] = "vertices",
    n_samples: int = 100_000,
    seed: int = 0,
) -> DirectionalValues:
    """Chamfer distance between two meshes' point sets, per point and per direction.

    With P_A, P_B the point sets (the vertices, or ``n_samples`` area-uniform surface samples
    of each mesh drawn with ``seed``; A with ``seed``, B with ``seed + 1``):

    * ``a_to_b[i] = min_j ||a_i - b_j||_2 ** order`` for each a_i in P_A
    * ``b_to_a[j] = min_i ||b_j - a_i||_2 ** order`` for each b_j in P_B

    ``order=1`` gives Euclidean distances (Chamfer-L1 of Occupancy Networks after
    `DirectionalValues.mean`, i.e. ``0.5 * (accuracy + completeness)``); ``order=2`` gives
    squared distances (Chamfer-L2). Units: metres, or m^2 for ``order=2``.

    Args:
        a, b: meshes (e.g. prediction and ground truth).
        order: 1 (distances) or 2 (squared distances).
        directions: which of ``a_to_b`` / ``b_to_a`` to compute; the other is None.
        on: ``"vertices"`` or ``"samples"`` (surface samples, recorded by ``n_samples``, ``seed``).
    """
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order!r}")
    _check_directions(directions)
    if on == "samples":
        return match_surface_samples(a, b, n_samples=n_samples, seed=seed, directions=directions).chamfer(order)
    pa, pb = _point_sets(a, b, on=on)
    a_to_b = b_to_a = None
    if directions in ("both", "a_to_b"):
        a_to_b = nearest_neighbor(pa, pb)[0] ** order
    if directions in ("both", "b_to_a"):
        b_to_a = nearest_neighbor(pb, pa)[0] ** order
    return DirectionalValues(a_to_b, b_to_a)


def _check_directions(directions: str) -> None:
    if directions not in ("both", "a_to_b", "b_to_a"):
        raise ValueError(f"directions must be 'both', 'a_to_b' or 'b_to_a', got {directions!r}")


@dataclass(frozen=True)
class SurfaceSampleMatch:
    """Area-uniform surface samples of meshes A and B, their face normals, and each sample's
    nearest sample on the other mesh (KD-tree; Euclidean distance, not squared).

    Occupancy Networks derives Chamfer and normal consistency from one such match; computing
    it once serves both (`chamfer`, `normal_consistency`). A direction that was not asked for
    has None distances and indices.
    """

    points_a: np.ndarray  # (Na, 3)
    normals_a: np.ndarray  # (Na, 3) unit
    points_b: np.ndarray  # (Nb, 3)
    normals_b: np.ndarray  # (Nb, 3) unit
    distance_a_to_b: np.ndarray | None  # (Na,)
    index_a_to_b: np.ndarray | None  # (Na,) into points_b
    distance_b_to_a: np.ndarray | None  # (Nb,)
    index_b_to_a: np.ndarray | None  # (Nb,) into points_a

    def chamfer(self, order: Literal[1, 2] = 1) -> DirectionalValues:
        """Per-sample nearest distances raised to ``order`` (m, or m^2 for order 2)."""
        return DirectionalValues(
            None if self.distance_a_to_b is None else self.distance_a_to_b**order,
            None if self.distance_b_to_a is None else self.distance_b_to_a**order,
        )

    def normal_consistency(self) -> DirectionalValues:
        """Per-sample ``|n . n_nn|`` with the nearest sample's normal on the other mesh."""
        def agreement(n_self, n_other, index):
            return None if index is None else np.abs(np.einsum("ij,ij->i", n_self, n_other[index]))

        return DirectionalValues(
            agreement(self.normals_a, self.normals_b, self.index_a_to_b),
            agreement(self.normals_b, self.normals_a, self.index_b_to_a),
        )


def match_surface_samples(
    a: Mesh, b: Mesh, *, n_samples: int = 100_000, seed: int = 0, directions: Directions = "both"
) -> SurfaceSampleMatch:
    """Sample ``n_samples`` points on each surface (A with ``seed``, B with ``seed + 1``) and
    match every sample to its nearest sample of the other mesh, in the requested directions."""
    _check_directions(directions)
    a.validate()
    b.validate()
    pa, fa = sample_surface(a, n_samples, seed=seed)
    pb, fb = sample_surface(b, n_samples, seed=seed + 1)
    d_ab = i_ab = d_ba = i_ba = None
    if directions in ("both", "a_to_b"):
        d_ab, i_ab = nearest_neighbor(pa, pb)
    if directions in ("both", "b_to_a"):
        d_ba, i_ba = nearest_neighbor(pb, pa)
    return SurfaceSampleMatch(pa, a.face_normals()[fa], pb, b.face_normals()[fb], d_ab, i_ab, d_ba, i_ba)


def _point_sets(a: Mesh, b: Mesh, *, on: str) -> tuple[np.ndarray, np.ndarray]:
    if on != "vertices":
        raise ValueError(f"on must be 'vertices' or 'samples', got {on!r}")
    a.validate(require_faces=False)
    b.validate(require_faces=False)
    return a.vertices, b.vertices
