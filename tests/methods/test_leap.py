"""LEAP (`avatarbench.methods.leap`): the contract, the skinning round trip, the structure
code's kinematic tree, and a learned surface on tiny synthetic data."""
import numpy as np
import pytest
import torch

from avatarbench.benchmarks.runner import training_data
from avatarbench.datasets.lbs import skin
from avatarbench.datasets.skeleton import SMPL_PARENTS
from avatarbench.methods.base import SubjectData
from avatarbench.methods.body_lbs import BodyLBS
from avatarbench.methods.leap import LEAP, cloth_one_hot
from avatarbench.methods.nn.leap_networks import StructureEncoder
from avatarbench.methods.queries import AvatarQuery
from avatarbench.metrics.volume import iou
from avatarbench.testing import check_method


def _descendants(part: int) -> set[int]:
    """The part and every part below it, walked from the parent list."""
    out = {part}
    for k, p in enumerate(SMPL_PARENTS):  # parents precede their children
        if p in out:
            out.add(k)
    return out


def test_structure_code_flows_down_the_kinematic_tree():
    torch.manual_seed(0)
    enc = StructureEncoder(16, SMPL_PARENTS)
    # hold the root's input fixed: the official "bone prior" (a projection of every bone into
    # the root's input) would otherwise let any bone change every code
    torch.nn.init.zeros_(enc.proj_bone_prior.weight)
    rot = torch.linalg.matrix_exp(torch.randn(1, 24, 3, 3) * 0.3)
    rel = torch.randn(1, 24, 3) * 0.1
    base = enc.per_bone(rot, rel)
    for part in (4, 16, 22, 9):  # left knee, left shoulder, left hand (a leaf), spine3
        changed_rot = rot.clone()
        changed_rot[0, part] = torch.linalg.matrix_exp(torch.randn(3, 3) * 2.0)
        diff = (enc.per_bone(changed_rot, rel) - base).abs().amax(-1)[0]
        changed = {k for k in range(24) if diff[k] > 1e-7}
        assert changed == _descendants(part), f"changing part {part} changed {sorted(changed)}"


def test_the_bone_prior_reaches_the_root():
    torch.manual_seed(0)
    enc = StructureEncoder(16, SMPL_PARENTS)
    rot = torch.linalg.matrix_exp(torch.randn(1, 24, 3, 3) * 0.3)
    rel = torch.randn(1, 24, 3) * 0.1
    changed_rot = rot.clone()
    changed_rot[0, 22] = torch.eye(3)
    assert (enc.per_bone(changed_rot, rel)[0, 0] - enc.per_bone(rot, rel)[0, 0]).abs().max() > 0


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="unknown cloth type 'kilt'"):
        cloth_one_hot("kilt")
    assert cloth_one_hot("coat").sum() == 1.0
    with pytest.raises(RuntimeError, match="not trained"):
        LEAP(**LEAP.spec.presets["smoke"]).fit(None)
    with pytest.raises(ValueError, match="fit_steps must be >= 0"):
        LEAP(**{**LEAP.spec.presets["smoke"], "fit_steps": -1})


def _subject(data, frames=True):
    sid = data.test_subjects[0]
    cloth = data.cloth_types(sid)[0]
    body, shape = data.subject_body(sid)
    fit = tuple(data.load(r) for r in data.split_frames(sid, "finetune") if r.cloth_type == cloth) if frames else ()
    return SubjectData(sid, cloth, body, shape, data.skinning_weights, data.faces, fit)


@pytest.fixture(scope="module")
def fitted(tiny):
    """LEAP at its smoke preset, prepared on the tiny training subjects and fitted to the
    held-out subject."""
    method = LEAP(seed=0, **LEAP.spec.presets["smoke"])
    method.prepare(training_data(tiny, LEAP, 0))
    method.fit(_subject(tiny))
    return method


@pytest.mark.slow
def test_leap_passes_the_contract_check(data_dir):
    # with the body prior, as the CPU suites run it (the `fitted` tests below learn from scratch)
    check_method(LEAP, data_dir=data_dir, overrides={"lbs_steps": 20, "occ_steps": 20, "fit_steps": 5,
                                                     "spacing_cm": 6.0, "bn_recalibration": 4,
                                                     "skinning_body_prior": True})


@pytest.mark.slow
def test_inverse_then_forward_skinning_returns_body_vertices(tiny, fitted):
    """Posed body vertices of the held-out subject -> learned inverse weights -> canonical ->
    learned forward weights -> posed again by plain LBS: back within 1 cm."""
    subject = _subject(tiny, frames=False)
    for ref in tiny.split_frames(subject.subject_id, "extrapolation")[:2]:
        frame = tiny.load(ref)
        _, canonical, w_fwd = fitted.skinning(subject, AvatarQuery.of_frame(frame), frame.body.vertices)
        reposed = skin(torch.as_tensor(canonical, dtype=torch.float64)[None],
                       torch.as_tensor(w_fwd, dtype=torch.float64)[None],
                       torch.as_tensor(frame.bone_transforms)[None])[0].numpy()
        error = np.linalg.norm(reposed - frame.body.vertices, axis=1)
        assert error.mean() < 0.01 and np.median(error) < 0.01, \
            f"round trip: mean {error.mean() * 100:.2f} cm, median {np.median(error) * 100:.2f} cm"


@pytest.mark.slow
def test_leap_learns_the_clothed_surface(tiny, fitted):
    """IoU with the ground truth on held-out poses above 0.8 x the unclothed body's. The body
    lies inside the clothing, so its IoU is the body's share of the clothed volume (about 0.8
    for the coat of the held-out subject): a learned clothed surface must cover most of it,
    while a blob that misses limbs or bloats by a few centimetres falls well below 0.8 of it."""
    subject = _subject(tiny)
    body_lbs = BodyLBS()
    body_lbs.fit(subject)
    frames = [tiny.load(r) for r in tiny.split_frames(subject.subject_id, "extrapolation")[:3]]
    ours = [iou(fitted.predict(AvatarQuery.of_frame(f)), f.clothed).iou for f in frames]
    body = [iou(body_lbs.predict(AvatarQuery.of_frame(f)), f.clothed).iou for f in frames]
    assert np.mean(ours) > 0.8 * np.mean(body), f"LEAP IoU {np.round(ours, 3)}, body-lbs {np.round(body, 3)}"
