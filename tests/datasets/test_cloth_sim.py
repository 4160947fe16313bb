"""Garments simulated by MuJoCo: gravity, sliding, bounded and deterministic motion."""
import numpy as np
import pytest
import torch

from avatarbench.datasets.actions import ACTION_SECONDS, action_poses
from avatarbench.datasets.anny_body import LIGHT_TOPOLOGY, AnnyBody
from avatarbench.datasets.cloth import LOOSE_CLOTH_TYPES, ClothLayer
from avatarbench.datasets.cloth_sim import SIM_TIMESTEP, GarmentRig, drive_schedule
from avatarbench.datasets.dressing import SimulatedOutfit
from avatarbench.datasets.lbs import axis_angle_to_matrix, forward_kinematics
from avatarbench.datasets.skeleton import SMPL_PARENTS, part_index
from avatarbench.datasets.synthetic import PRESETS
from avatarbench.geometry import Mesh

pytestmark = pytest.mark.slow  # runs real pipelines end to end; `pytest -m "not slow"` skips it


@pytest.fixture(scope="module")
def light():
    body = AnnyBody(LIGHT_TOPOLOGY)
    v, j = body.rest_state(body.default_shape())
    return body, v[0].numpy(), j[0].numpy()


def _transforms(rotations: np.ndarray, joints: np.ndarray, transl: np.ndarray) -> np.ndarray:
    mats = axis_angle_to_matrix(torch.as_tensor(rotations))
    tr, _ = forward_kinematics(mats, torch.as_tensor(joints)[None].expand(len(rotations), -1, -1), SMPL_PARENTS)
    tr = tr.numpy()
    tr[:, :, :3, 3] += transl[:, None]
    return tr


def _canonical(rig: GarmentRig, weights, rest, transforms: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Garment vertices unposed through their body vertices' blended transforms."""
    g = rig.vertices
    blended = np.einsum("vj,jrc->vrc", weights[g], transforms)
    body = np.einsum("vrc,vc->vr", blended[:, :3, :3], rest[g]) + blended[:, :3, 3]
    return np.linalg.solve(blended[:, :3, :3], (positions - body)[..., None])[..., 0]


def test_loose_garments_hang_along_world_gravity_not_the_body(light):
    """The same joint rotations upright and upside down give different canonical coats: the
    slack falls towards the world's -Y. The static layer, which only sees joint rotations,
    gives identical ones."""
    body, rest, joints = light
    layer = ClothLayer("coat", rest, Mesh(rest, body.faces).vertex_normals(), joints, body.skinning_weights,
                       body.faces, seed=0)
    rig = GarmentRig(layer, rest, body.faces, body.skinning_weights, joints)
    steps = int(0.6 / SIM_TIMESTEP)
    canonical = []
    for flip in (0.0, np.pi):
        rot = np.zeros((steps, 24, 3))
        rot[:, part_index("pelvis")] = [0.0, 0.0, flip]  # about the body's front-back axis
        tr = _transforms(rot, joints, np.zeros((steps, 3)))
        sim = rig.simulate(tr, [steps - 1])
        canonical.append(_canonical(rig, body.skinning_weights, rest, tr[-1], sim.positions[0]))
    coat = np.concatenate([np.full(len(p.vertices), p.ease > 0) for p in rig.pieces])
    difference = np.linalg.norm(canonical[0] - canonical[1], axis=1)[coat]
    assert difference.mean() >= 0.005, difference.mean()
    # upside down, the coat's slack falls towards the head: up in the canonical frame
    assert canonical[1][coat, 1].mean() > canonical[0][coat, 1].mean() + 0.005
    upright, flipped = np.zeros((24, 3)), np.zeros((24, 3))
    flipped[part_index("pelvis")] = [0.0, 0.0, np.pi]
    np.testing.assert_array_equal(layer.displacement(upright), layer.displacement(flipped))


@pytest.mark.parametrize("cloth", ["shortlong", "baggy"])
def test_a_shirt_hem_rises_when_the_arms_go_up(light, cloth):
    body, rest, joints = light
    outfit = SimulatedOutfit(body, body, body.default_shape(), cloth, seed=0)
    seq = outfit.sequence("arm_raise", 10)  # arms down at frame 0, up at frame 5
    top = next(p for p in outfit.rig.pieces if p.name.startswith("top"))
    trunk = np.isin(body.skinning_weights[top.vertices].argmax(axis=1),
                    [part_index(p) for p in ("pelvis", "spine1", "spine2", "spine3")])
    heights = rest[top.vertices, 1]
    hem = top.vertices[trunk & (heights < heights[trunk].min() + 0.03)]
    assert len(hem) >= 4
    rise = seq.v_cano[5, hem, 1].mean() - seq.v_cano[0, hem, 1].mean()
    assert rise >= 0.005, rise
    # and it comes back down when the arms do
    assert seq.v_cano[9, hem, 1].mean() < seq.v_cano[5, hem, 1].mean() - 0.003


def test_frames_are_recorded_at_a_frame_rate_on_the_action_poses(light):
    _, _, joints = light
    rot, transl, record, fps = drive_schedule("walk", 6, joints, phase=0.25)
    assert fps == pytest.approx(6 / ACTION_SECONDS["walk"])
    np.testing.assert_allclose(np.diff(record) * SIM_TIMESTEP, 1 / fps, atol=SIM_TIMESTEP)
    expected, expected_transl = action_poses("walk", 6, joints, phase=0.25)
    np.testing.assert_allclose(rot[record], expected, atol=1e-9)  # 0.2 s a frame: whole steps
    np.testing.assert_allclose(transl[record], expected_transl, atol=1e-9)
    assert np.abs(rot[0]).max() == 0.0  # the sequence starts at rest, where the cloth settles
    # the body moves smoothly into the first pose: no jump between steps before it
    assert np.abs(np.diff(rot[: record[0] + 1], axis=0)).max() < 0.02
    with pytest.raises(ValueError, match="not a motion"):
        drive_schedule("random_pose", 4, joints)


def _every_simulated_action() -> list[str]:
    return sorted({a for p in PRESETS.values() if p.garments == "simulated" for a in p.actions})


@pytest.mark.parametrize("action", _every_simulated_action())
def test_the_simulator_stays_finite_and_bounded_on_every_preset_action(light, action):
    """The loosest garment on every action any simulated preset uses: finite positions, no
    vertex moving more than 10 cm in a 4 ms step (a diverging cloth moves metres; the most
    measured on `default` is 5.7 cm, cloth snapping back round an arm in jumping jacks), cloth
    near its body vertices."""
    body, _, _ = light
    outfit = SimulatedOutfit(body, body, body.default_shape(), LOOSE_CLOTH_TYPES[0], seed=1)
    seq = outfit.sequence(action, 8, phase=0.3)
    assert np.isfinite(seq.v_posed).all()
    assert seq.simulation["max_step_move_m"] < 0.10, seq.simulation
    offset = np.linalg.norm(seq.v_posed - seq.v_body, axis=2)
    assert offset.max() < 0.25  # tethered: nothing flies off the body


def test_simulation_is_deterministic(light):
    body, _, _ = light
    a = SimulatedOutfit(body, body, body.default_shape(), "coat", seed=2).sequence("run", 4)
    b = SimulatedOutfit(body, body, body.default_shape(), "coat", seed=2).sequence("run", 4)
    np.testing.assert_array_equal(a.v_posed, b.v_posed)
    np.testing.assert_array_equal(a.v_cano, b.v_cano)


def test_pieces_hang_from_where_garments_hold(light):
    body, rest, joints = light
    layer = ClothLayer("shortlong", rest, Mesh(rest, body.faces).vertex_normals(), joints, body.skinning_weights,
                       body.faces, seed=0)
    rig = GarmentRig(layer, rest, body.faces, body.skinning_weights, joints)
    names = sorted(p.name.rstrip("0123456789") for p in rig.pieces)
    assert names == ["top", "trousers"]
    for piece in rig.pieces:
        assert piece.pinned.any() and not piece.pinned.all()
        pinned_heights = rest[piece.vertices[piece.pinned], 1]
        assert pinned_heights.min() > np.median(rest[piece.vertices, 1])  # held at the top
        if piece.name.startswith("trousers"):  # the waistband, on the pelvis and lower spine
            parts = set(piece.pin_parts[piece.pinned])
            assert parts <= {part_index("pelvis"), part_index("spine1"), part_index("left_hip"),
                             part_index("right_hip")}, parts
    # tight garments get little rope, loose ones up to a decimetre
    assert max(p.tether.max() for p in rig.pieces) < 0.02
    coat = GarmentRig(ClothLayer("coat", rest, Mesh(rest, body.faces).vertex_normals(), joints,
                                 body.skinning_weights, body.faces, seed=0), rest, body.faces, body.skinning_weights,
                      joints)
    assert max(p.tether.max() for p in coat.pieces) > 0.08


def test_garments_on_a_finer_topology_follow_the_simulated_coarse_body():
    """The default topology is dressed by carrying the coarse simulation onto it: the fine
    clothed frame lies on the coarse clothed frame's surface (within the coarse mesh's own
    approximation of the fine body)."""
    from avatarbench.metrics.distances import point_to_surface

    fine, coarse = AnnyBody(), AnnyBody(LIGHT_TOPOLOGY)
    shape = fine.default_shape()
    seq_fine = SimulatedOutfit(fine, coarse, shape, "coat", seed=0).sequence("walk", 3)
    seq_coarse = SimulatedOutfit(coarse, coarse, shape, "coat", seed=0).sequence("walk", 3)
    body_gap = point_to_surface(seq_fine.v_body[1], Mesh(seq_coarse.v_body[1], coarse.faces))
    cloth_gap = point_to_surface(seq_fine.v_posed[1], Mesh(seq_coarse.v_posed[1], coarse.faces))
    assert np.median(cloth_gap) < np.median(body_gap) + 0.004
    assert np.isfinite(seq_fine.v_posed).all() and seq_fine.v_posed.shape[1] == fine.n_vertices


def test_trousers_pull_flat_over_a_bending_knee_and_bunch_behind_it(light):
    """Fold pattern follows the pose at the cloth's scale: as the knee bends in a squat the
    trouser leg is pulled tight over the kneecap and gathers in the back of the knee."""
    body, rest, joints = light
    outfit = SimulatedOutfit(body, body, body.default_shape(), "longlong", seed=0)
    seq = outfit.sequence("squat", 10)  # knee 0 degrees at frame 0, 26-68 at frames 2-4
    normals = Mesh(rest, body.faces).vertex_normals()
    knee = (np.linalg.norm(rest - joints[part_index("left_knee")], axis=1) < 0.09) & (outfit.garment_labels >= 0)
    front, back = knee & (normals[:, 2] > 0.3), knee & (normals[:, 2] < -0.3)
    offset = np.einsum("tvc,vc->tv", seq.v_cano - rest, normals)  # off the body along its normal
    bent = slice(2, 5)
    assert offset[bent, front].mean() < 0.5 * offset[0, front].mean()
    assert offset[bent, back].mean() > 1.5 * offset[0, back].mean()


@pytest.fixture(scope="module")
def shortlong_twist(light):
    body = light[0]
    outfit = SimulatedOutfit(body, body, body.default_shape(), "shortlong", seed=0)
    return outfit, outfit.sequence("twist", 10)  # the spine twists one way (frames 1-4), then the other (6-9)


def _turn_about_vertical_m(v_cano: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """(T,) mean arc length in metres that vertices (T, n, 3) have turned about the body's
    vertical axis from their rest positions (n, 3), counter-clockwise seen from above."""
    turn = np.arctan2(v_cano[..., 0], v_cano[..., 2]) - np.arctan2(rest[:, 0], rest[:, 2])
    return (np.unwrap(turn, axis=0) * np.linalg.norm(rest[:, [0, 2]], axis=1)).mean(axis=1)


def test_a_shirt_hem_turns_around_the_waist_in_a_twist(light, shortlong_twist):
    body, rest, _ = light
    outfit, seq = shortlong_twist
    top = next(p for p in outfit.rig.pieces if p.name.startswith("top"))
    trunk = np.isin(body.skinning_weights[top.vertices].argmax(axis=1),
                    [part_index(p) for p in ("pelvis", "spine1", "spine2", "spine3")])
    heights = rest[top.vertices, 1]
    hem = top.vertices[trunk & (heights < heights[trunk].min() + 0.03)]
    shift = _turn_about_vertical_m(seq.v_cano[:, hem], rest[hem])
    assert shift[3] > 0.01 and shift[8] < -0.01  # the hem turns with the twist, both ways


def test_a_waistband_shifts_around_the_waist_in_a_twist(light, shortlong_twist):
    """The trousers' waistband is held by the waist above the hips and the pelvis below: as
    the spine twists, its top turns over the skin with the waist, both ways."""
    _, rest, _ = light
    outfit, seq = shortlong_twist
    trousers = next(p for p in outfit.rig.pieces if p.name.startswith("trousers"))
    heights = rest[trousers.vertices, 1]
    band = trousers.vertices[heights > heights.max() - 0.02]
    assert len(band) >= 8
    shift = _turn_about_vertical_m(seq.v_cano[:, band], rest[band])
    assert shift[3] > 0.005 and shift[8] < -0.005, shift


def test_loose_sleeves_hang_under_the_arm_and_slide_down_it_as_it_rises(light):
    """Gravity acts across a hanging or level arm and along a raised one: a baggy sleeve sags
    (the cloth stands further off the arm's underside than off its top), and once the arm is
    raised past level the forearm's sleeve slides down it, towards the elbow."""
    body, rest, joints = light
    outfit = SimulatedOutfit(body, body, body.default_shape(), "baggy", seed=0)
    seq = outfit.sequence("arm_raise", 10)  # shoulders raised 0, 10, 38, 72, 100, 110 degrees at frames 0-5
    part = body.skinning_weights.argmax(axis=1)
    sleeve = np.isin(part, [part_index("left_shoulder"), part_index("left_elbow")]) & (outfit.garment_labels >= 0)
    for frame, ratio in ((0, 1.5), (2, 2.0)):  # the arm hanging in the rest A-pose, then raised 38 degrees
        normals = Mesh(seq.v_body[frame], body.faces).vertex_normals()
        gap = np.linalg.norm(seq.v_posed[frame] - seq.v_body[frame], axis=1)
        top, under = sleeve & (normals[:, 1] > 0.5), sleeve & (normals[:, 1] < -0.5)
        assert gap[under].mean() > ratio * gap[top].mean(), (frame, gap[under].mean(), gap[top].mean())
    forearm = (part == part_index("left_elbow")) & (outfit.garment_labels >= 0)
    to_wrist = joints[part_index("left_wrist")] - joints[part_index("left_elbow")]
    along = ((seq.v_cano[:, forearm] - rest[forearm]) @ (to_wrist / np.linalg.norm(to_wrist))).mean(axis=1)
    assert along[0] > -0.004 and along[3:6].min() < -0.008, along
