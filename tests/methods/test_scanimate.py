"""SCANimate: the pose mask, the distorted-triangle removal, the contract and learning a surface."""
import numpy as np
import pytest
import torch

from avatarbench.datasets.skeleton import SMPL_PARENTS
from avatarbench.methods.nn.scanimate_networks import (boundary_triangles, convex_triangles, distorted_triangles,
                                                       masked_pose, pose_features, pose_map)
from avatarbench.methods.scanimate import SCANimate, filter_pose


def _ancestors(k: int, depth: int | None = None) -> list[int]:
    """The ancestors of joint k, nearest first (at most ``depth``), walked from the parents."""
    out, a = [], SMPL_PARENTS[k]
    while a >= 0 and (depth is None or len(out) < depth):
        out.append(a)
        a = SMPL_PARENTS[a]
    return out


@pytest.mark.parametrize("bone", range(24))
def test_pose_mask_of_a_point_on_one_bone_covers_exactly_the_joints_it_is_an_ancestor_or_itself_of(bone):
    # the official convention (lib/net_util.py get_posemap 'both', n_traverse 4): the mask of
    # joint k's pose is the point's weight on k and on k's first 4 ancestors; so a point bound
    # to `bone` sees the pose of k exactly when bone is k or one of k's 4 nearest ancestors
    w = torch.zeros(1, 1, 24)
    w[0, 0, bone] = 1.0
    mask = (w @ pose_map())[0, 0]  # entry k - 1 for joint k (the root's pose is no input)
    expected = {k for k in range(1, 24) if bone == k or bone in _ancestors(k, 4)}
    assert {k for k in range(1, 24) if mask[k - 1] > 0} == expected
    for k in expected:  # normalised over the joint and the ancestors its column counts
        assert mask[k - 1].item() == pytest.approx(1.0 / (1 + len(_ancestors(k, 4))))


def test_pose_mask_sums_the_weights_over_a_joint_and_its_ancestors():
    w = torch.rand(1, 5, 24, generator=torch.Generator().manual_seed(0))
    mask = (w @ pose_map(n_traverse=24))[0]
    for k in range(1, 24):
        chain = [k] + _ancestors(k)
        assert torch.allclose(mask[:, k - 1], w[0][:, chain].sum(-1) / len(chain), atol=1e-6)
    # the masked pose: every joint's 4 features scaled by its mask entry
    feats = torch.rand(1, 23, 4)
    masked = masked_pose(feats, w, pose_map()).reshape(1, 5, 23, 4)
    assert torch.allclose(masked, feats[:, None] * (w @ pose_map())[..., None], atol=1e-6)


def test_pose_features_are_quaternions_less_the_identity():
    pose = torch.zeros(1, 24, 3)
    assert torch.allclose(pose_features(pose), torch.zeros(1, 23, 4), atol=1e-6)
    pose[0, 5] = torch.tensor([0.0, 0.0, np.pi])  # a half turn about z: q = (0, 0, 1, 0)
    assert torch.allclose(pose_features(pose)[0, 4], torch.tensor([0.0, 0.0, 1.0, -1.0]), atol=1e-6)


def test_test_pose_filter_zeroes_hands_and_feet_and_clips_wrists_and_ankles():
    pose = np.full((24, 3), 0.5)
    out = filter_pose(pose)
    assert np.all(out[[10, 11, 22, 23]] == 0) and np.all(out[[20, 21]] == 0.1) and np.all(out[[7, 8]] == 0.2)
    assert np.all(out[[1, 4, 16, 18]] == 0.5) and np.all(pose == 0.5)  # the rest as given, input untouched


def test_distorted_triangle_removal_drops_3x_stretch_and_keeps_1_5x():
    posed = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 0, 0], [6, 0, 0], [5, 1, 0]], dtype=float)
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    canonical = posed.copy()
    canonical[1, 0] = 3.0  # edge 0-1 of the first triangle stretched 3x
    canonical[4, 0] = 6.5  # edge 3-4 of the second stretched 1.5x
    assert distorted_triangles(posed, canonical, faces, max_stretch=2.0).tolist() == [True, False]
    shrunk = posed.copy()
    shrunk[1, 0] = 0.05  # an edge shrunk to 5 %: dropped too (the official min ratio 0.1)
    assert distorted_triangles(posed, shrunk, faces).tolist() == [True, False]


def test_concave_triangles_get_the_looser_stretch_threshold():
    posed = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=float)
    faces = np.array([[0, 1, 2]])
    for stretch, dropped_convex, dropped_concave in ((1.5, False, False), (2.5, True, False), (3.5, True, True)):
        canonical = posed.copy()
        canonical[1, 0] = stretch
        assert distorted_triangles(posed, canonical, faces, convex=np.array([True])).tolist() == [dropped_convex]
        assert distorted_triangles(posed, canonical, faces, convex=np.array([False])).tolist() == [dropped_concave]


@pytest.mark.parametrize("radius, inward, convex", [(0.5, False, True), (0.05, False, True), (0.2, True, True),
                                                    (0.05, True, False)])
def test_convexity_flag_of_spheres(radius, inward, convex):
    # on a sphere of radius r with normals +-x / r, (dv . dn) / |dv|^2 = +-1 / r on every edge, so
    # H = +-1 / (20 r) + 0.5; a vertex is convex when -H < 0.2: all but concave spheres (inward
    # normals) of radius under 1 / 14 m
    from avatarbench.geometry import icosphere

    sphere = icosphere(radius, 2)
    normals = sphere.vertices / radius * (-1 if inward else 1)
    assert convex_triangles(sphere.vertices, sphere.faces, normals).all() == convex
    assert convex_triangles(sphere.vertices, sphere.faces, normals).any() == convex


def test_boundary_ring_of_a_removed_triangle_is_dropped():
    # an octahedron (closed): removing one face leaves its three corners on the boundary, so every
    # face touching one of them goes (all but the opposite face)
    faces = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    assert not boundary_triangles(faces).any()
    rest = faces[1:]
    ring = boundary_triangles(rest)
    touches = np.isin(rest, faces[0]).any(1)
    assert ring.tolist() == touches.tolist() and not ring.all()


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="max_stretch"):
        SCANimate(**{**SCANimate.spec.presets["smoke"], "max_stretch": 0.5})
    for preset in SCANimate.spec.presets.values():
        SCANimate(**preset)


# ----- end to end (slow) ---------------------------------------------------------------------

# enough skinning steps (cheap) for weights that canonicalise; few SDF steps (the costly part)
# (5 fitting frames in batches of 2: 3 steps an epoch, so 150, 40 and 60 steps). 60 SDF steps
# leave pieces of the initial sphere around the body: the contract is checked on the body's piece
TINY_TRAINING = {"pretrain_epochs": 50.0, "cycle_epochs": 13.34, "sdf_epochs": 20.0, "spacing_cm": 6.0,
                 "components": "largest"}


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    # the small per-point networks gain nothing from a second thread on the shared 2-core
    # machine, and lose much to contention when other work runs
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.slow
def test_scanimate_passes_the_contract_check(data_dir, tiny):
    from avatarbench.testing import check_method

    # with the body prior, as the CPU suites run it (the learning test below learns from scratch)
    check_method(SCANimate, data_dir=data_dir, overrides={**TINY_TRAINING, "skinning_body_prior": True})


@pytest.mark.slow
def test_scanimate_learns_the_clothed_surface_of_one_subject(tiny):
    from avatarbench.geometry import box
    from avatarbench.methods.base import SubjectData
    from avatarbench.methods.body_lbs import BodyLBS
    from avatarbench.methods.queries import AvatarQuery
    from avatarbench.metrics.volume import iou

    sid = tiny.test_subjects[0]
    cloth = tiny.cloth_types(sid)[0]
    body, shape = tiny.subject_body(sid)
    refs = [r for r in tiny.split_frames(sid, "finetune") if r.cloth_type == cloth]
    subject = SubjectData(sid, cloth, body, shape, tiny.skinning_weights, tiny.faces, tuple(tiny.load(r) for r in refs))
    # smoke's steps on 5 frames (240, 80 and 120), the surface's largest piece: what ~200 steps
    # learn of the body, without the remnants of the initial sphere that they leave elsewhere
    method = SCANimate(seed=0, **{**SCANimate.spec.presets["smoke"], "pretrain_epochs": 80.0, "cycle_epochs": 26.67,
                                  "sdf_epochs": 40.0, "components": "largest"})
    method.fit(subject)
    assert 0.5 < method.kept_share <= 1.0  # the removal drops some triangles, not most
    reference = BodyLBS()
    reference.fit(subject)
    ours, floor, blob = [], [], []
    for ref in tiny.split_frames(sid, "interpolation")[:3]:
        frame = tiny.load(ref)
        query = AvatarQuery.of_frame(frame)
        ours.append(iou(method.predict(query), frame.clothed).iou)
        floor.append(iou(reference.predict(query), frame.clothed).iou)
        lo, hi = frame.clothed.bounds()
        blob.append(iou(box(hi - lo, 0.5 * (lo + hi)), frame.clothed).iou)
    # The posed unclothed body lies inside the coat, so its IoU (about 0.8 here) is its share of
    # the clothed volume. A surface learnt in ~200 CPU steps from scratch must come close to it
    # (80 % of it: a coat-shaped surface that misses the folds) and be a body shape, not a blob:
    # above the IoU of the ground truth's own bounding box (the best axis-aligned blob holding it)
    assert np.mean(ours) > 0.8 * np.mean(floor), (ours, floor)
    assert np.mean(ours) > np.mean(blob), (ours, blob)


def test_stage_steps_are_epochs_of_batches_so_a_scaled_schedule_keeps_its_shape():
    smoke = SCANimate(**SCANimate.spec.presets["smoke"])
    # the smoke subject's 22 fitting frames in batches of 2: 11 steps an epoch; smoke's stages are
    # the official 80 / 200 / 1000 epochs x 0.019
    p = smoke.params
    assert [p.pretrain_epochs / 80, p.cycle_epochs / 200, p.sdf_epochs / 1000] == pytest.approx([0.019] * 3)
    assert [smoke._steps(e, 22) for e in (p.pretrain_epochs, p.cycle_epochs, p.sdf_epochs)] == [17, 42, 209]
    assert smoke._steps(10.91 * 4, 22) == 480 and smoke._steps(1e-3, 22) == 1
    assert smoke._steps(80.0, 5) == 240  # the official 80 epochs of 3 steps
    cpu = SCANimate(**SCANimate.spec.presets["cpu"]).params  # the official shape too, x 0.0028
    assert [cpu.pretrain_epochs / 80, cpu.cycle_epochs / 200, cpu.sdf_epochs / 1000] == pytest.approx([0.0028] * 3)
