"""Simulated scans, their distance grids, the fitting preset and random poses."""
import dataclasses

import numpy as np
import pytest

from avatarbench.datasets.scan import ScanBox, ScanSpec, check_scan, distance_grid, scan_points
from avatarbench.geometry import Mesh, icosphere


def test_scan_spec_scans_reproducibly_with_its_noise():
    sphere = icosphere(0.5, 5)
    spec = ScanSpec(n_points=4000, noise_m=0.004, holes=3)
    noisy = spec.scan(sphere, seed=1)
    assert noisy.shape == (4000, 3) and np.array_equal(noisy, spec.scan(sphere, seed=1))
    radial = np.linalg.norm(noisy, axis=1) - 0.5
    assert 0.003 < radial.std() < 0.005  # the radial part of isotropic 4 mm noise: 4 mm std


def test_bad_scans_are_named():
    with pytest.raises(ValueError, match="empty mesh"):
        scan_points(Mesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)))
    bad = icosphere(0.5, 1)
    with pytest.raises(ValueError, match="NaN"):
        scan_points(bad.with_vertices(np.where(np.arange(bad.n_vertices)[:, None] == 0, np.nan, bad.vertices)))
    with pytest.raises(ValueError, match="empty"):
        check_scan(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="NaN"):
        check_scan(np.array([[0.0, np.nan, 0.0]]))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        check_scan(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="no scan_points"):
        check_scan(None)
    with pytest.raises(ValueError, match="clutter_share"):
        ScanSpec(clutter_share=1.0)


def test_distance_grid_holds_the_distance_to_the_nearest_point_at_voxel_centres():
    box = ScanBox(np.zeros(3), 1.0)
    point = np.array([[0.0, 0.0, 0.0]])  # the centre voxel of an odd grid
    grid = distance_grid(point, box, 5, truncation=10.0)
    axis = np.linspace(-1, 1, 5)
    z, y, x = np.meshgrid(axis, axis, axis, indexing="ij")
    assert np.allclose(grid, np.sqrt(x**2 + y**2 + z**2), atol=1e-6)
    # indexing is [z, y, x]: a point off-centre in x only is nearest the voxels of x = 0.5
    grid = distance_grid(np.array([[0.5, 0.0, 0.0]]) * 2.0, ScanBox(np.zeros(3), 2.0), 5, truncation=10.0)
    assert grid[2, 2, 3] == pytest.approx(0.0, abs=1e-6) and grid[3, 2, 2] > 0.5
    assert distance_grid(point, box, 5, truncation=0.3).max() == pytest.approx(0.3)


def test_scan_box_is_centred_on_the_scan_and_keeps_metres_per_unit_fixed():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.2, 0.2, (5000, 3)) + [1.0, 1.0, -2.0]
    box = ScanBox.of_points(pts, half_size=1.2)
    assert np.allclose(box.centre, [1.0, 1.0, -2.0], atol=0.01)
    assert np.allclose(box.denormalise(box.normalise(pts)), pts)
    assert box.normalise(box.centre + [1.2, 0, 0])[0] == pytest.approx(1.0)


def test_wide_shape_spread_covers_the_phenotype_range_and_random_poses_are_reproducible():
    from avatarbench.datasets.actions import action_poses
    from avatarbench.datasets.anny_body import sample_adult_shapes
    from avatarbench.datasets.body import BodyModelError

    wide = sample_adult_shapes(400, seed=0, spread="wide").numpy()
    moderate = sample_adult_shapes(400, seed=0).numpy()
    assert wide[:, 3].min() < 0.05 and wide[:, 3].max() > 0.95  # weight over its whole range
    assert moderate[:, 3].min() >= 0.3 and moderate[:, 3].max() <= 0.7
    with pytest.raises(BodyModelError, match="unknown shape spread"):
        sample_adult_shapes(2, spread="extreme")
    joints = np.random.default_rng(0).normal(size=(24, 3))
    a, _ = action_poses("random_pose", 6, joints)
    b, _ = action_poses("random_pose", 6, joints)
    assert np.array_equal(a, b)
    assert np.linalg.norm(a[0] - a[1]) > 0.1  # frames are independent poses, not a smooth motion


def test_fitting_preset_has_validation_subjects_and_keeps_older_versions(tmp_path):
    from avatarbench.datasets.errors import DatasetError
    from avatarbench.datasets.synthetic import PRESETS, SyntheticCape, dataset_version, synthesize

    small = {"n_train_subjects": 2, "n_val_subjects": 1, "n_test_subjects": 1, "frames_per_action": 2}
    ds = SyntheticCape(synthesize("fitting", data_dir=tmp_path, overrides=small, progress=False))
    assert [len(ds.splits[k]) for k in ("train_subjects", "val_subjects", "test_subjects")] == [2, 1, 1]
    val = ds.splits["val_subjects"][0]
    assert ds.split_frames(val, "val") == list(ds.frame_refs(val))
    with pytest.raises(DatasetError, match="validation subject, not a training one"):
        ds.split_frames(val, "train")
    test = ds.splits["test_subjects"][0]
    assert ds.split_frames(test, "all") == list(ds.frame_refs(test))
    # the fields added for fitting enter the version only when set: smoke data stay valid
    smoke = PRESETS["smoke"]
    assert dataset_version(smoke, 0) == dataset_version(dataclasses.replace(smoke, shape_spread="moderate"), 0)
    assert dataset_version(smoke, 0) != dataset_version(dataclasses.replace(smoke, shape_spread="wide"), 0)
