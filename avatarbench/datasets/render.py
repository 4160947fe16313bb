"""Depth frames as MetaAvatar renders them, and shaded normal images.

Two renderers give the same image: `raycast` (embree ray casting, the reference) and
`rasterize` (a vectorised numpy z-buffer, the default). Embree's scene build costs 15-40 ms
per new mesh in embreex, which cannot update vertices in place, while every frame of a
sequence is a new mesh; the rasteriser needs no acceleration structure and matches embree's
hits pixel for pixel (depth to embree's float32 precision, tested).

MetaAvatar's depth inputs: 250 x 250 pixels, focal length 250 px, principal point at the image
centre, the camera 3 m from the body, the view yawing 45 degrees per test and fine-tuning frame;
training frames are seen from a random rotation of the body, drawn anew on every visit by the
method (`training_view_rotation`, `rotated_view_hits`). The depth image is unprojected with
kornia and resampled to exactly 5000 points, each with the normal of the triangle it hit.

Camera convention (OpenCV): x right, y down, z forward; pixel (u, v) at column u, row v.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from avatarbench.geometry import Mesh

__all__ = ["Camera", "DepthImage", "raycast", "rasterize", "render_depth", "depth_to_points", "depth_frame",
           "normal_image", "shaded_image", "metaavatar_camera",
           "frame_with_depth", "DepthHits", "depth_frame_hits", "barycentric_coordinates", "training_view_rotation",
           "rotated_view_hits"]


@dataclass(frozen=True)
class Camera:
    """A pinhole camera on a circle around ``target``, at height ``target``'s, yawed about +Y.

    ``yaw_deg=0`` puts the camera on the +Z side, in front of a body that faces +Z.
    """

    width: int = 250
    height: int = 250
    focal: float = 250.0
    distance: float = 3.0
    yaw_deg: float = 0.0
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def intrinsics(self) -> np.ndarray:
        """(3, 3) K with the principal point at the image centre."""
        return np.array([[self.focal, 0, self.width / 2], [0, self.focal, self.height / 2], [0, 0, 1.0]])

    @property
    def cam_to_world(self) -> np.ndarray:
        """(4, 4) camera-to-world transform."""
        yaw = np.deg2rad(self.yaw_deg)
        target = np.asarray(self.target, dtype=np.float64)
        centre = target + self.distance * np.array([np.sin(yaw), 0.0, np.cos(yaw)])
        z = (target - centre) / np.linalg.norm(target - centre)
        y = np.array([0.0, -1.0, 0.0])
        x = np.cross(y, z)
        m = np.eye(4)
        m[:3, :3] = np.stack([x, y, z], axis=1)
        m[:3, 3] = centre
        return m

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Origins and unit directions (H*W, 3) in world space, row-major over pixels."""
        m = self.cam_to_world
        d = _unit_pixel_rays(self.width, self.height, self.focal) @ m[:3, :3].T  # rotation keeps unit length
        return np.broadcast_to(m[:3, 3], d.shape).copy(), d


@lru_cache(maxsize=8)
def _unit_pixel_rays(width: int, height: int, focal: float) -> np.ndarray:
    """(H*W, 3) unit ray directions in camera space through each pixel, for one camera model
    (principal point at the image centre); shared by every pose of that camera."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    d = np.stack([(u - width / 2) / focal, (v - height / 2) / focal, np.ones_like(u)], -1).reshape(-1, 3)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d.setflags(write=False)
    return d


@dataclass(frozen=True)
class DepthImage:
    """``depth`` (H, W): z-depth in metres along the optical axis, 0 where no surface was hit;
    ``face`` (H, W): the hit triangle, -1 where none."""

    depth: np.ndarray
    face: np.ndarray
    camera: Camera


@lru_cache(maxsize=None)
def _embree_device():
    from embreex import rtcore

    return rtcore.EmbreeDevice()  # one per process: creating a device per scene costs ~4 ms


@lru_cache(maxsize=32)
def _camera_rays(camera: "Camera") -> tuple[np.ndarray, np.ndarray]:
    origins, dirs = camera.rays()
    origins.setflags(write=False)
    dirs.setflags(write=False)
    return origins, dirs


@lru_cache(maxsize=8)
def _unprojection_grid(width: int, height: int, focal: float):
    """kornia's per-pixel ray grid for an intrinsics matrix, built once per camera model
    (rebuilding it per frame costs more than the unprojection itself)."""
    import kornia
    import torch

    k = torch.tensor([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1.0]], dtype=torch.float64)[None]
    return kornia.geometry.depth.unproject_meshgrid(height, width, k, device="cpu", dtype=torch.float64)


class _Scene:
    """An embree scene of one mesh (embree works in float32)."""

    def __init__(self, mesh: Mesh):
        from embreex import mesh_construction, rtcore_scene

        mesh.check_content()
        self.scene = rtcore_scene.EmbreeScene(_embree_device())
        mesh_construction.TriangleMesh(self.scene, mesh.vertices.astype(np.float32), mesh.faces.astype(np.int32))

    def first_hits(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out = self.scene.run(origins.astype(np.float32), directions.astype(np.float32), output=1)
        return out["primID"].astype(np.int64), out["tfar"].astype(np.float64)


def raycast(mesh: Mesh, camera: Camera) -> DepthImage:
    """Render the z-depth of ``mesh`` seen by ``camera``, with the triangle each pixel hit."""
    origins, dirs = _camera_rays(camera)
    face, t = _Scene(mesh).first_hits(origins, dirs)
    hit = face >= 0
    z_axis = camera.cam_to_world[:3, 2]
    depth = np.where(hit, t * (dirs @ z_axis), 0.0)
    return DepthImage(depth.reshape(camera.height, camera.width), face.reshape(camera.height, camera.width), camera)


def rasterize(mesh: Mesh, camera: Camera) -> DepthImage:
    """Render the z-depth of ``mesh`` seen by ``camera`` by z-buffering its triangles.

    The same image as `raycast`: a pixel samples the surface at its centre (the ray of
    `Camera.rays`), edges are inclusive, and the nearest triangle wins. Depth is exact for
    planar triangles (1/z is affine in screen space), in float64.
    """
    mesh.check_content()
    m = camera.cam_to_world
    pc = (mesh.vertices - m[:3, 3]) @ m[:3, :3]  # world -> camera
    f, width, height = camera.focal, camera.width, camera.height
    in_front = pc[:, 2] > 1e-9
    z = np.where(in_front, pc[:, 2], 1.0)
    u = f * pc[:, 0] / z + width / 2
    v = f * pc[:, 1] / z + height / 2
    i0, i1, i2 = mesh.faces[:, 0], mesh.faces[:, 1], mesh.faces[:, 2]
    ua, ub, uc, va, vb, vc = u[i0], u[i1], u[i2], v[i0], v[i1], v[i2]
    # pixel centres inside each triangle's bounding box (most triangles cover none or one)
    umin = np.maximum(np.ceil(np.minimum(np.minimum(ua, ub), uc)), 0)
    umax = np.minimum(np.floor(np.maximum(np.maximum(ua, ub), uc)), width - 1)
    vmin = np.maximum(np.ceil(np.minimum(np.minimum(va, vb), vc)), 0)
    vmax = np.minimum(np.floor(np.maximum(np.maximum(va, vb), vc)), height - 1)
    nu, nv = umax - umin + 1, vmax - vmin + 1
    faces = np.flatnonzero((nu > 0) & (nv > 0) & in_front[i0] & in_front[i1] & in_front[i2])
    row = nu[faces].astype(np.int64)
    count = row * nv[faces].astype(np.int64)
    fid = np.repeat(faces, count)
    k = np.arange(fid.size) - np.repeat(np.cumsum(count) - count, count)
    row = np.repeat(row, count)
    pu, pv = umin[fid] + k % row, vmin[fid] + k // row
    ax, ay, bx, by, cx, cy = ua[fid], va[fid], ub[fid], vb[fid], uc[fid], vc[fid]
    e0 = (cx - bx) * (pv - by) - (cy - by) * (pu - bx)  # twice the signed sub-areas
    e1 = (ax - cx) * (pv - cy) - (ay - cy) * (pu - cx)
    e2 = (bx - ax) * (pv - ay) - (by - ay) * (pu - ax)
    area = e0 + e1 + e2
    inside = (((e0 >= 0) & (e1 >= 0) & (e2 >= 0)) | ((e0 <= 0) & (e1 <= 0) & (e2 <= 0))) & (area != 0)
    fid, pu, pv, e0, e1, e2 = fid[inside], pu[inside], pv[inside], e0[inside], e1[inside], e2[inside]
    inv_z = 1.0 / z
    depth = area[inside] / (e0 * inv_z[i0[fid]] + e1 * inv_z[i1[fid]] + e2 * inv_z[i2[fid]])
    pixel = pv.astype(np.int64) * width + pu.astype(np.int64)
    zbuffer = np.full(width * height, np.inf)
    np.minimum.at(zbuffer, pixel, depth)
    nearest = depth == zbuffer[pixel]
    face = np.full(width * height, -1, np.int64)
    face[pixel[nearest]] = fid[nearest]
    zbuffer[face < 0] = 0.0
    return DepthImage(zbuffer.reshape(height, width), face.reshape(height, width), camera)


RENDERERS = {"raster": rasterize, "embree": raycast}


def render_depth(mesh: Mesh, camera: Camera, renderer: str = "raster") -> DepthImage:
    """The depth image of ``mesh`` by the named renderer (``raster`` or ``embree``)."""
    try:
        return RENDERERS[renderer](mesh, camera)
    except KeyError:
        raise ValueError(f"unknown renderer {renderer!r}; choose one of {sorted(RENDERERS)}") from None


def depth_to_points(image: DepthImage) -> tuple[np.ndarray, np.ndarray]:
    """Unproject the hit pixels with kornia to world points (N, 3); also returns their pixel
    indices (N,) into the flattened image."""
    import kornia
    import torch

    cam_ = image.camera
    depth = torch.as_tensor(image.depth, dtype=torch.float64)[None]
    k = torch.as_tensor(cam_.intrinsics, dtype=torch.float64)[None]
    grid = _unprojection_grid(cam_.width, cam_.height, cam_.focal)
    cam = kornia.geometry.depth.depth_to_3d_v2(depth, k, xyz_grid=grid).reshape(-1, 3).numpy()
    pixels = np.flatnonzero(image.depth.reshape(-1) > 0)
    m = image.camera.cam_to_world
    return cam[pixels] @ m[:3, :3].T + m[:3, 3], pixels


@dataclass(frozen=True)
class DepthHits:
    """A depth input with where each point lies on the rendered mesh: ``points`` (n, 3),
    the unit ``normals`` (n, 3) of their triangles, the triangle index ``faces`` (n,) and the
    ``barycentric`` coordinates (n, 3) of each point in it (rows sum to 1)."""

    points: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    barycentric: np.ndarray


def barycentric_coordinates(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (n, 3) of points (n, 3) in triangles (n, 3, 3), by the normal
    equations of ``p - a = u (b - a) + v (c - a)``; a point off the plane gets those of its
    projection onto it (degenerate triangles give the first corner)."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    e1, e2, d = b - a, c - a, points - a
    d11, d12, d22 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    d1, d2 = (d * e1).sum(1), (d * e2).sum(1)
    det = d11 * d22 - d12 * d12
    ok = det > 0
    det = np.where(ok, det, 1.0)
    v = np.where(ok, (d22 * d1 - d12 * d2) / det, 0.0)
    w = np.where(ok, (d11 * d2 - d12 * d1) / det, 0.0)
    return np.stack([1.0 - v - w, v, w], axis=1)


def depth_frame_hits(
    mesh: Mesh, camera: Camera, *, n_points: int = 5000, seed: int = 0, renderer: str = "raster"
) -> DepthHits:
    """`depth_frame`'s points and normals (the same values), with the triangle each point hit
    and its barycentric coordinates there: the correspondence a registered mesh carries to
    its other poses (the same barycentrics on the same face)."""
    image = render_depth(mesh, camera, renderer)
    points, pixels = depth_to_points(image)
    if len(points) == 0:
        raise ValueError(f"{mesh.name}: nothing in view of the camera (yaw {camera.yaw_deg} deg)")
    rng = np.random.default_rng(seed)
    if len(points) >= n_points:
        pick = np.sort(rng.choice(len(points), n_points, replace=False))
    else:
        pick = np.concatenate([np.arange(len(points)), rng.choice(len(points), n_points - len(points))])
    faces = image.face.reshape(-1)[pixels[pick]]
    tri = mesh.vertices[mesh.faces[faces]]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # only the hit faces' normals
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    points = points[pick]
    return DepthHits(points, normals, faces, barycentric_coordinates(points, tri))


def depth_frame(
    mesh: Mesh, camera: Camera, *, n_points: int = 5000, seed: int = 0, renderer: str = "raster"
) -> tuple[np.ndarray, np.ndarray]:
    """A MetaAvatar-style depth input: exactly ``n_points`` world points (n, 3) from the
    rendered depth, with the unit normals (n, 3) of the triangles they lie on.

    With more hit pixels than ``n_points`` they are subsampled without replacement; with
    fewer, duplicated (all pixels once, the rest drawn with replacement). Raises if the body
    is not in view. ``renderer``: see `render_depth`. `depth_frame_hits` also gives each
    point's triangle and barycentric coordinates.
    """
    hits = depth_frame_hits(mesh, camera, n_points=n_points, seed=seed, renderer=renderer)
    return hits.points, hits.normals


def metaavatar_camera(mesh: Mesh, *, view_index: int | None = None, seed: int | None = None) -> Camera:
    """MetaAvatar's depth camera for a frame, aimed at the mesh's bounding-box centre.

    Test frames: ``view_index`` i gives a yaw of 45 i degrees (the view turns 45 degrees per
    test frame). Training frames: pass ``seed`` instead for a uniformly random yaw.
    """
    if (view_index is None) == (seed is None):
        raise ValueError("give exactly one of view_index (test frames) or seed (training frames)")
    yaw = 45.0 * view_index if view_index is not None else float(np.random.default_rng(seed).uniform(0, 360))
    return Camera(yaw_deg=yaw % 360.0, target=tuple(float(c) for c in mesh.bounds().mean(axis=0)))


def normal_image(mesh: Mesh, camera: Camera, *, background: int = 255) -> np.ndarray:
    """(H, W, 3) uint8 image of the surface normals in camera space, shaded by the light of
    a head-mounted lamp, for previews and image-input methods."""
    image = rasterize(mesh, camera)
    face = image.face.reshape(-1)
    hit = face >= 0
    n_world = mesh.face_normals()[face[hit]]
    n_cam = n_world @ camera.cam_to_world[:3, :3]  # world -> camera
    shade = np.clip(-n_cam[:, 2], 0.0, 1.0)[:, None]  # facing the camera = bright
    rgb = np.full((face.size, 3), float(background))
    rgb[hit] = (0.5 * (n_cam * np.array([1, -1, -1]) + 1.0)) * (80 + 175 * shade)
    return np.clip(rgb, 0, 255).astype(np.uint8).reshape(camera.height, camera.width, 3)


def shaded_image(mesh: Mesh, camera: Camera, colors: np.ndarray | None = None, *,
                 background: int = 255) -> np.ndarray:
    """(H, W, 3) uint8 image of ``mesh`` lit by a lamp at the camera (Lambert, with an ambient
    term), flat-shaded per face, in per-vertex ``colors`` (V, 3) in [0, 1] (a face takes the
    mean of its corners; default light grey): for previews and clips a person watches."""
    image = rasterize(mesh, camera)
    face = image.face.reshape(-1)
    hit = face >= 0
    n_cam = mesh.face_normals()[face[hit]] @ camera.cam_to_world[:3, :3]
    shade = 0.3 + 0.7 * np.clip(-n_cam[:, 2], 0.0, 1.0)
    if colors is None:
        colors = np.full((mesh.n_vertices, 3), 0.8)
    colors = np.asarray(colors, dtype=np.float64)
    if colors.shape != (mesh.n_vertices, 3):
        raise ValueError(f"colors must have shape ({mesh.n_vertices}, 3), got {colors.shape}")
    face_rgb = colors[mesh.faces].mean(axis=1)
    rgb = np.full((face.size, 3), float(background))
    rgb[hit] = 255.0 * face_rgb[face[hit]] * shade[:, None]
    return np.clip(rgb, 0, 255).astype(np.uint8).reshape(camera.height, camera.width, 3)


def value_image(mesh: Mesh, values: np.ndarray, camera: Camera, *, vmax: float | None = None,
                background: int = 255) -> np.ndarray:
    """(H, W, 3) uint8 image of per-vertex ``values`` (V,) on the surface, blue (0) to red
    (``vmax``, default the largest value), shaded like `normal_image`: e.g. LVD's per-vertex
    uncertainty."""
    values = np.asarray(values, dtype=np.float64)
    if values.shape != (mesh.n_vertices,):
        raise ValueError(f"values must have shape ({mesh.n_vertices},), got {values.shape}")
    image = rasterize(mesh, camera)
    face = image.face.reshape(-1)
    hit = face >= 0
    top = float(vmax if vmax is not None else max(values.max(), 1e-12))
    t = np.clip(values[mesh.faces[face[hit]]].mean(axis=1) / top, 0.0, 1.0)[:, None]
    n_cam = mesh.face_normals()[face[hit]] @ camera.cam_to_world[:3, :3]
    shade = 0.35 + 0.65 * np.clip(-n_cam[:, 2], 0.0, 1.0)[:, None]
    colour = (1 - t) * np.array([40.0, 90.0, 230.0]) + t * np.array([230.0, 50.0, 40.0])
    rgb = np.full((face.size, 3), float(background))
    rgb[hit] = colour * shade
    return np.clip(rgb, 0, 255).astype(np.uint8).reshape(camera.height, camera.width, 3)


def frame_with_depth(frame, *, view_index: int | None = None, seed: int | None = None, n_points: int = 5000):
    """``frame`` with MetaAvatar's depth observation of its clothed mesh attached
    (``depth_points``, ``depth_normals``): with ``view_index`` (test and fine-tuning frames)
    the view yaws 45 degrees per index; otherwise (training frames) the yaw is random from
    ``seed`` (see `metaavatar_camera`). ``seed`` also draws the points among the hit pixels."""
    from dataclasses import replace

    if view_index is None and seed is None:
        raise ValueError("give view_index (test and fine-tuning frames) or seed (training frames)")
    cam = metaavatar_camera(frame.clothed, view_index=view_index) if view_index is not None else \
        metaavatar_camera(frame.clothed, seed=seed)
    points, normals = depth_frame(frame.clothed, cam, n_points=n_points, seed=0 if seed is None else seed)
    return replace(frame, depth_points=points, depth_normals=normals)


def _axis_rotation(axis: int, degrees: float) -> np.ndarray:
    c, s = np.cos(np.deg2rad(degrees)), np.sin(np.deg2rad(degrees))
    i, j = [a for a in range(3) if a != axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    if axis == 1:  # about y the right-handed sense puts +s at (0, 2)
        r = r.T
    return r


def training_view_rotation(rng: np.random.Generator, *, roll_deg: float = 10.0, turn_deg: float = 180.0,
                           tilt_deg: float = 10.0, still_share: float = 0.6) -> np.ndarray:
    """(3, 3) a random rotation of a training body before its depth render, as MetaAvatar's
    training augmentation draws it (``augm_params`` of data/cape_corr.py:266-320, y up):
    R = R_x(roll) R_y(turn) R_z(tilt), the roll about x and the tilt about z each normal with
    standard deviation ``roll_deg`` / ``tilt_deg`` clipped to twice that, and each left out
    (identity) with probability ``still_share``; the turn about the vertical axis uniform in
    +-``turn_deg``."""
    roll = float(np.clip(rng.standard_normal() * roll_deg, -2 * roll_deg, 2 * roll_deg))
    r_x = np.eye(3) if rng.uniform() <= still_share else _axis_rotation(0, roll)
    r_y = _axis_rotation(1, float((rng.random() * 2 - 1) * turn_deg))
    tilt = float(np.clip(rng.standard_normal() * tilt_deg, -2 * tilt_deg, 2 * tilt_deg))
    r_z = np.eye(3) if rng.uniform() <= still_share else _axis_rotation(2, tilt)
    return r_x @ r_y @ r_z


def rotated_view_hits(mesh: Mesh, rotation: np.ndarray, *, n_points: int = 5000, seed: int = 0) -> DepthHits:
    """MetaAvatar's depth input of ``mesh`` turned by ``rotation`` (3, 3) about its vertex mean
    and seen by the front camera (yaw 0), as the official training loader renders it, with the
    points and normals turned back to the mesh's own frame: the same as a camera turned by the
    inverse rotation. Faces and barycentric coordinates refer to ``mesh``."""
    rotation = np.asarray(rotation, dtype=np.float64)
    if rotation.shape != (3, 3):
        raise ValueError(f"a view rotation is (3, 3), got shape {rotation.shape}")
    centre = mesh.vertices.mean(axis=0)
    turned = Mesh((mesh.vertices - centre) @ rotation.T + centre, mesh.faces, name=mesh.name)
    cam = Camera(yaw_deg=0.0, target=tuple(float(c) for c in turned.bounds().mean(axis=0)))
    hits = depth_frame_hits(turned, cam, n_points=n_points, seed=seed)
    return DepthHits((hits.points - centre) @ rotation + centre, hits.normals @ rotation, hits.faces,
                     hits.barycentric)
