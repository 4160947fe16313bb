"""Single-view images (normal map, silhouette) and the view's camera frame."""
import numpy as np
import pytest

from avatarbench.datasets.views import VIEW_YAWS, ViewImage, frame_with_views, render_view, training_yaws, view_camera
from avatarbench.geometry import Mesh


def _sphere(radius: float, centre=(0.0, 0.0, 0.0), subdivisions: int = 5) -> Mesh:
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return Mesh(np.asarray(s.vertices) + centre, np.asarray(s.faces), name="sphere")


def test_a_spheres_silhouette_has_the_area_of_its_projected_disc():
    r, d = 0.5, 3.0
    mesh = _sphere(r, centre=(0.3, 1.0, -0.2))
    view = render_view(mesh, view_camera(mesh, 0.0, size=128))
    f = view.camera.focal
    radius_px = f * r / np.sqrt(d ** 2 - r ** 2)  # the tangent cone's angular radius, as pixels
    area = view.image[..., 3].sum()
    assert area == pytest.approx(np.pi * radius_px ** 2, rel=0.02)
    # the silhouette is centred on the sphere's centre: pixel W/2 (the ray through the axis)
    rows, cols = np.nonzero(view.image[..., 3])
    assert cols.mean() == pytest.approx(64, abs=0.5) and rows.mean() == pytest.approx(64, abs=0.5)
    # the pixel on the axis sees the sphere's point nearest the camera: normal towards it (-z)
    assert np.allclose(view.image[64, 64, :3], [0, 0, -1], atol=0.02)
    assert np.all(view.image[~view.image[..., 3].astype(bool)] == 0)  # background is zero


def test_the_view_frame_round_trips_and_projects_like_the_camera():
    mesh = _sphere(0.4, centre=(0.1, 0.9, 0.0))
    rng = np.random.default_rng(0)
    for yaw in (0.0, 90.0, 212.0):
        cam = view_camera(mesh, yaw, size=64)
        view = ViewImage(np.zeros((64, 64, 4), np.float32), cam)
        pts = rng.uniform(-0.5, 0.5, (20, 3)) + mesh.bounds().mean(0)
        assert np.allclose(view.to_world(view.to_view(pts)), pts, atol=1e-12)
        # pinhole pixel coordinates (the rasteriser's: ray of pixel u through u - W/2) ...
        m = cam.cam_to_world
        pc = (pts - m[:3, 3]) @ m[:3, :3]
        u = cam.focal * pc[:, :2] / pc[:, 2:] + cam.width / 2
        # ... are grid_sample's (align_corners=False) (2u + 1) / W - 1 of the view's projection
        a, b, c = view.projection()
        n = view.to_view(pts)
        assert np.allclose(a * n[:, :2] / (b + n[:, 2:]) + c, (2 * u + 1) / cam.width - 1, atol=1e-12)
    # yaw 0 looks at a body facing +Z from the front: world +Y is image up (camera -y)
    view = ViewImage(np.zeros((8, 8, 4), np.float32), view_camera(mesh, 0.0, size=8))
    assert np.allclose(view.to_view(mesh.bounds().mean(0) + [0, 1.2, 0]), [0, -1, 0])
    assert np.allclose(view.to_view(mesh.bounds().mean(0) + [0, 0, 1.2]), [0, 0, -1])


def test_frames_get_lvds_four_views_and_training_frames_spread_yaws():
    from avatarbench.datasets.frame import Frame

    mesh = _sphere(0.3, subdivisions=3)
    frame = Frame("s", "c", "a", 0, mesh, mesh, mesh, np.zeros((24, 3)), np.zeros(3), np.tile(np.eye(4), (24, 1, 1)),
                  np.zeros((24, 3)))
    out = frame_with_views(frame, size=32)
    assert sorted(out.views) == [float(y) for y in VIEW_YAWS] and frame.views is None
    assert out.views[90.0].image.shape == (32, 32, 4) and out.views[90.0].yaw_deg == 90.0
    yaws = training_yaws(7, 4)
    assert yaws == training_yaws(7, 4) and yaws != training_yaws(8, 4)
    assert np.allclose(np.diff(np.sort(yaws)), 90.0)
    with pytest.raises(ValueError, match="nothing in view"):
        render_view(_sphere(0.1, centre=(0.0, 0.0, 10.0)), view_camera(mesh, 0.0, size=32))
    with pytest.raises(ValueError, match="at least 8"):
        view_camera(mesh, 0.0, size=4)
