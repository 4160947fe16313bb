"""Turned scans: `SyntheticPreset`'s ``root_yaw_deg`` / ``root_tilt_deg`` turn each frame's whole
body about its root joint, so that a scanned person need not face the scanner."""
import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from avatarbench.datasets.errors import DatasetError
from avatarbench.datasets.synthetic import PRESETS, dataset_version, root_turns

TURNED = dataclasses.replace(PRESETS["fitting"], root_yaw_deg=180.0, root_tilt_deg=20.0, frames_per_action=64)


def test_turns_cover_every_heading_and_tilt_no_further_than_asked():
    turns = Rotation.from_rotvec(root_turns(TURNED, 0, 3, "random_pose", 0.25))
    up = turns.apply([0.0, 1.0, 0.0])
    tilt = np.degrees(np.arccos(np.clip(up[:, 1], -1, 1)))
    assert tilt.max() <= 20.0 + 1e-9 and tilt.max() > 10.0
    forward = turns.apply([0.0, 0.0, 1.0])  # where the body faces (it faces +z at rest)
    heading = np.degrees(np.arctan2(forward[:, 0], forward[:, 2]))
    assert (np.abs(heading) > 120).any() and (np.abs(heading) < 60).any()  # the back to the scanner, and the front
    again = root_turns(TURNED, 0, 3, "random_pose", 0.25)
    np.testing.assert_array_equal(again, root_turns(TURNED, 0, 3, "random_pose", 0.25))  # seeded
    assert not np.array_equal(root_turns(TURNED, 0, 4, "random_pose", 0.25), again)  # a draw per subject
    assert root_turns(PRESETS["fitting"], 0, 3, "random_pose", 0.25) is None  # the default turns nothing


def test_the_options_keep_older_versions_and_name_bad_values():
    fitting = PRESETS["fitting"]
    assert dataset_version(dataclasses.replace(fitting, root_yaw_deg=0.0, root_tilt_deg=0.0), 0) == \
        dataset_version(fitting, 0)
    assert dataset_version(dataclasses.replace(fitting, root_yaw_deg=180.0), 0) != dataset_version(fitting, 0)
    with pytest.raises(DatasetError, match=r"root_yaw_deg must be in \[0, 180\]"):
        dataclasses.replace(fitting, root_yaw_deg=270.0)
    with pytest.raises(DatasetError, match="simulated garments cannot follow"):
        dataclasses.replace(PRESETS["default"], root_yaw_deg=90.0)


def test_a_turned_frame_is_the_same_body_turned_about_its_root():
    from avatarbench.datasets.anny_body import LIGHT_TOPOLOGY, AnnyBody
    from avatarbench.datasets.dressing import LayerOutfit

    body = AnnyBody(LIGHT_TOPOLOGY)
    outfit = LayerOutfit(body, body.default_shape(), "shortlong", seed=1)
    plain = outfit.sequence("random_pose", 3, phase=0.3)
    turn = Rotation.from_euler("yx", [[150.0, 10.0], [-90.0, 0.0], [30.0, 20.0]], degrees=True)
    turned = outfit.sequence("random_pose", 3, phase=0.3, root_turn=turn.as_rotvec())
    np.testing.assert_array_equal(turned.v_cano, plain.v_cano)  # the clothing's shape does not change
    for t in range(3):
        root = plain.joints[t, 0]
        expected = turn[t].apply(plain.v_posed[t] - root) + root
        lift = turned.v_posed[t] - expected  # the builder lifts every frame onto the floor
        assert np.abs(lift - lift.mean(0)).max() < 1e-5 and abs(lift.mean(0)[[0, 2]]).max() < 1e-9
    with pytest.raises(ValueError, match=r"root_turn must be \(3, 3\)"):
        outfit.sequence("random_pose", 3, root_turn=np.zeros((2, 3)))
