"""Single-view images of a clothed body for image-based body estimation (LVD's Table 1).

A view is a normal map and a silhouette of the clothed mesh seen by a pinhole camera yawed
about the vertical axis around the body: LVD evaluates views at 0, 90, 180 and 270 degrees
(front, side, back, side). The camera stands ``distance`` metres from the centre of the
clothed mesh's bounding box and looks at it, with the focal length chosen so a cube of half
size ``half_size_m`` around that centre fills the image: the crop a person detector would give
(its centre and scale), not the body's shape or pose.

Image channels (float32, H x W x 4): the surface normal in camera coordinates (OpenCV: x right,
y down, z forward; 0 on the background) and the silhouette (1 on the body, 0 elsewhere).

Points are carried in the view's normalised camera frame: ``(R^T (p - centre)) / half_size_m``,
so a method learns in a frame that turns with the camera and maps results back with
`ViewImage.to_world`.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from avatarbench.datasets.render import Camera, rasterize
from avatarbench.geometry import Mesh

__all__ = ["VIEW_YAWS", "ViewImage", "view_camera", "render_view", "frame_with_views", "training_yaws"]

VIEW_YAWS = (0, 90, 180, 270)  # LVD Table 1's viewing angles, degrees
IMAGE_SIZE = 256  # LVD renders 256 x 256; methods resample to their own input size
HALF_SIZE_M = 1.2  # the crop: a 2.4 m cube around the body's centre fills the image
DISTANCE_M = 3.0


def view_camera(mesh: Mesh, yaw_deg: float, *, size: int = IMAGE_SIZE, half_size_m: float = HALF_SIZE_M,
                distance_m: float = DISTANCE_M) -> Camera:
    """The camera of one view: ``yaw_deg`` about +Y (0: in front of a body facing +Z), aimed
    at the centre of ``mesh``'s bounding box, square ``size`` pixels, focal length such that
    ``half_size_m`` at the centre's depth spans half the image."""
    if size < 8:
        raise ValueError(f"image size must be at least 8 pixels, got {size}")
    centre = tuple(float(c) for c in mesh.bounds().mean(axis=0))
    return Camera(width=size, height=size, focal=0.5 * size * distance_m / half_size_m, distance=distance_m,
                  yaw_deg=float(yaw_deg) % 360.0, target=centre)


@dataclass(frozen=True, eq=False)
class ViewImage:
    """One view: ``image`` (H, W, 4) float32 (camera-space normal, silhouette), its
    ``camera`` and the normalisation half size of its camera frame."""

    image: np.ndarray
    camera: Camera
    half_size_m: float = HALF_SIZE_M

    @property
    def yaw_deg(self) -> float:
        return self.camera.yaw_deg

    def to_view(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> the view's normalised camera frame."""
        m = self.camera.cam_to_world
        return (np.asarray(points, dtype=np.float64) - np.asarray(self.camera.target)) @ m[:3, :3] / self.half_size_m

    def to_world(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) points of the normalised camera frame -> world, metres."""
        m = self.camera.cam_to_world
        return np.asarray(points, dtype=np.float64) * self.half_size_m @ m[:3, :3].T + np.asarray(self.camera.target)

    def projection(self) -> tuple[float, float, float]:
        """(a, b, c): a point (x, y, z) of the normalised camera frame lands at
        ``(a x / (b + z) + c, a y / (b + z) + c)`` in the [-1, 1] image coordinates of
        ``grid_sample(align_corners=False)``, where pixel u's centre is (2u + 1) / W - 1 (the
        rasteriser's pixel u samples the ray through u - W/2, hence the half-pixel c = 1/W)."""
        cam = self.camera
        return 2.0 * cam.focal / cam.width, cam.distance / self.half_size_m, 1.0 / cam.width


def render_view(mesh: Mesh, camera: Camera, *, half_size_m: float = HALF_SIZE_M) -> ViewImage:
    """The normal map and silhouette of ``mesh`` seen by ``camera`` (rasterised, pixel centres
    as `datasets.render.rasterize`)."""
    depth = rasterize(mesh, camera)
    face = depth.face.reshape(-1)
    hit = face >= 0
    image = np.zeros((face.size, 4), dtype=np.float32)
    image[hit, :3] = mesh.face_normals()[face[hit]] @ camera.cam_to_world[:3, :3]  # world -> camera
    image[hit, 3] = 1.0
    if not hit.any():
        raise ValueError(f"{mesh.name}: nothing in view of the camera (yaw {camera.yaw_deg} deg)")
    return ViewImage(image.reshape(camera.height, camera.width, 4), camera, half_size_m)


def training_yaws(seed: int, n: int) -> tuple[float, ...]:
    """``n`` yaws (degrees) of a training frame: a random start from ``seed``, then evenly
    spread, so every training frame is seen from all sides."""
    start = float(np.random.default_rng(seed).uniform(0.0, 360.0))
    return tuple((start + 360.0 * k / n) % 360.0 for k in range(n))


def frame_with_views(frame, yaws=VIEW_YAWS, *, size: int = IMAGE_SIZE):
    """``frame`` with ``views`` {yaw: `ViewImage`} of its clothed mesh attached."""
    views = {float(y): render_view(frame.clothed, view_camera(frame.clothed, y, size=size)) for y in yaws}
    return replace(frame, views=views)
