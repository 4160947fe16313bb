"""CAPE as its owners hold it: gendered SMPL files under their real names, the genders pickle,
minimal shapes in CAPE's and MetaAvatar's layouts, pose blend shapes on ``v_cano``, and
MetaAvatar's frame selection on a folder with gaps in its frame numbers."""
import pickle

import numpy as np
import pytest
import scipy.sparse
import torch

from avatarbench.datasets.body import SMPLBody, write_smpl_layout
from avatarbench.datasets.cape import CapeDataset, read_cape_frame
from avatarbench.datasets.errors import DatasetError
from avatarbench.datasets.lbs_numpy import repose_canonical, skin_numpy
from avatarbench.datasets.metaavatar_split import budget_positions
from avatarbench.datasets.skeleton import SMPL_PARENTS
from avatarbench.datasets.smpl_files import find_smpl_model, read_genders

N = 30  # vertices of the random SMPL-layout models


def smpl_arrays(seed: int, posedirs_scale: float = 0.01) -> dict:
    """A random model in SMPL's layout with non-zero pose blend shapes (24 parts, N vertices)."""
    rng = np.random.default_rng(seed)
    w = rng.random((N, 24)) ** 4  # peaked, so each vertex has a clear part
    w /= w.sum(axis=1, keepdims=True)
    jr = rng.random((24, N))
    jr /= jr.sum(axis=1, keepdims=True)
    faces = np.random.default_rng(0).integers(0, N, (40, 3))  # one topology for every gender
    return dict(v_template=rng.normal(size=(N, 3)), shapedirs=rng.normal(0, 0.01, (N, 3, 10)),
                posedirs=rng.normal(0, posedirs_scale, (N, 3, 207)), j_regressor=jr, weights=w, faces=faces)


def write_genders_pickle(path, genders: dict) -> None:
    """As CAPE ships it: a protocol-2 pickle of {subject: gender}."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        pickle.dump(genders, fh, protocol=2)


def test_reposing_v_cano_with_nonzero_posedirs_reproduces_v_posed(tmp_path):
    body = SMPLBody(write_smpl_layout(tmp_path / "m.npz", **smpl_arrays(1, posedirs_scale=0.05)))
    rng = np.random.default_rng(2)
    shape = torch.as_tensor(rng.normal(size=(1, 10)))
    pose, transl = rng.normal(0, 0.4, (24, 3)), rng.normal(size=3)
    posed = body.pose(shape, torch.as_tensor(pose)[None], torch.as_tensor(transl)[None])
    offsets = body.pose_offsets(shape, pose)
    assert np.abs(offsets).max() > 1e-2  # the blend shapes are not negligible here
    # a clothed template: the rest body displaced; CAPE's v_posed = LBS(v_cano + offsets) + transl
    v_cano = body.rest_vertices(shape)[0].numpy() + rng.normal(0, 0.02, (N, 3))
    transforms = posed.bone_transforms[0].numpy()
    v_posed = skin_numpy(v_cano + offsets, body.skinning_weights, transforms)
    for i, keys in enumerate(({"v_cano": v_cano}, {"v_posed": v_posed}, {"v_cano": v_cano, "v_posed": v_posed})):
        path = tmp_path / f"seq.{i:06d}.npz"
        np.savez(path, pose=pose.reshape(72), transl=transl, **keys)
        frame = read_cape_frame(path, body, shape, subject="s", cloth_type="c", action="a")
        np.testing.assert_allclose(frame.clothed.vertices, v_posed, atol=1e-6)
        np.testing.assert_allclose(frame.canonical.vertices - frame.pose_offsets, v_cano, atol=1e-6)
        np.testing.assert_allclose(frame.body.vertices, posed.vertices[0].numpy(), atol=1e-12)
    # re-posing a frame's clothing to another pose swaps its blend shapes for that pose's
    other = rng.normal(0, 0.4, (24, 3))
    other_posed = body.pose(shape, torch.as_tensor(other)[None], torch.as_tensor(transl)[None])
    want = skin_numpy(v_cano + body.pose_offsets(shape, other), body.skinning_weights,
                      other_posed.bone_transforms[0].numpy())
    got = repose_canonical(frame.canonical.vertices, body.skinning_weights, other_posed.bone_transforms[0].numpy(),
                           own_offsets=frame.pose_offsets, target_offsets=body.pose_offsets(shape, other))
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_smpl_files_are_found_under_the_names_they_ship_with(tmp_path):
    for name in ("SMPL_MALE.pkl", "basicModel_f_lbs_10_207_0_v1.0.0.pkl", "smpl/neutral/model.pkl"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(b"x")
    assert find_smpl_model(tmp_path, "male").name == "SMPL_MALE.pkl"
    assert find_smpl_model(tmp_path, "female").name == "basicModel_f_lbs_10_207_0_v1.0.0.pkl"
    assert find_smpl_model(tmp_path, "neutral") == tmp_path / "smpl" / "neutral" / "model.pkl"
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DatasetError, match=r"no female SMPL model \(tried SMPL_FEMALE.pkl, SMPL_FEMALE.npz, "
                                           r"smpl/female/model.pkl"):
        find_smpl_model(empty, "female")
    with pytest.raises(DatasetError, match="unknown gender 'man'"):
        find_smpl_model(tmp_path, "man")


def test_genders_pickle_as_cape_ships_it(tmp_path):
    write_genders_pickle(tmp_path / "g.pkl", {"00032": "male", "00134": "Female"})
    assert read_genders(tmp_path / "g.pkl") == {"00032": "male", "00134": "female"}
    write_genders_pickle(tmp_path / "bad.pkl", {"00032": "other"})
    with pytest.raises(DatasetError, match="subject '00032' has gender 'other'"):
        read_genders(tmp_path / "bad.pkl")
    with open(tmp_path / "evil.pkl", "wb") as fh:
        pickle.dump({"00032": np.float64(1)}, fh)
    with pytest.raises(DatasetError, match="refusing to unpickle"):
        read_genders(tmp_path / "evil.pkl")
    with pytest.raises(DatasetError, match="no such genders file"):
        read_genders(tmp_path / "none.pkl")


# a CAPE-shaped folder: two subjects, each sequence numbered with a gap, as the release is
FRAMES = {  # frame numbers of each sequence; positions differ from numbers after the gap
    "shortlong_hips": [1, 2, 3, 4, 5, 6, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27],
    "shortlong_punching": list(range(1, 14)) + list(range(20, 40)),
    "shortlong_soccer": list(range(3, 34)),
    "longlong_hips": list(range(1, 12)),
    "shortlong_squats": list(range(1, 20)),  # under 20 frames: interpolation takes the middle frame
}


def write_cape_folder(root, layout: str) -> tuple:
    """Frames of two subjects (00032 male, 00134 female) written as CAPE files, with gendered
    models in a MetaAvatar ``body_models/smpl`` folder; ``layout`` places the release folders
    as CAPE ships them (``cape_release/sequences``) or as MetaAvatar expects (``${CAPE_ROOT}``)."""
    bodies = {}
    for gender, seed in (("male", 10), ("female", 11)):
        d = smpl_arrays(seed)
        path = root / "body_models" / "smpl" / gender / "model.pkl"  # MetaAvatar's names
        path.parent.mkdir(parents=True, exist_ok=True)
        kintree = np.stack([np.array([4294967295] + list(SMPL_PARENTS[1:])), np.arange(24)])
        with open(path, "wb") as fh:  # a Python-2-protocol pickle, as SMPL's own files are
            pickle.dump({"v_template": d["v_template"], "shapedirs": d["shapedirs"], "posedirs": d["posedirs"],
                         "J_regressor": scipy.sparse.csc_matrix(d["j_regressor"]), "weights": d["weights"],
                         "kintree_table": kintree, "f": d["faces"].astype(np.uint32)}, fh, protocol=2)
        bodies[gender] = SMPLBody(path)
    release = root / "cape_release"
    sequences = release / "sequences" if layout == "release" else root
    write_genders_pickle(release / "misc" / "subj_genders.pkl", {"00032": "male", "00134": "female"})
    rng = np.random.default_rng(5)
    for subject, gender in (("00032", "male"), ("00134", "female")):
        body = bodies[gender]
        minimal = body.rest_vertices(torch.zeros(1, 10, dtype=torch.float64))[0].numpy() + rng.normal(0, 0.01, (N, 3))
        (release / "minimal_body_shape" / subject).mkdir(parents=True, exist_ok=True)
        np.save(release / "minimal_body_shape" / subject / f"{subject}_minimal.npy", minimal)
        for seq, numbers in FRAMES.items():
            folder = sequences / subject / seq
            folder.mkdir(parents=True)
            for t in numbers:
                np.savez(folder / f"{seq}.{t:06d}.npz", pose=rng.normal(0, 0.3, 72), transl=rng.normal(size=3),
                         v_cano=minimal + rng.normal(0, 0.01, (N, 3)))
    return sequences, root / "body_models" / "smpl", bodies


METAAVATAR = dict(train_subjects=["00032"], test_subjects=["00134"], protocol="metaavatar",
                  actions={"00134": {"shortlong": {"finetune": ["hips", "punching", "squats"], "test": ["soccer"]}}})


@pytest.mark.parametrize("layout", ["release", "metaavatar"])
def test_gendered_subjects_and_minimal_shapes_in_either_layout(tmp_path, layout):
    root, models, bodies = write_cape_folder(tmp_path, layout)
    cape = CapeDataset(root, smpl_models=models, **METAAVATAR)
    assert cape.subject_gender == {"00032": "male", "00134": "female"}
    assert cape.assumptions == []
    # each subject is posed by its own gender's model, on its own minimal shape
    for subject, gender in cape.subject_gender.items():
        body, shape = cape.subject_body(subject)
        minimal = np.load(tmp_path / "cape_release" / "minimal_body_shape" / subject / f"{subject}_minimal.npy")
        np.testing.assert_allclose(body.rest_vertices(shape)[0].numpy(), minimal)
        np.testing.assert_array_equal(cape.subject_skinning_weights(subject), bodies[gender].skinning_weights)
        ref = next(cape.frame_refs(subject))
        frame = cape.load(ref)
        posed = body.pose(shape, torch.as_tensor(frame.pose)[None], torch.as_tensor(frame.transl)[None])
        np.testing.assert_allclose(frame.body.vertices, posed.vertices[0].numpy())
        assert np.abs(frame.pose_offsets).max() > 1e-3
    assert not np.allclose(cape.subject_skinning_weights("00032"), cape.subject_skinning_weights("00134"))


def test_a_missing_minimal_shape_gender_or_model_is_named(tmp_path):
    root, models, _ = write_cape_folder(tmp_path, "release")
    missing = tmp_path / "cape_release" / "minimal_body_shape" / "00134" / "00134_minimal.npy"
    missing.unlink()
    with pytest.raises(DatasetError, match=r"no minimal shape for subject '00134': looked for .*/cape_release/"
                                           r"minimal_body_shape/00134/00134_minimal.npy and .*/sequences/"
                                           r"cape_release/minimal_body_shape/00134/00134_minimal.npy"):
        CapeDataset(root, smpl_models=models, **METAAVATAR)
    cape = CapeDataset(root, smpl_models=models, minimal_shapes="mean", **METAAVATAR)
    assert cape.assumptions == ["00134: no minimal shape; posed on the model's template with betas zero"]
    assert cape.locator()["minimal_shapes"] == "mean"
    with pytest.raises(DatasetError, match=r"no gender for subject\(s\) \['00134'\]"):
        CapeDataset(root, smpl_models=models, genders={"00032": "male"}, minimal_shapes="mean", **METAAVATAR)
    (models / "female" / "model.pkl").unlink()
    with pytest.raises(DatasetError, match="no female SMPL model"):
        CapeDataset(root, smpl_models=models, minimal_shapes="mean", **METAAVATAR)
    with pytest.raises(DatasetError, match="one SMPL-layout model for every subject .* or gendered ones"):
        CapeDataset(root, minimal_shapes="mean", **METAAVATAR)


def test_metaavatar_frame_selection_counts_list_positions(tmp_path):
    """The frame lists against MetaAvatar's rules, written out by hand for this folder."""
    root, models, _ = write_cape_folder(tmp_path, "metaavatar")
    cape = CapeDataset(root, smpl_models=models, **METAAVATAR)

    def frames(split, budget="all"):
        return {(r.action, r.index) for r in cape.split_frames("00134", split, budget)}

    hips, punching, soccer = FRAMES["shortlong_hips"], FRAMES["shortlong_punching"], FRAMES["shortlong_soccer"]
    squats = [1, 6, 11, 16]  # every 5th of frames 1-19
    # every 5th position first: hips keeps numbers 1, 6, 12, 17, 22, 27 (7 is missing, so not 11)
    assert hips[::5] == [1, 6, 12, 17, 22, 27]
    assert frames("finetune", "all") == {("hips", t) for t in hips[::5]} | {("punching", t) for t in punching[::5]} | \
        {("squats", t) for t in squats}
    # every-2: positions 0, 2, 4 of each subsampled list
    assert frames("finetune", "every-2") == {("hips", t) for t in (1, 12, 22)} | \
        {("punching", t) for t in punching[::5][::2]} | {("squats", 1), ("squats", 11)}
    # one-per-sequence: the middle of the subsampled list (6 // 2 = 3 -> 17; punching: 7 // 2 = 3)
    assert frames("finetune", "one-per-sequence") == {("hips", 17), ("punching", punching[::5][3]), ("squats", 11)}
    # every-5 on 6 subsampled frames: 5 > 6 // 2, so the middle frame too
    assert frames("finetune", "every-5") == {("hips", 17), ("punching", punching[::5][3]), ("squats", 11)}
    assert budget_positions(6, 5) == [3] and budget_positions(7, 2) == [0, 2, 4, 6]
    assert budget_positions(26, 10, 5) == [5, 15, 25] and budget_positions(19, 10, 5) == [9]
    # interpolation: full-rate positions 5, 15, 25 of the fine-tuning actions
    assert frames("interpolation") == {("hips", 6), ("hips", 17), ("hips", 27),
                                       ("punching", 6), ("punching", 22), ("punching", 32), ("squats", 10)}
    assert frames("extrapolation") == {("soccer", t) for t in soccer[::5]}
    # the training subject trains on every 5th position of every sequence; longlong is not listed
    assert cape.cloth_types("00134") == ["shortlong"] and cape.cloth_types("00032") == ["longlong", "shortlong"]
    train = cape.split_frames("00032", "train")
    assert len(train) == sum(len(v[::5]) for v in FRAMES.values())


def test_metaavatar_protocol_options_are_checked(tmp_path):
    root, models, _ = write_cape_folder(tmp_path, "metaavatar")
    with pytest.raises(DatasetError, match="protocol metaavatar lists actions per subject and cloth type"):
        CapeDataset(root, smpl_models=models, finetune_actions=["hips"], **METAAVATAR)
    bad = {**METAAVATAR, "actions": {"00134": {"shortlong": {"finetune": ["hips"], "test": ["hips"]}}}}
    with pytest.raises(DatasetError, match=r"00134/shortlong: action\(s\) \['hips'\] are both"):
        CapeDataset(root, smpl_models=models, **bad)
    bad = {**METAAVATAR, "actions": {"00134": {"shortlong": {"finetune": ["hips"], "test": ["kick"]}}}}
    with pytest.raises(DatasetError, match="00134: no sequence shortlong_kick"):
        CapeDataset(root, smpl_models=models, **bad)
    bad = {**METAAVATAR, "actions": {"00134": {"jersey": {"finetune": ["hips"], "test": []}}}}
    with pytest.raises(DatasetError, match="no sequence jersey_hips"):
        CapeDataset(root, smpl_models=models, **bad)
    with pytest.raises(DatasetError, match="unknown protocol 'meta'"):
        CapeDataset(root, smpl_models=models, **{**METAAVATAR, "protocol": "meta"})


def test_data_info_on_a_cape_folder_lists_subjects_and_warns_on_assumptions(tmp_path):
    import subprocess
    import sys

    root, _, _ = write_cape_folder(tmp_path, "release")
    (tmp_path / "cape_release" / "minimal_body_shape" / "00032" / "00032_minimal.npy").unlink()
    r = subprocess.run([sys.executable, "-m", "avatarbench.cli", "data", "info", str(root)], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    frames = sum(len(v) for v in FRAMES.values())
    assert f"2 subjects, 10 sequences, {2 * frames} frames" in r.stdout
    assert "00134 (female; minimal shape found): longlong, shortlong" in r.stdout
    # hips skips frame 7; punching skips 14-19
    assert ("shortlong: 4 sequences, 109 frames: hips 26 (1 missing), punching 33 (6 missing), soccer 31, "
            "squats 19") in r.stdout
    assert "warning: 00032: no minimal shape" in r.stderr
    assert "sequence(s) with gaps in their frame numbers" in r.stderr
    (tmp_path / "cape_release" / "misc" / "subj_genders.pkl").unlink()
    r = subprocess.run([sys.executable, "-m", "avatarbench.cli", "data", "info", str(root)], capture_output=True,
                       text=True, timeout=300)
    assert "00032 (gender unknown" in r.stdout and "warning: no genders file" in r.stderr


def test_the_shipped_metaavatar_cape_suite_opens_on_a_cape_root_with_metaavatars_split(tmp_path, monkeypatch):
    """``metaavatar-cape`` on a CAPE_ROOT laid out as MetaAvatar reads it: every listed test
    sequence, MetaAvatar's subjects and genders; the cells are its (subject, cloth type) jobs."""
    from avatarbench.benchmarks.suite import load_suite
    from avatarbench.datasets.registry import open_dataset

    suite = load_suite("metaavatar-cape")
    spec = suite.dataset
    assert spec["protocol"] == "metaavatar" and len(spec["train_subjects"]) == 10
    assert {s: sorted(c) for s, c in spec["actions"].items()} == {
        "00122": ["shortlong", "shortshort"], "00134": ["longlong", "shortlong"],
        "00215": ["jerseyshort", "longshort", "poloshort", "shortlong"], "03375": ["blazerlong", "longlong"]}
    root = tmp_path / "CAPE"
    models = tmp_path / "body_models" / "smpl"
    models.mkdir(parents=True)
    for gender, seed in (("male", 10), ("female", 11)):  # smplx's names this time
        write_smpl_layout(models / f"SMPL_{gender.upper()}.npz", **smpl_arrays(seed))
    genders = {s: ("female" if i % 2 else "male") for i, s in enumerate(spec["train_subjects"] + spec["test_subjects"])}
    write_genders_pickle(root / "cape_release" / "misc" / "subj_genders.pkl", genders)
    rng = np.random.default_rng(0)
    sequences = {s: {"shortshort": ("ATUsquat",)} for s in spec["train_subjects"]}
    sequences |= {s: {c: tuple(v["finetune"]) + tuple(v["test"]) for c, v in cloths.items()}
                  for s, cloths in spec["actions"].items()}
    for subject, cloths in sequences.items():
        (root / "cape_release" / "minimal_body_shape" / subject).mkdir(parents=True)
        np.save(root / "cape_release" / "minimal_body_shape" / subject / f"{subject}_minimal.npy",
                rng.normal(size=(N, 3)))
        for cloth, acts in cloths.items():
            for action in acts:
                seq = root / subject / f"{cloth}_{action}"
                seq.mkdir(parents=True)
                for t in [1, 2, 3] + list(range(5, 5 + int(rng.integers(8, 30)))):  # frame 4 missing
                    np.savez(seq / f"{seq.name}.{t:06d}.npz", pose=np.zeros(72), transl=np.zeros(3),
                             v_cano=np.zeros((N, 3)))
    monkeypatch.setenv("CAPE_ROOT", str(root))
    monkeypatch.setenv("SMPL_MODELS", str(models))
    cape = open_dataset(spec, base_dir=suite.base_dir, progress=False)
    for subject, cloths in spec["actions"].items():
        assert cape.cloth_types(subject) == sorted(cloths)
        assert cape.subject_model(subject) is cape.models[genders[subject]]
    # 00215 longshort: fine-tuning frames are every 5th position of its five fine-tuning actions
    refs = [r for r in cape.split_frames("00215", "finetune", "all") if r.cloth_type == "longshort"]
    assert {r.action for r in refs} == {"chicken_wings", "pose_model", "punching", "shoulders_mill", "squats"}
    numbers = sorted(int(p.name.split(".")[1]) for p in (root / "00215" / "longshort_squats").glob("*.npz"))
    assert [r.index for r in refs if r.action == "squats"] == numbers[::5]
    extra = {r.action for r in cape.split_frames("00215", "extrapolation") if r.cloth_type == "longshort"}
    assert extra == {"bend_back_and_front", "tilt_twist_left"}


def test_a_run_says_what_the_dataset_had_to_assume(tmp_path, capsys):
    from avatarbench.benchmarks.runner import run_suite
    from avatarbench.benchmarks.suite import load_suite_text

    root, models, _ = write_cape_folder(tmp_path, "metaavatar")
    (tmp_path / "cape_release" / "minimal_body_shape" / "00134" / "00134_minimal.npy").unlink()
    suite = load_suite_text(f"""
name: assume
dataset:
  name: cape
  root: {root}
  smpl_models: {models}
  protocol: metaavatar
  minimal_shapes: mean
  train_subjects: ['00032']
  test_subjects: ['00134']
  actions: {{'00134': {{shortlong: {{finetune: [hips], test: [soccer]}}}}}}
protocol: metaavatar-cape-v1
methods: [body-lbs]
budgets: [one-per-sequence]
eval_splits: [extrapolation]
eval_frame_stride: 100
""", "test")
    run_suite(suite, results_dir=tmp_path / "results", progress=False)
    assert "note: cape: 00134: no minimal shape; posed on the model's template with betas zero" in capsys.readouterr().err
