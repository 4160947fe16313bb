"""Training-data augmentation (`avatarbench.datasets.augmentation`): yaw rotations, pose / shape
variants of registered clothed frames, and how the variants are drawn."""
import dataclasses

import numpy as np
import pytest
import torch

from avatarbench.datasets.augmentation import (check_augmentation, draw_pose, draw_shape, frame_variant,
                                               rotate_yaw, training_variants, unskin, yaw_matrix)
from avatarbench.datasets.frame import Frame
from avatarbench.datasets.lbs import skin
from avatarbench.geometry import Mesh


@pytest.fixture(scope="module")
def anny():
    from avatarbench.datasets.anny_body import LIGHT_TOPOLOGY, AnnyBody

    return AnnyBody(LIGHT_TOPOLOGY)


@pytest.fixture(scope="module")
def corrective_body(anny):
    """A linear-blend body on Anny's light mesh with shape blend shapes and (random, small)
    pose correctives, which Anny has not: variants must carry those too."""
    from avatarbench.datasets.body import LinearBlendBody, part_joint_regressor

    rng = np.random.default_rng(4)
    rest, joints = (t[0].numpy() for t in anny.rest_state(anny.default_shape()))
    n = len(rest)
    return LinearBlendBody(rest, rng.normal(0, 0.02, (n, 3, 2)), rng.normal(0, 0.002, (n, 3, 207)),
                           part_joint_regressor(rest, joints, anny.skinning_weights), anny.skinning_weights,
                           anny.faces)


SHAPES = {"anny": ([0.3, 0.8, 0.6, 0.7, 0.4, 0.3], [0.7, 0.78, 0.35, 0.5, 0.65, 0.1]),
          "corrective": ([0.5, -1.0], [-1.5, 0.8])}


def _pose(body, shape, phase):
    from avatarbench.datasets.actions import action_poses

    rot, _ = action_poses("random_pose", 1, body.rest_joints(torch.tensor(np.array([shape])))[0].numpy(), phase=phase)
    return np.asarray(rot[0], dtype=np.float64)


def _frame(body, shape, pose, transl, offset, action="walk", index=0) -> Frame:
    """A registered clothed frame built as the synthetic data builds one, in float64: the rest
    body plus a garment offset, skinned by the body's own bone transforms."""
    shape_t = torch.tensor(np.array([shape]), dtype=torch.float64)
    transl = np.asarray(transl, dtype=np.float64)
    posed = body.pose(shape_t, torch.as_tensor(pose)[None], torch.as_tensor(transl)[None])
    weights = torch.as_tensor(body.skinning_weights)
    from avatarbench.datasets.lbs import axis_angle_to_matrix

    rest = body.rest_vertices(shape_t)
    corr = body.pose_blend_offsets(shape_t, axis_angle_to_matrix(torch.as_tensor(pose)[None]))
    rest = (rest if corr is None else rest + corr)[0].numpy()
    canonical = rest + offset
    clothed = skin(torch.as_tensor(canonical)[None], weights, posed.bone_transforms)[0].numpy()
    mesh = lambda v: Mesh(v, body.faces)  # noqa: E731
    return Frame("subject00", "shirt", action, index, clothed=mesh(clothed), body=mesh(posed.vertices[0].numpy()),
                 canonical=mesh(canonical), pose=pose, transl=transl,
                 bone_transforms=posed.bone_transforms[0].numpy(), joints=posed.joints[0].numpy(),
                 scan_points=np.zeros((5, 3)))


def _offset(body, shape):
    """A garment: 1 to 3 cm out along the rest body's normals, varying over the body."""
    rest = body.rest_vertices(torch.tensor(np.array([shape]), dtype=torch.float64))[0].numpy()
    normals = Mesh(rest, body.faces).vertex_normals()
    return normals * (0.01 + 0.02 * np.random.default_rng(1).uniform(size=(len(rest), 1)))


@pytest.fixture(scope="module", params=["anny", "corrective"])
def case(request, anny, corrective_body):
    body = anny if request.param == "anny" else corrective_body
    shape, other = SHAPES[request.param]
    pose = _pose(body, shape, 0.21)
    frame = _frame(body, shape, pose, [0.05, 0.9, -0.1], _offset(body, shape))
    return body, np.array(shape), np.array(other), frame


def test_six_yaw_steps_of_60_degrees_are_the_identity_and_keep_distances():
    rng = np.random.default_rng(0)
    pts, centre = rng.normal(size=(50, 3)), np.array([0.3, -2.0, 0.7])
    turned = pts
    for _ in range(6):
        turned = rotate_yaw(turned, 60.0, centre)
    np.testing.assert_allclose(turned, pts, atol=1e-12)
    once = rotate_yaw(pts, 60.0, centre)
    d = lambda x: np.linalg.norm(x[:, None] - x[None], axis=-1)  # noqa: E731
    np.testing.assert_allclose(d(once), d(pts), atol=1e-12)
    np.testing.assert_allclose(once[:, 1], pts[:, 1], atol=1e-14)  # about the vertical axis: heights kept
    np.testing.assert_allclose(rotate_yaw(centre[None], 60.0, centre), centre[None], atol=1e-15)
    np.testing.assert_allclose(yaw_matrix(90.0) @ [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], atol=1e-15)  # +z to +x


def test_unskin_inverts_skinning(case):
    body, _, _, frame = case
    np.testing.assert_allclose(unskin(frame.clothed.vertices, body.skinning_weights, frame.bone_transforms)
                               - frame.canonical.vertices, 0.0, atol=1e-12)


def test_a_variant_in_the_frames_own_pose_and_shape_is_the_frame(case):
    body, shape, _, frame = case
    v = frame_variant(frame, body, shape, shape, frame.pose)
    for name in ("clothed", "body", "canonical"):
        np.testing.assert_allclose(getattr(v, name).vertices, getattr(frame, name).vertices, atol=1e-9)
    np.testing.assert_allclose(v.bone_transforms, frame.bone_transforms, atol=1e-9)
    np.testing.assert_allclose(v.joints, frame.joints, atol=1e-9)
    assert v.action == frame.action and v.scan_points is None and v.views is None and v.depth_points is None


def test_a_variants_body_is_the_body_model_in_the_new_shape_and_pose(case):
    body, shape, other, frame = case
    new_pose = _pose(body, shape, 0.64)
    v = frame_variant(frame, body, shape, other, new_pose, action="walk+aug1")
    posed = body.pose(torch.tensor(np.array([other])), torch.as_tensor(new_pose)[None],
                      torch.as_tensor(frame.transl)[None])
    np.testing.assert_allclose(v.body.vertices, posed.vertices[0].numpy(), atol=1e-12)
    np.testing.assert_allclose(v.joints, posed.joints[0].numpy(), atol=1e-12)
    np.testing.assert_allclose(v.bone_transforms, posed.bone_transforms[0].numpy(), atol=1e-12)
    np.testing.assert_array_equal(v.pose, new_pose)
    np.testing.assert_array_equal(v.transl, frame.transl)
    assert v.action == "walk+aug1" and (v.subject, v.index) == (frame.subject, frame.index)
    # the canonical mesh skins to the clothed one, as a dataset frame's does
    w = torch.as_tensor(body.skinning_weights)
    reskinned = skin(torch.tensor(v.canonical.vertices)[None], w, torch.as_tensor(v.bone_transforms)[None])
    np.testing.assert_allclose(reskinned[0].numpy(), v.clothed.vertices, atol=1e-12)
    assert np.abs(v.clothed.vertices - frame.clothed.vertices).max() > 0.05  # it did move


@pytest.mark.parametrize("reshape", [False, True])
def test_the_garments_rest_pose_offset_from_the_body_is_kept(case, reshape):
    body, shape, other, frame = case
    new_shape = other if reshape else shape
    new_pose = _pose(body, shape, 0.83)
    v = frame_variant(frame, body, shape, new_shape, new_pose)
    w = body.skinning_weights

    def rest_offset(f, s):
        from avatarbench.datasets.augmentation import _rest_body

        return unskin(f.clothed.vertices, w, f.bone_transforms) - _rest_body(body, s, f.pose)

    expected = _offset(body, SHAPES["anny" if body.shape_size == 6 else "corrective"][0])
    np.testing.assert_allclose(rest_offset(frame, shape), expected, atol=1e-9)
    np.testing.assert_allclose(rest_offset(v, new_shape), expected, atol=1e-9)
    # and so the posed garment sits as far outside the body as before, near enough (LBS bends it)
    gap = lambda f: np.linalg.norm(f.clothed.vertices - f.body.vertices, axis=1)  # noqa: E731
    assert abs(np.median(gap(v)) - np.median(gap(frame))) < 0.003


def test_drawn_poses_borrow_another_frames_limbs_and_keep_the_root():
    rng = np.random.default_rng(0)
    own, pool = np.zeros((24, 3)), [np.full((24, 3), 0.5), np.full((24, 3), -0.5)]
    own[0] = [0.1, 2.0, 0.0]
    exact = draw_pose(rng, own, pool, 0.0)
    np.testing.assert_array_equal(exact[0], own[0])
    assert any(np.array_equal(exact[1:], p[1:]) for p in pool)
    noisy = np.stack([draw_pose(rng, own, pool[:1], 0.1) for _ in range(400)])
    np.testing.assert_array_equal(noisy[:, 0], np.broadcast_to(own[0], (400, 3)))
    residual = noisy[:, 1:] - 0.5
    assert abs(residual.mean()) < 0.005 and abs(residual.std() - 0.1) < 0.003
    np.testing.assert_array_equal(draw_pose(rng, own, [], 0.0), own)


def test_drawn_shapes_lie_between_the_subject_and_another():
    rng = np.random.default_rng(0)
    own, others = np.array([0.2, 0.4, 0.6]), [np.array([0.8, 0.4, 0.0])]
    ts = []
    for _ in range(200):
        s = draw_shape(rng, own, others)
        t = (s - own)[0] / (others[0] - own)[0]
        np.testing.assert_allclose(s, own + t * (others[0] - own), atol=1e-12)
        ts.append(t)
    assert 0.0 <= min(ts) and max(ts) <= 1.0 and abs(np.mean(ts) - 0.5) < 0.06
    np.testing.assert_array_equal(draw_shape(rng, own, []), own)


def _subjects(anny):
    from avatarbench.methods.base import SubjectData

    out = []
    for k, (sid, shape) in enumerate((("subject00", SHAPES["anny"][0]), ("subject01", SHAPES["anny"][1]))):
        frames = tuple(_frame(anny, shape, _pose(anny, shape, 0.1 + 0.3 * i + 0.05 * k), [0.0, 0.9, 0.0],
                              _offset(anny, shape), index=i) for i in range(2))
        frames = tuple(dataclasses.replace(f, subject=sid) for f in frames)
        out.append(SubjectData(sid, "shirt", anny, torch.tensor([shape], dtype=torch.float64),
                               anny.skinning_weights, anny.faces, frames))
    return out


def test_training_variants_are_drawn_deterministically_and_named_apart(anny):
    from avatarbench.methods.observations import training_view_seed

    subjects = _subjects(anny)
    first = list(training_variants(subjects, 2, 0.1, seed=7))
    again = list(training_variants(subjects, 2, 0.1, seed=7))
    other = list(training_variants(subjects, 2, 0.1, seed=8))
    assert [(i, k) for i, k, _ in first] == [(i, k) for i in range(4) for k in (1, 2)]
    for (_, _, a), (_, _, b), (_, _, c) in zip(first, again, other):
        np.testing.assert_array_equal(a.clothed.vertices, b.clothed.vertices)
        np.testing.assert_array_equal(a.pose, b.pose)
        assert not np.array_equal(a.pose, c.pose)
    frames = [f for s in subjects for f in s.frames]
    for i, k, v in first:
        src = frames[i]
        assert v.action == f"walk+aug{k}" and v.subject == src.subject and v.scan_points is None
        np.testing.assert_array_equal(v.pose[0], src.pose[0])  # the root rotation is kept
        assert training_view_seed(0, v.subject, v.cloth_type, v.action, v.index) != \
            training_view_seed(0, src.subject, src.cloth_type, src.action, src.index)
    assert list(training_variants(subjects, 0, 0.1, seed=7)) == []


def test_bad_augmentation_values_are_named():
    check_augmentation(0, 0.0, 0.0)
    check_augmentation(5, 0.1, 60.0)
    check_augmentation(1, 0.0, 360.0)
    for args, key in (((-1, 0.0), "augment_variants"), ((1, -0.1), "augment_pose_noise_rad"),
                      ((1, float("nan")), "augment_pose_noise_rad"), ((1, 0.1, 7.0), "augment_yaw_step_deg"),
                      ((1, 0.1, -60.0), "augment_yaw_step_deg"), ((1, 0.1, 720.0), "augment_yaw_step_deg")):
        with pytest.raises(ValueError, match=key):
            check_augmentation(*args)
