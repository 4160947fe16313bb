"""LVD's official-code design (issue 18, item 9): the scan scaled to a height, the 7-channel
squared-distance grid, the encoder of 7 weight-normalised blocks and the 6-layer head."""
import numpy as np
import pytest
import torch

from avatarbench.datasets.scan import SQUARED_DISTANCE_CLAMPS, ScanBox, distance_grid, squared_distance_channels
from avatarbench.methods.nn.vertex_descent import DisplacementField
from avatarbench.methods.nn.voxel_encoder import IFNetEncoder, LVDVoxelEncoder, sample_grid


def _box_points(rng, lo, hi, n=2000):
    return rng.uniform(lo, hi, (n, 3))


def test_height_normalisation_scales_the_vertical_extent_and_centres_the_bounding_box():
    rng = np.random.default_rng(0)
    pts = _box_points(rng, [0.2, -0.1, 1.0], [0.7, 1.7, 1.4])
    box = ScanBox.of_height(pts, 1.5)
    n = box.normalise(pts)
    assert n[:, 1].max() - n[:, 1].min() == pytest.approx(1.5)
    np.testing.assert_allclose(n.max(0) + n.min(0), 0.0, atol=1e-12)  # bounding box centred on 0
    np.testing.assert_allclose(box.denormalise(n), pts, atol=1e-12)
    # the scale is the same on every axis: lengths keep their ratios
    extent = pts.max(0) - pts.min(0)
    np.testing.assert_allclose(n.max(0) - n.min(0), extent * 1.5 / extent[1], rtol=1e-12)
    with pytest.raises(ValueError, match="vertical extent"):
        ScanBox.of_height(np.c_[pts[:, 0], np.zeros(len(pts)), pts[:, 2]])


def test_squared_distance_channels_encode_the_squared_distance_to_the_nearest_point():
    r, extent = 9, 0.8
    point = np.array([[0.4, 0.0, -0.2]])
    box = ScanBox(np.zeros(3), 1.0)
    grid = squared_distance_channels(point, box, r, extent)
    assert grid.shape == (7, r, r, r) and grid.dtype == np.float32
    axis = np.linspace(-extent, extent, r)
    z, y, x = np.meshgrid(axis, axis, axis, indexing="ij")  # grids are indexed [z, y, x]
    d = (x - 0.4) ** 2 + y ** 2 + (z + 0.2) ** 2
    np.testing.assert_allclose(grid[-1], d, rtol=1e-6, atol=1e-7)
    for k, (clamp, scale) in enumerate(SQUARED_DISTANCE_CLAMPS):
        np.testing.assert_allclose(grid[k], np.minimum(d, clamp) * scale, rtol=1e-6, atol=1e-6)
    # the voxel on the point (x index 6 is 0.4, y index 4 is 0, z index 3 is -0.2) is zero in every channel
    np.testing.assert_allclose(grid[:, 3, 4, 6], 0.0, atol=1e-12)
    # the bands saturate: each reaches clamp x scale far from the point
    assert [float(grid[k].max()) for k in range(6)] == pytest.approx([c * s for c, s in SQUARED_DISTANCE_CLAMPS])
    with pytest.raises(ValueError, match="extent"):
        squared_distance_channels(point, box, r, 0.0)
    with pytest.raises(ValueError, match="NaN"):
        squared_distance_channels(np.array([[np.nan, 0, 0]]), box, r)


def test_the_truncated_distance_grid_is_unchanged_by_the_shared_voxel_centres():
    rng = np.random.default_rng(1)
    pts = rng.normal(0, 0.3, (500, 3))
    box = ScanBox.of_points(pts)
    grid = distance_grid(pts, box, 12, truncation=0.1)
    axis = np.linspace(-1, 1, 12)
    centre = np.array([axis[2], axis[5], axis[7]])  # (x, y, z) of voxel [z=7, y=5, x=2]
    nearest = np.linalg.norm(box.normalise(pts) - centre, axis=1).min()
    assert grid[7, 5, 2] == pytest.approx(min(nearest, 0.1), rel=1e-6)


def test_official_encoder_halves_the_resolution_per_block_from_a_strided_first_block():
    torch.manual_seed(0)
    enc = LVDVoxelEncoder((4, 4, 4, 4, 4), in_channels=7, extent=0.8)
    grid = torch.rand(2, 7, 32, 32, 32)
    volumes = enc(grid)
    assert [v.shape[-1] for v in volumes] == [32, 16, 8, 4, 2, 1]
    assert [v.shape[1] for v in volumes] == [7, 4, 4, 4, 4, 4]
    assert enc.feature_size == 7 + 5 * 4  # one offset: the point only
    # every conv is weight-normalised, two per block
    convs = [m for m in enc.modules() if isinstance(m, torch.nn.Conv3d)]
    assert len(convs) == 10 and all(torch.nn.utils.parametrize.is_parametrized(c, "weight") for c in convs)
    # the features begin with the input grid read at the point, in the grid's +-0.8 cube
    axis = torch.linspace(-0.8, 0.8, 32)
    pts = axis[torch.tensor([[3, 17, 30], [0, 31, 12]])][None].expand(2, -1, -1).contiguous()
    feats = enc.features(volumes, pts)
    assert feats.shape == (2, 2, enc.feature_size)
    want = torch.stack([grid[:, :, 30, 17, 3], grid[:, :, 12, 31, 0]], dim=1)
    assert torch.allclose(feats[..., :7], want, atol=1e-6)


def test_ifnet_encoder_reads_the_unit_cube_as_before():
    enc = IFNetEncoder((4, 8), displacement=0.0)
    grid = torch.rand(1, 1, 8, 8, 8)
    pts = torch.rand(1, 6, 3) * 2 - 1
    assert torch.allclose(enc.features(enc(grid), pts)[..., :1], sample_grid(grid, pts))


def test_displacement_field_widths_of_the_paper_and_of_the_official_head():
    paper = DisplacementField(10, n_vertices=5, width=16)
    linears = [m for m in paper.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(13, 16), (16, 16), (16, 15)]
    # the parameter names of the paper's head are those checkpoints store
    assert {k.split(".parametrizations")[0].removesuffix(".bias") for k in paper.state_dict()} == {"hidden.0", "hidden.2", "out"}
    official = DisplacementField(10, n_vertices=5, hidden=DisplacementField.official_widths(16))
    linears = [m for m in official.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [
        (13, 16), (16, 32), (32, 32), (32, 32), (32, 32), (32, 15)]
    assert DisplacementField.official_widths(2048) == (2048, 4096, 4096, 4096, 4096)
    feats, pts = torch.rand(2, 5, 10), torch.rand(2, 5, 3)
    full = official(feats, pts)
    assert torch.allclose(official.diagonal(feats, pts), full[:, torch.arange(5), torch.arange(5)], atol=1e-5)
    with pytest.raises(ValueError, match="hidden widths"):
        DisplacementField(10, 5, hidden=(16, 0))


def test_squared_distances_on_torch_equal_the_kd_tree():
    rng = np.random.default_rng(2)
    pts = rng.normal(0, 0.3, (700, 3))
    box = ScanBox.of_height(pts)
    kd = squared_distance_channels(pts, box, 10)
    brute = squared_distance_channels(pts, box, 10, device="cpu")
    np.testing.assert_allclose(brute, kd, rtol=1e-5, atol=1e-7)


def test_training_points_around_the_body_use_every_vertex_before_repeating_one():
    from avatarbench.methods.lvd import training_points

    rng = np.random.default_rng(0)
    centres = rng.uniform(-0.5, 0.5, (40, 3))
    # 100 near points from 40 centres without noise: each centre 2 or 3 times
    pts = training_points(centres, 120, 100 / 120, 0.0, rng, extent=0.8, distinct=True)
    near, uniform = pts[:100], pts[100:]
    hits = np.abs(near[:, None] - centres[None].astype(np.float32)).max(-1) < 1e-6
    counts = hits.sum(0)
    assert hits.sum(1).tolist() == [1] * 100 and sorted(set(counts.tolist())) == [2, 3]
    assert np.all(hits[:40].sum(0) == 1)  # the first 40 are one permutation: every centre once
    assert np.abs(uniform).max() <= 0.8 and np.abs(uniform).max() > 0.5
    # with replacement (the default, the paper's text): uniform points fill [-1, 1]
    pts = training_points(centres, 2000, 0.0, 0.0, np.random.default_rng(1))
    assert np.abs(pts).max() > 0.95


# the official design at a size a CPU test can train: 16^3, 4 blocks, width 16
TINY_OFFICIAL = {"grid_resolution": 16, "encoder_channels": [4, 4, 4, 4], "width": 16, "epochs": 3,
                 "decay_epochs": 1, "points_per_scan": 88, "fit": "none", "uncertainty_samples": 2, "spread_inits": 2,
                 "augment_variants": 0, "augment_yaw_step_deg": 0}


@pytest.mark.slow
def test_the_official_preset_trains_and_descends_a_fixed_ten_iterations(tmp_path):
    from avatarbench.benchmarks.runner import training_data
    from avatarbench.datasets.synthetic import SyntheticCape, synthesize
    from avatarbench.methods.base import ScanQuery
    from avatarbench.methods.lvd import LVD
    from avatarbench.methods.observations import observe
    from avatarbench.testing import TINY_DATASET

    official = LVD.spec.presets["official"]
    assert (official["network"], official["voxel_input"], official["near_points_around"]) == (
        "official", "squared-distance", "body")
    assert official["tolerance_m"] == 0.0 and official["max_iterations"] == 10 and official["adam_beta1"] == 0.5
    data = SyntheticCape(synthesize("smoke", seed=0, data_dir=tmp_path, overrides=TINY_DATASET, progress=False))
    lvd = LVD(**{**official, **TINY_OFFICIAL})
    lvd.prepare(training_data(data, LVD, 0))
    assert isinstance(lvd.encoder, LVDVoxelEncoder) and lvd.encoder.feature_size == 7 + 16
    assert len([m for m in lvd.field.modules() if isinstance(m, torch.nn.Linear)]) == 6
    assert np.isfinite(lvd.losses).all() and lvd.losses[-1] < lvd.losses[0]
    ref = next(data.frame_refs(data.test_subjects[0]))
    frame = observe(data.load(ref), LVD.spec, 0, test=True)
    out = lvd.predict(ScanQuery(frame.scan_points, data.body_model))
    assert out.trace.iterations == 10 and not out.trace.converged  # tolerance 0: never stops early
    forward = out.stages["forward"].vertices
    assert forward.shape == frame.body.vertices.shape and np.isfinite(forward).all()
    # the result is in metres around the scan: the official normalisation is undone
    box = ScanBox.of_height(frame.scan_points)
    assert np.abs(forward.mean(0) - box.centre).max() < 0.8 * box.half_size
