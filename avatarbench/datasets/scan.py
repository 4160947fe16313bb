"""Scan-like observations for body registration (LVD): noisy, holed, cluttered point clouds of
a clothed surface and their voxelised distance grids.

A scan is derived from a frame's clothed mesh when the frame is loaded, deterministically from
a seed, so datasets store meshes only and every method of a suite sees the same scan
(`ScanSpec`, defaults: 20,000 area-uniform surface samples, 6 holes of 6 cm radius where no
sample lies (the unseen parts of a real scan; refilled elsewhere), 3 mm Gaussian noise, no
clutter).

The grid lives in a cube centred on the scan (`ScanBox`), normalised to [-1, 1]^3 with voxel
centres at ``linspace(-1, 1, R)`` (``align_corners=True`` in ``grid_sample``'s terms); each
voxel holds the distance from its centre to the nearest scan point in normalised units,
truncated at ``truncation`` (IF-Net reads an occupancy grid of the points; a truncated distance
carries the same information and is smooth).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avatarbench.geometry import Mesh, NormalisingCube, sample_surface

__all__ = ["ScanSpec", "ScanBox", "scan_points", "distance_grid", "squared_distance_channels", "frame_with_scan",
           "check_scan", "subsample_points", "SQUARED_DISTANCE_CLAMPS"]

# LVD's official voxel input (test_LVD_3Dscans.py:84-96, models/LVD_voxels_SMPL.py:87-94): the
# squared distance d clamped at each value and scaled by its factor, six bands that resolve the
# surface's neighbourhood at several widths, then d itself: 7 channels.
SQUARED_DISTANCE_CLAMPS = ((0.01, 100.0), (0.02, 50.0), (0.05, 20.0), (0.1, 20.0), (0.15, 15.0), (0.2, 10.0))


@dataclass(frozen=True)
class ScanSpec:
    """How a scan is simulated from a surface (`scan_points`' arguments)."""

    n_points: int = 20000
    noise_m: float = 0.003
    holes: int = 6
    hole_radius_m: float = 0.06
    clutter_share: float = 0.0

    def scan(self, mesh: Mesh, seed: int | np.random.Generator = 0) -> np.ndarray:
        return scan_points(mesh, self.n_points, noise=self.noise_m, n_holes=self.holes,
                           hole_radius=self.hole_radius_m, clutter=self.clutter_share, seed=seed)

    def __post_init__(self):
        if self.n_points < 1 or self.noise_m < 0 or self.holes < 0 or self.hole_radius_m < 0:
            raise ValueError(f"bad scan spec {self}: counts and sizes must be non-negative, n_points >= 1")
        if not 0.0 <= self.clutter_share < 1.0:
            raise ValueError(f"clutter_share must be in [0, 1), got {self.clutter_share}")


class ScanBox(NormalisingCube):
    """The cube a scan is normalised to: x_n = (x - centre) / half_size, in [-1, 1]^3."""

    @classmethod
    def of_points(cls, points: np.ndarray, half_size: float = 1.2) -> "ScanBox":
        """Centred on the middle of the scan's 1st-99th percentile range (robust to stray
        points); the fixed ``half_size`` (metres) keeps body size, which fitting must recover."""
        lo, hi = np.percentile(points, [1, 99], axis=0)
        return cls(0.5 * (lo + hi), float(half_size))

    @classmethod
    def of_height(cls, points: np.ndarray, height: float = 1.5) -> "ScanBox":
        """LVD's official normalisation (test_LVD_3Dscans.py:40-45): the scan scaled so that its
        vertical (y) extent is ``height`` and centred on the middle of its bounding box. Body
        size then comes from the scan's height alone, which the network never sees."""
        points = np.asarray(points, dtype=np.float64)
        lo, hi = points.min(axis=0), points.max(axis=0)
        extent = float(hi[1] - lo[1])
        if not extent > 0:
            raise ValueError(f"scan has no vertical extent ({extent} m): cannot scale it to a height")
        return cls(0.5 * (lo + hi), extent / float(height))


def scan_points(
    mesh: Mesh,
    n_points: int = 20_000,
    *,
    noise: float = 0.0,
    n_holes: int = 0,
    hole_radius: float = 0.05,
    clutter: float = 0.0,
    seed: int | np.random.Generator = 0,
) -> np.ndarray:
    """A scan-like point cloud (n_points, 3) of a surface.

    ``noise``: Gaussian std (metres) of each coordinate; ``n_holes`` spheres of
    ``hole_radius`` centred on random surface points remove the samples inside them; ``clutter``:
    the fraction of points replaced by uniform outliers in the padded bounding box. Exactly
    ``n_points`` points are returned (the holes are refilled by further surface samples).
    Raises ValueError for an empty mesh or one with non-finite vertices.
    """
    if mesh.n_faces == 0 or mesh.n_vertices == 0:
        raise ValueError(f"{mesh.name or 'mesh'}: cannot scan an empty mesh")
    if not np.isfinite(mesh.vertices).all():
        raise ValueError(f"{mesh.name or 'mesh'}: vertices contain NaN or inf")
    rng = np.random.default_rng(seed)
    centres = sample_surface(mesh, n_holes, seed=rng)[0] if n_holes else np.zeros((0, 3))
    n_clutter = int(round(clutter * n_points))
    kept = []
    need = n_points - n_clutter
    while need > 0:
        pts, _ = sample_surface(mesh, max(2 * need, 1024), seed=rng)
        pts = pts[rng.permutation(len(pts))]  # samples come grouped by face: shuffle before cutting
        if len(centres):
            d = np.linalg.norm(pts[:, None] - centres[None], axis=2).min(axis=1)
            pts = pts[d > hole_radius]
        kept.append(pts[:need])
        need -= len(kept[-1])
    points = np.concatenate(kept)
    points = points + rng.normal(0.0, noise, points.shape) if noise > 0 else points
    if n_clutter:
        lo, hi = mesh.bounds()
        centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * 1.1
        points = np.concatenate([points, centre + half * rng.uniform(-1, 1, (n_clutter, 3))])
    return points[rng.permutation(len(points))]


def distance_grid(points: np.ndarray, box: ScanBox, resolution: int, truncation: float = 0.1) -> np.ndarray:
    """(R, R, R) float32 truncated unsigned distance from each voxel centre to the nearest of
    ``points`` (N, 3) metres, in the box's normalised units, indexed [z, y, x] so that
    ``torch.nn.functional.grid_sample(grid[None, None], xyz, align_corners=True)`` reads the
    value at normalised point (x, y, z)."""
    from avatarbench.geometry import kd_tree

    points = _check_grid_args(points, resolution)
    dist, _ = kd_tree(box.normalise(points)).query(_voxel_centres(resolution, 1.0), distance_upper_bound=truncation)
    return np.minimum(dist, truncation).reshape(resolution, resolution, resolution).astype(np.float32)


def _check_grid_args(points: np.ndarray, resolution: int) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"scan points must be a non-empty (N, 3) array, got shape {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError("scan points contain NaN or inf")
    if resolution < 2:
        raise ValueError(f"resolution must be >= 2, got {resolution}")
    return points


def _voxel_centres(resolution: int, extent: float) -> np.ndarray:
    """(R^3, 3) voxel centres (x, y, z) at ``linspace(-extent, extent, R)``, in [z, y, x] order."""
    axis = np.linspace(-extent, extent, resolution)
    z, y, x = np.meshgrid(axis, axis, axis, indexing="ij")
    return np.stack([x, y, z], axis=-1).reshape(-1, 3)


def squared_distance_channels(points: np.ndarray, box: ScanBox, resolution: int, extent: float = 0.8, *,
                              device: str | None = None) -> np.ndarray:
    """(7, R, R, R) float32: LVD's official voxel input. Voxel centres at ``linspace(-extent,
    extent, R)`` of the box's normalised units (official: ``ScanBox.of_height``, extent 0.8),
    each holding the squared distance d to the nearest of ``points`` (N, 3) metres, normalised,
    encoded as ``min(d, c) * s`` for each (c, s) of `SQUARED_DISTANCE_CLAMPS`, then d itself.
    Indexed [z, y, x] like `distance_grid`; sample it at p / extent.

    ``device``: a torch device for brute-force nearest distances (a 128^3 grid of a 20,000-point
    scan takes about 2 s on CPU through a k-d tree, a small fraction of that on a GPU); None
    (the default): the k-d tree (scipy)."""
    points = _check_grid_args(points, resolution)
    if not extent > 0:
        raise ValueError(f"extent must be positive, got {extent}")
    centres = _voxel_centres(resolution, extent)
    if device is None:
        from avatarbench.geometry import kd_tree

        dist, _ = kd_tree(box.normalise(points)).query(centres)
        d = dist ** 2
    else:
        d = _nearest_squared_distance_torch(box.normalise(points), centres, device)
    d = d.reshape(resolution, resolution, resolution)
    bands = [np.minimum(d, c) * s for c, s in SQUARED_DISTANCE_CLAMPS]
    return np.stack(bands + [d]).astype(np.float32)


def _nearest_squared_distance_torch(points: np.ndarray, queries: np.ndarray, device: str,
                                    chunk: int = 8192) -> np.ndarray:
    """(Q,) squared distance from each query to its nearest point, in float64 arithmetic on
    ``device`` (chunks of queries keep the Q x N distance block at chunk x N)."""
    import torch

    pts = torch.as_tensor(points, dtype=torch.float64, device=device)
    out = [torch.cdist(torch.as_tensor(queries[s:s + chunk], dtype=torch.float64, device=device), pts).amin(1)
           for s in range(0, len(queries), chunk)]
    return (torch.cat(out) ** 2).cpu().numpy()


def frame_with_scan(frame, spec: ScanSpec = ScanSpec(), seed: int = 0):
    """``frame`` with ``scan_points`` of its clothed mesh attached."""
    import dataclasses

    return dataclasses.replace(frame, scan_points=spec.scan(frame.clothed, seed))


def subsample_points(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """At most ``n`` of ``points`` (N, 3), drawn without replacement."""
    return points if len(points) <= n else points[rng.choice(len(points), n, replace=False)]


def check_scan(scan) -> np.ndarray:
    """A query's scan as a float64 (N, 3) array; a clear error for a missing, empty, misshaped
    or non-finite one."""
    if scan is None:
        raise ValueError("query has no scan_points: registration methods need a scan")
    scan = np.asarray(scan, dtype=np.float64)
    if scan.ndim != 2 or scan.shape[1] != 3:
        raise ValueError(f"scan_points must be (N, 3), got shape {scan.shape}")
    if len(scan) == 0:
        raise ValueError("scan is empty (0 points)")
    if not np.isfinite(scan).all():
        raise ValueError(f"scan has {int((~np.isfinite(scan)).any(axis=1).sum())} points with NaN or inf")
    return scan
