"""LVD's image variant and its baselines: hourglass features, pixel-aligned sampling, the 6D
rotation head, the camera-frame conventions, and the adapters under the contract check."""
import numpy as np
import pytest
import torch

from avatarbench.methods.lvd_image import LVDImage, check_view, image_tensor
from avatarbench.methods.mean_body import MeanBody
from avatarbench.methods.nn.hourglass import StackedHourglass, group_norm, project_points, sample_pixels
from avatarbench.methods.nn.resnet import ResNetEncoder
from avatarbench.methods.param_regressor import ParamRegressor, rotation_6d_to_matrix
from avatarbench.testing import check_method

pytestmark = pytest.mark.slow  # runs real pipelines end to end; `pytest -m "not slow"` skips it

TINY_LVD_IMAGE = {"epochs": 4, "decay_epochs": 2, "spread_inits": 2, "uncertainty_samples": 2,
                  "fit_vertices_steps": 20, "max_iterations": 6}
TINY_REGRESSOR = {"epochs": 2, "decay_epochs": 1}


def test_pixel_sampling_returns_the_pixel_value_at_pixel_centres_at_every_resolution():
    torch.manual_seed(0)
    full, half = torch.rand(2, 3, 8, 8), torch.rand(2, 5, 4, 4)
    u = torch.tensor([0, 3, 7, 5])  # columns
    v = torch.tensor([0, 6, 2, 7])  # rows
    uv = torch.stack([(2 * u + 1) / 8 - 1, (2 * v + 1) / 8 - 1], -1).float()[None].expand(2, -1, -1)
    got = sample_pixels([full], uv)
    assert got.shape == (2, 4, 3)
    assert torch.allclose(got, full[:, :, v, u].transpose(1, 2), atol=1e-6)
    # the same image coordinates on a half-resolution map: the centre of 2 x 2 pixels there is
    # the centre of the coarse pixel; full-resolution pixel centres (2j, 2j+1) average
    coarse = torch.tensor([[1, 1]])
    centre = ((2 * coarse + 1) / 4 - 1).float()[None].expand(2, -1, -1)
    both = sample_pixels([full, half], centre)
    assert both.shape == (2, 1, 8) and torch.allclose(both[..., 3:], half[:, :, 1, 1][:, None], atol=1e-6)
    assert torch.allclose(both[..., :3], full[:, :, 2:4, 2:4].mean((-2, -1))[:, None], atol=1e-6)
    outside = sample_pixels([full], torch.full((2, 1, 2), 3.0))
    assert torch.equal(outside, torch.zeros(2, 1, 3))


def test_projection_is_the_pinhole_of_the_normalised_camera_frame():
    pts = torch.tensor([[[0.0, 0.0, 0.0], [0.5, -0.25, 0.5], [0.1, 0.2, -0.3]]])
    uv = project_points(pts, a=2.0, b=2.5, c=0.01)
    want = 2.0 * pts[..., :2] / (2.5 + pts[..., 2:]) + 0.01
    assert torch.allclose(uv, want)
    assert torch.allclose(uv[0, 0], torch.tensor([0.01, 0.01]))  # the centre lands on the image centre


def test_hourglass_and_resnet_have_the_stated_outputs():
    net = StackedHourglass(4, channels=16, n_stacks=3, depth=2)
    maps = net(torch.rand(2, 4, 32, 32))
    assert len(maps) == 3 and all(m.shape == (2, 16, 16, 16) for m in maps) and net.feature_size == 48
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())  # group norm only
    with pytest.raises(ValueError, match="divisible by 8"):
        net(torch.rand(1, 4, 20, 20))
    assert group_norm(48).num_groups == 12 and group_norm(6).num_groups == 1 and group_norm(256).num_groups == 32
    enc = ResNetEncoder(4, (8, 16, 32), 1)
    assert enc(torch.rand(3, 4, 32, 32)).shape == (3, 32) and enc.feature_size == 32


def test_6d_rotations_are_orthonormal_and_round_trip():
    torch.manual_seed(0)
    r = rotation_6d_to_matrix(torch.randn(10, 6))
    assert torch.allclose(r.transpose(-1, -2) @ r, torch.eye(3).expand(10, 3, 3), atol=1e-5)
    assert torch.allclose(torch.linalg.det(r), torch.ones(10), atol=1e-5)
    assert torch.allclose(rotation_6d_to_matrix(torch.tensor([1.0, 0, 0, 0, 1, 0])), torch.eye(3))
    # a rotation's own first two columns give it back
    assert torch.allclose(rotation_6d_to_matrix(torch.cat([r[..., 0], r[..., 1]], -1)), r, atol=1e-5)


def _view_of(mesh, yaw=0.0, size=64):
    from avatarbench.datasets.views import render_view, view_camera

    return render_view(mesh, view_camera(mesh, yaw, size=size))


def test_camera_frame_starts_are_upright_in_the_world(body):
    """The rest-pose start of lvd-image and the untrained regressor's prediction are the rest
    body standing upright at the crop's centre, whatever the yaw: the y-down camera frame and
    the model's y-up frame are told apart."""
    from avatarbench.geometry import Mesh

    rest = body.rest_vertices(body.default_shape())[0].numpy()
    mesh = Mesh(rest, body.faces)
    for yaw in (0.0, 90.0):
        view = _view_of(mesh, yaw)
        lvd = LVDImage(**{**LVDImage.spec.presets["smoke"], "init": "rest"})
        start = view.to_world(lvd._start(body, body.n_vertices, np.random.default_rng(0), view.half_size_m))
        want = rest - rest.mean(0) + np.asarray(view.camera.target)
        # the start faces the camera: at yaw 0 it is the rest body itself (centred)
        if yaw == 0.0:
            assert np.allclose(start, want, atol=1e-9)
        assert np.ptp(start[:, 1]) == pytest.approx(np.ptp(rest[:, 1]))
        assert start[:, 1].argmax() == rest[:, 1].argmax()  # the head is on top
    reg = ParamRegressor(**ParamRegressor.spec.presets["smoke"])
    reg._build(body)
    view = _view_of(mesh, 0.0)
    with torch.no_grad():
        v = reg._vertices(torch.as_tensor(image_tensor(view, 32))[None], view.half_size_m)[0].numpy()
    got = view.to_world(v)
    want = rest - rest.mean(0) + np.asarray(view.camera.target)
    assert np.abs(got - want).mean() < 0.05  # small initial weights: near the default body, upright


def test_mean_body_with_the_subjects_shape_is_the_frames_body(body, tmp_path):
    """The pose and translation image queries carry reproduce the frame's body exactly with the
    subject's own shape, so mean-body's error is the shape's alone."""
    from avatarbench.datasets.synthetic import SyntheticCape, synthesize
    from avatarbench.testing import TINY_DATASET

    data = SyntheticCape(synthesize("smoke", seed=0, data_dir=tmp_path, overrides=TINY_DATASET, progress=False))
    sid = data.splits["test_subjects"][0]
    ref = data.split_frames(sid, "all")[3]
    frame = data.load(ref)
    posed = body.pose(torch.tensor([data.subject(sid)["shape"]], dtype=torch.float64),
                      torch.as_tensor(frame.pose[None]), torch.as_tensor(frame.transl[None]))
    assert np.abs(posed.vertices[0].numpy() - frame.body.vertices).max() < 1e-6


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("lvd-image-data")


def test_image_adapters_pass_the_contract_check(data_dir):
    check_method(LVDImage, data_dir=data_dir, overrides=TINY_LVD_IMAGE, max_frames=1)
    check_method(ParamRegressor, data_dir=data_dir, overrides=TINY_REGRESSOR, max_frames=1)
    check_method(MeanBody, data_dir=data_dir, max_frames=1)


def test_bad_image_inputs_are_named(body):
    from avatarbench.datasets.views import ViewImage, view_camera
    from avatarbench.geometry import Mesh
    from avatarbench.methods.base import ImageQuery

    with pytest.raises(ValueError, match="no view"):
        check_view(None)
    cam = view_camera(Mesh(np.eye(3), np.array([[0, 1, 2]])), 0.0, size=16)
    with pytest.raises(ValueError, match=r"\(H, W, 4\)"):
        check_view(ViewImage(np.zeros((16, 16, 3), np.float32), cam))
    nan = np.zeros((16, 16, 4), np.float32)
    nan[3, 3, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        check_view(ViewImage(nan, cam))
    with pytest.raises(ValueError, match="no silhouette"):
        check_view(ViewImage(np.zeros((16, 16, 4), np.float32), cam))
    with pytest.raises(ValueError, match="divisible by 2"):
        LVDImage(**{**LVDImage.spec.presets["smoke"], "image_size": 36})
    with pytest.raises(ValueError, match="fit must be one of"):
        LVDImage(**{**LVDImage.spec.presets["smoke"], "fit": "body+d"})
    with pytest.raises(ValueError, match=r"missing parameter\(s\) \['lr'\]"):
        ParamRegressor(**{k: v for k, v in ParamRegressor.spec.presets["smoke"].items() if k != "lr"})
    with pytest.raises(RuntimeError, match="before prepare"):
        LVDImage(**LVDImage.spec.presets["smoke"]).predict(ImageQuery(None, body))
    with pytest.raises(ValueError, match="ground-truth pose"):
        MeanBody().predict(ImageQuery(None, body))
    from dataclasses import replace

    from avatarbench.datasets.frame import Frame

    mesh = Mesh(np.eye(3), np.array([[0, 1, 2]]))
    frame = Frame("s", "c", "a", 0, mesh, mesh, mesh, np.zeros((24, 3)), np.zeros(3), np.zeros((24, 4, 4)),
                  np.zeros((24, 3)), views={0.0: None})
    assert ImageQuery.of_frame(frame, body, 0.0, with_pose=True).pose is not None
    assert ImageQuery.of_frame(frame, body, 0.0).pose is None
    with pytest.raises(ValueError, match="only unranked references"):  # the spec itself is refused
        replace(MeanBody.spec, ranked=True)
    with pytest.raises(ValueError, match="no view at yaw 90"):
        ImageQuery.of_frame(frame, body, 90)
