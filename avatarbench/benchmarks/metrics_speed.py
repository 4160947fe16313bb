"""`avatarbench bench metrics`: our metric kernels against named peers, in one run.

On the same meshes (a human body of ~13k vertices from Anny, a 4x subdivision of it, and a
smoothly perturbed copy as the prediction) and the same 100k near-surface queries, it times:

* point-to-surface: `SurfaceIndex` (libigl AABB, Morton-ordered queries) vs the same without
  ordering, vs `trimesh.proximity.closest_point`, and vs scipy's KD-tree nearest *vertex* (the
  inexact shortcut some evaluation scripts take);
* inside tests for sampled IoU, on icospheres of 5k / 20k / 82k / 328k faces and both body
  meshes with 100k points uniform in the bounding box: `inside` (``method="auto"``: embree's
  nearest crossing on these closed meshes, scene cached on the mesh) vs
  `trimesh.Trimesh.contains` (embree ray parity, intersector cached on the Trimesh) and vs the
  fast winding number (``method="winding"``, libigl); the same with the per-mesh setup
  included (a fresh mesh each run); and how often each agrees with the winding number
  (``--quick``: the sphere and its subdivision only, 20k points);
* whole protocols: `evaluate` under each protocol on the body pair, and exact vs sampled IoU;
* a MetaAvatar depth frame (250 x 250 render, kornia unprojection, 5000 points with normals):
  the numpy rasteriser vs embree ray casting (scene build included: every frame is a new mesh).

It prints medians over ``repeats`` runs, points per second and our speed-up over each peer.
"""
from __future__ import annotations

import os
import platform
import statistics
import sys
import time

import numpy as np

from avatarbench.geometry import Mesh, icosphere, sample_surface


def _median_seconds(fn, repeats: int, warm_up: bool = True) -> float:
    if warm_up:
        fn()  # imports, first-touch allocations
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def anny_rest_body() -> Mesh:
    """Anny's default adult in its rest A-pose (13,348 vertices), SMPL frame, in metres."""
    from avatarbench.datasets.anny_body import AnnyBody

    body = AnnyBody()
    return Mesh(body.rest_vertices(body.default_shape())[0].numpy(), body.faces, name="anny body")


def smooth_perturbation(mesh: Mesh, amplitude: float = 0.005) -> Mesh:
    """A plausible 'prediction': the surface moved along its normals by a smooth field of
    up to ``amplitude`` metres plus a 3 mm shift. (Per-vertex noise would instead make the two
    surfaces cross everywhere, a worst case for mesh booleans that no method produces.)"""
    v = mesh.vertices
    field = amplitude * np.sin(10.0 * v[:, 1:2]) * np.cos(7.0 * v[:, 0:1])
    return mesh.with_vertices(v + field * mesh.vertex_normals() + [0.003, 0.0, 0.0], name="perturbed")


def _subdivide(mesh: Mesh) -> Mesh:
    import trimesh

    v, f = trimesh.remesh.subdivide(mesh.vertices, mesh.faces)
    return Mesh(v, f, name=f"{mesh.name} subdivided")


def main(repeats: int = 5, quick: bool = False, out=sys.stdout) -> int:
    import trimesh

    from avatarbench.metrics.distances import SurfaceIndex, nearest_neighbor
    from avatarbench.metrics.protocols import PROTOCOLS, evaluate
    from avatarbench.metrics.volume import iou

    rng = np.random.default_rng(0)
    n_queries = 20_000 if quick else 100_000
    body = icosphere(0.5, 4) if quick else anny_rest_body()
    meshes = [body, _subdivide(body)]
    pred = smooth_perturbation(body)

    print(f"avatarbench bench metrics: python {platform.python_version()}, {os.cpu_count()} CPUs, "
          f"{platform.processor() or platform.machine()}; median of {repeats} runs; "
          f"{n_queries} queries", file=out)
    rows: list[tuple[str, str, float, float | None, str]] = []  # case, impl, seconds, pts/s, peer

    def record(case, impl, seconds, n=None, peer=""):
        rows.append((case, impl, seconds, (n / seconds) if n else None, peer))

    for mesh in meshes:
        label = f"p2s {mesh.n_faces // 1000}k faces"
        pts, _ = sample_surface(mesh, n_queries, seed=1)
        queries = (pts + rng.normal(0, 0.01, pts.shape))[rng.permutation(n_queries)]
        index = SurfaceIndex(mesh)
        tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
        record(label, "avatarbench SurfaceIndex", _median_seconds(lambda: index.distance(queries), repeats), n_queries)
        record(label, "avatarbench unordered", _median_seconds(
            lambda: index.distance(queries, spatial_order=False), repeats), n_queries, "peer")
        record(label, "avatarbench incl. tree build", _median_seconds(
            lambda: SurfaceIndex(mesh).distance(queries), repeats), n_queries)
        record(label, "trimesh closest_point", _median_seconds(
            lambda: trimesh.proximity.closest_point(tm, queries), max(1, repeats // 2)), n_queries, "peer")
        record(label, "scipy nearest vertex (inexact)", _median_seconds(
            lambda: nearest_neighbor(queries, mesh.vertices), repeats), n_queries, "peer")

    spheres = [] if quick else [icosphere(0.5, s) for s in (4, 5, 6, 7)]  # quick: body is one
    agreement = [_time_inside(m, rng.uniform(*m.bounds(), size=(n_queries, 3)), repeats, record)
                 for m in spheres + meshes]

    for name in PROTOCOLS:  # registration protocols add two vertex means to lvd-v1: not timed
        if not PROTOCOLS[name].needs_body:
            record(f"evaluate {body.n_vertices // 1000}k-vertex pair", name,
                   _median_seconds(lambda: evaluate(pred, body, name), repeats))
    record("iou body pair", "exact (manifold3d)", _median_seconds(lambda: iou(pred, body), repeats))
    record("iou body pair", "sampled 100k", _median_seconds(
        lambda: iou(pred, body, method="sampled", n_points=100_000), repeats), None, "peer")

    from avatarbench.datasets.render import depth_frame, metaavatar_camera

    cam = metaavatar_camera(body, view_index=1)
    label = f"depth frame {body.n_faces // 1000}k faces"
    record(label, "avatarbench rasteriser", _median_seconds(lambda: depth_frame(body, cam), repeats), 1)
    record(label, "embree ray casting", _median_seconds(
        lambda: depth_frame(body, cam, renderer="embree"), repeats), 1, "peer")

    _print_table(rows, out)
    print("points/s of a depth frame row: frames per second", file=out)
    _print_agreement(agreement, n_queries, out)
    return 0


def _time_inside(mesh: Mesh, points: np.ndarray, repeats: int, record) -> tuple:
    """Time `inside` against trimesh's `contains` on ``points``; return the agreement row."""
    import trimesh

    from avatarbench.metrics.volume import _auto_method, _RayInside, inside

    label = f"inside {round(mesh.n_faces / 1000)}k faces"
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    n = len(points)
    record(label, "avatarbench inside (auto)", _median_seconds(
        lambda: inside(mesh, points), repeats), n)
    record(label, "trimesh contains", _median_seconds(
        lambda: tm.contains(points), repeats), n, "peer")
    record(label, "avatarbench winding number", _median_seconds(
        lambda: inside(mesh, points, method="winding"), repeats), n, "peer")
    v, f = mesh.vertices, mesh.faces
    record(label + " +setup", "avatarbench inside (auto)", _median_seconds(
        lambda: inside(Mesh(v, f), points), repeats), n)
    record(label + " +setup", "trimesh contains", _median_seconds(
        lambda: trimesh.Trimesh(v, f, process=False).contains(points), repeats), n, "peer")
    ours, theirs = inside(mesh, points), tm.contains(points)
    winding = inside(mesh, points, method="winding")
    rays = _RayInside.cached(mesh)
    counts = rays.last_counts if rays is not None and _auto_method(mesh) == "ray" else None
    return (label, _auto_method(mesh), int(np.count_nonzero(ours != winding)),
            int(np.count_nonzero(theirs != winding)), counts)


def _print_agreement(agreement, n_queries: int, out) -> None:
    print(f"\ninside tests against the winding number on {n_queries} points uniform in the "
          "bounding box. auto: the test method='auto' used; differ: answers unlike the winding "
          "number's; recast: points cast again along a 2nd / 3rd pair of directions; winding: "
          "points no pair of rays settled", file=out)
    header = (f"{'case':<28} {'auto':>8} {'ours differ':>12} {'agree':>9} {'trimesh differ':>15} "
              f"{'recast':>12} {'winding':>8}")
    print(header, file=out)
    print("-" * len(header), file=out)
    for label, method, ours, theirs, counts in agreement:
        recast = f"{counts[1]} / {counts[2]}" if counts else "-"
        left = f"{counts[3]}" if counts else "-"
        print(f"{label:<28} {method:>8} {ours:>12} {1 - ours / n_queries:>9.4%} {theirs:>15} "
              f"{recast:>12} {left:>8}", file=out)


def _print_table(rows, out) -> None:
    ours = {}
    for case, impl, seconds, _, peer in rows:
        if not peer and case not in ours:
            ours[case] = seconds
    header = f"{'case':<28} {'implementation':<34} {'median s':>10} {'points/s':>12} {'peer/ours':>10}"
    print(header, file=out)
    print("-" * len(header), file=out)
    for case, impl, seconds, rate, peer in rows:
        ratio = f"{seconds / ours[case]:.2f}x" if peer and case in ours else ""
        rate_s = f"{rate:,.0f}" if rate else ""
        print(f"{case:<28} {impl:<34} {seconds:>10.4f} {rate_s:>12} {ratio:>10}", file=out)
