"""Training-data augmentation in LVD (voxel), lvd-image and the parameter regressor: a scan and
its ground-truth vertices turn together, each epoch draws one version of every source, grids
are cached, training stays deterministic, and bad values are refused."""
import numpy as np
import pytest

from avatarbench.datasets.augmentation import yaw_matrix
from avatarbench.methods.lvd import LVD, ScanExample, _ScanDraws
from avatarbench.methods.lvd_image import LVDImage
from avatarbench.methods.param_regressor import ParamRegressor
from avatarbench.methods.params import ParameterError

TINY_LVD = {"grid_resolution": 16, "encoder_channels": [4, 8, 8], "width": 64, "epochs": 6, "decay_epochs": 3,
            "points_per_scan": 64}
TINY_LVD_IMAGE = {"epochs": 3, "decay_epochs": 1}
TINY_REGRESSOR = {"epochs": 2, "decay_epochs": 1}
# the augmentation of `paper`, cut to one variant (the cpu and smoke presets have none)
AUGMENTED = {"augment_variants": 1, "augment_pose_noise_rad": 0.1, "augment_yaw_step_deg": 60.0}


@pytest.fixture(scope="module")
def scan_and_body(body):
    """A scan of a posed body (noise, holes) and that body's vertices, in metres."""
    import torch

    from avatarbench.datasets.actions import action_poses
    from avatarbench.datasets.scan import scan_points
    from avatarbench.geometry import Mesh

    shape = torch.tensor([[0.4, 0.8, 0.5, 0.6, 0.5, 0.3]], dtype=torch.float64)
    rot, _ = action_poses("random_pose", 1, body.rest_joints(shape)[0].numpy(), phase=0.4)
    verts = body.pose(shape, torch.as_tensor(rot), torch.tensor([[0.2, 0.9, -0.3]])).vertices[0].numpy()
    scan = scan_points(Mesh(verts, body.faces), 4000, noise=0.003, n_holes=3, hole_radius=0.05, seed=1)
    return scan, verts


def _params(cls=LVD, preset="smoke", **over):
    return cls(**{**cls.spec.presets[preset], **over}).params


def _nearest(surface, vertices):
    from scipy.spatial import cKDTree

    return cKDTree(vertices).query(surface)[1]


def test_a_turned_example_turns_the_scan_and_its_targets_together(scan_and_body):
    scan, verts = scan_and_body
    p = _params(**TINY_LVD)
    base = ScanExample(scan, verts, p)
    nearest = _nearest(base.surface, base.vertices)
    for k in range(1, 6):
        ex = ScanExample(scan, verts, p, yaw_deg=60.0 * k)
        r = yaw_matrix(60.0 * k)
        # the same body vertex is nearest to every scan point: they turned as one
        np.testing.assert_array_equal(_nearest(ex.surface, ex.vertices), nearest)
        # about their own centres, the vertices (and the scan) are the originals turned
        centred = lambda x: x - x.mean(0)  # noqa: E731
        np.testing.assert_allclose(centred(ex.vertices), centred(base.vertices) @ r.T, atol=2e-6)
        np.testing.assert_allclose(centred(ex.surface), centred(base.surface) @ r.T, atol=2e-6)
        assert ex.clip == pytest.approx(base.clip, rel=1e-6)  # heights are unchanged
        assert not np.allclose(ex.vertices, base.vertices, atol=1e-3)
    full = ScanExample(scan, verts, p, yaw_deg=360.0)
    np.testing.assert_array_equal(full.vertices, base.vertices)
    np.testing.assert_array_equal(full.grid, base.grid)
    # half a turn about the box's centre mirrors x and z: the grid is the original flipped
    half = ScanExample(scan, verts, p, yaw_deg=180.0)
    np.testing.assert_allclose(half.grid, base.grid[:, ::-1, :, ::-1], atol=1e-6)


def test_each_epoch_draws_one_version_and_yaw_of_every_source_and_caches_grids(scan_and_body, monkeypatch):
    import avatarbench.methods.lvd as lvd_module

    scan, verts = scan_and_body
    p = _params(**TINY_LVD, augment_variants=1, augment_yaw_step_deg=90.0)
    shift = np.array([0.0, 0.0, 0.4])
    sources = [[(scan + i * shift, verts + i * shift), (0.9 * scan, 0.9 * verts)] for i in range(3)]
    draws = _ScanDraws(sources, p)
    assert draws.yaws == (0.0, 90.0, 180.0, 270.0)
    assert draws.upper_bound_bytes == 3 * min(2 * 4, p.epochs + p.decay_epochs) * 4 * 16 ** 3
    epoch = draws.draw(np.random.default_rng(5))
    rng = np.random.default_rng(5)
    variants, yaws = rng.integers(2, size=3), rng.integers(4, size=3)
    assert len(epoch) == 3
    for i, ex in enumerate(epoch):
        want = ScanExample(*sources[i][variants[i]], p, yaw_deg=90.0 * yaws[i])
        np.testing.assert_array_equal(ex.vertices, want.vertices)
        np.testing.assert_array_equal(ex.grid, want.grid)
    assert len(draws.cache) == 3 and draws.cached_bytes == 3 * 4 * 16 ** 3
    first = epoch[0].grid
    assert epoch[0].grid is first  # read from the cache, not computed again
    monkeypatch.setattr(lvd_module, "GRID_CACHE_BYTES", 0)
    uncached = _ScanDraws(sources, p)
    ex = uncached.example(1, 1, 2)
    np.testing.assert_array_equal(ex.grid, draws.example(1, 1, 2).grid)
    assert uncached.cache == {} and ex.grid is not ex.grid  # past the cap: computed on each read


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from avatarbench.datasets.synthetic import SyntheticCape, synthesize
    from avatarbench.testing import TINY_DATASET

    return SyntheticCape(synthesize("smoke", seed=0, data_dir=tmp_path_factory.mktemp("aug-data"),
                                    overrides=TINY_DATASET, progress=False))


@pytest.fixture(scope="module")
def train_of(data):
    """``train_of(cls)``: the training data of ``cls``'s inputs, cut to 3 frames of each of 2
    training subjects (two subjects, so shapes are interpolated), observed as the harness
    observes them (`benchmarks.runner.training_data`), cached per kind of input."""
    from avatarbench.methods.base import SubjectData, TrainData
    from avatarbench.methods.observations import observe

    cache = {}

    def get(cls):
        if cls.spec.inputs not in cache:
            subjects = []
            for sid in data.train_subjects[:2]:
                body, shape = data.subject_body(sid)
                cloth = data.cloth_types(sid)[0]
                refs = [r for r in data.split_frames(sid, "train") if r.cloth_type == cloth][:3]
                frames = tuple(observe(data.load(r), cls.spec, 0, test=False) for r in refs)
                subjects.append(SubjectData(sid, cloth, body, shape, data.skinning_weights, data.faces, frames))
            assert len(subjects) == 2
            cache[cls.spec.inputs] = TrainData(tuple(subjects), dataset_version=data.version)
        return cache[cls.spec.inputs]

    return get


def _prepared(cls, train, **params):
    m = cls(seed=2, **{**cls.spec.presets["smoke"], **params})
    m.prepare(train)
    return m


@pytest.mark.slow
def test_one_version_and_one_yaw_train_exactly_as_no_augmentation(train_of):
    """The augmented loop with nothing to draw (no variant, a full-turn yaw step) sees the same
    examples in the same order, from the same draws: its losses are the plain loop's."""
    train = train_of(LVD)
    plain = _prepared(LVD, train, **TINY_LVD, augment_variants=0, augment_yaw_step_deg=0.0)
    drawn = _prepared(LVD, train, **TINY_LVD, augment_variants=0, augment_yaw_step_deg=360.0)
    assert drawn.losses == plain.losses


@pytest.mark.slow
def test_lvd_variants_are_scanned_again_and_training_is_deterministic(train_of):
    from avatarbench.datasets.augmentation import training_variants
    from avatarbench.methods.observations import observe

    train = train_of(LVD)
    frames = [f for s in train.subjects for f in s.frames]
    lvd = LVD(seed=2, **{**LVD.spec.presets["smoke"], **TINY_LVD, **AUGMENTED})
    draws = lvd._augmented_scans(train, frames)
    assert [len(s) for s in draws.sources] == [2] * len(frames) and len(draws.yaws) == 6
    _, _, variant = next(training_variants(train.subjects, 1, lvd.params.augment_pose_noise_rad, 2))
    rescanned = observe(variant, LVD.spec, 2, test=False).scan_points
    np.testing.assert_array_equal(draws.sources[0][1][0], rescanned.astype(np.float32))
    np.testing.assert_array_equal(draws.sources[0][1][1], variant.body.vertices.astype(np.float32))
    assert draws.sources[0][0][0] is frames[0].scan_points  # version 0: the frame's own scan
    a = _prepared(LVD, train, **TINY_LVD, **AUGMENTED)
    b = _prepared(LVD, train, **TINY_LVD, **AUGMENTED)
    assert a.losses == b.losses and a.losses[-1] < a.losses[0]
    plain = _prepared(LVD, train, **TINY_LVD)
    assert plain.params.augment_variants == 0 and plain.params.augment_yaw_step_deg == 0.0  # smoke: none
    assert len(plain.losses) == len(a.losses) and plain.losses != a.losses


@pytest.mark.slow
@pytest.mark.parametrize("cls, tiny", [(LVDImage, TINY_LVD_IMAGE), (ParamRegressor, TINY_REGRESSOR)])
def test_image_methods_train_deterministically_on_one_drawn_version_per_frame(train_of, cls, tiny):
    train = train_of(cls)
    plain = _prepared(cls, train, **tiny)
    assert plain.params.augment_variants == 0  # the smoke preset keeps the image methods fast
    a = _prepared(cls, train, **tiny, augment_variants=1, augment_pose_noise_rad=0.1)
    b = _prepared(cls, train, **tiny, augment_variants=1, augment_pose_noise_rad=0.1)
    assert a.losses == b.losses
    # one version of each frame per epoch: as many steps as without variants
    assert len(a.losses) == len(plain.losses) and a.losses != plain.losses


def test_lvd_image_variants_bring_their_own_views(train_of):
    from avatarbench.methods.lvd_image import ViewExample

    from dataclasses import replace

    from avatarbench.methods.base import TrainData

    train = train_of(LVDImage)
    frames = list(train.subjects[0].frames[:2])
    sub = TrainData((replace(train.subjects[0], frames=tuple(frames)),))
    m = LVDImage(seed=2, **{**LVDImage.spec.presets["smoke"], "augment_variants": 2, "augment_pose_noise_rad": 0.1})
    per_source = m._variant_views(sub, frames)
    assert [len(v) for v in per_source] == [3, 3]
    for source, frame in zip(per_source, frames):
        assert all(len(views) == len(frame.views) and isinstance(views[0], ViewExample) for views in source)
        # the variants are other poses, rendered from other yaws
        assert not np.allclose(source[1][0].vertices, source[0][0].vertices, atol=1e-3)
        assert not np.array_equal(source[1][0].image, source[2][0].image)


def test_augmentation_defaults_to_none_and_bad_values_are_named():
    bare = {k: v for k, v in LVD.spec.presets["smoke"].items() if not k.startswith("augment_")}
    p = LVD(**bare).params
    assert (p.augment_variants, p.augment_pose_noise_rad, p.augment_yaw_step_deg) == (0, 0.0, 0.0)
    for cls, key, value in ((LVD, "augment_yaw_step_deg", 45.5), (LVD, "augment_yaw_step_deg", -60.0),
                            (LVD, "augment_variants", -1), (LVDImage, "augment_pose_noise_rad", -0.1),
                            (ParamRegressor, "augment_variants", -2),
                            (ParamRegressor, "augment_pose_noise_rad", float("inf"))):
        with pytest.raises(ParameterError, match=f"{key} must be"):
            cls(**{**cls.spec.presets["smoke"], key: value})
    with pytest.raises(ParameterError, match="unknown parameter.*augment_yaw_step_deg"):
        LVDImage(**{**LVDImage.spec.presets["smoke"], "augment_yaw_step_deg": 60.0})
