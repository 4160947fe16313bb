"""The `cape` dataset under `avatarbench run`: a CAPE-format folder written from synthetic frames
(sequences named ``<cloth>_<action>``, per-subject minimal shapes) with an SMPL-layout export of
Anny scores as the same frames do under `synthetic-cape`."""
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import torch

from avatarbench.benchmarks.runner import run_suite
from avatarbench.benchmarks.suite import SuiteError, load_suite
from avatarbench.datasets.cape import CapeDataset
from avatarbench.datasets.errors import DatasetError
from avatarbench.datasets.synthetic import SyntheticCape
from avatarbench.leaderboard.store import ResultsStore
from tests.benchmarks.conftest import write_suite

pytestmark = pytest.mark.slow  # generates data and runs suites end to end

METHODS = ["gt-oracle", "body-lbs", "nearest-frame"]

CAPE_SUITE = """
name: tiny-cape
description: the tiny suite's frames read back as CAPE
dataset:
  name: cape
  root: cape/sequences
  smpl_model: model/anny24.npz
  train_subjects: {train}
  test_subjects: {test}
  finetune_actions: {finetune}
  test_actions: {extra}
  interpolation_every: {every}
  interpolation_offset: {offset}
protocol: metaavatar-cape-v1
methods: [{methods}]
budgets: [all, one-per-sequence]
seeds: [0]
eval_splits: [interpolation, extrapolation]
tables:
  - {{name: main, title: Tiny CAPE, rows: method, columns: split, metrics: [chamfer_cm, iou], where: {{budget: all}}}}
"""


def write_cape(data: SyntheticCape, root) -> None:
    """Every frame of ``data`` as CAPE files, each subject's rest body as its minimal shape."""
    for ref in data.frame_refs():
        f = data.load(ref)
        seq = root / "sequences" / ref.subject / f"{ref.cloth_type}_{ref.action}"
        seq.mkdir(parents=True, exist_ok=True)
        np.savez(seq / f"{seq.name}.{ref.index:06d}.npz", pose=f.pose.reshape(72), transl=f.transl,
                 v_posed=f.clothed.vertices)
    for sid in data.train_subjects + data.test_subjects:
        body, shape = data.subject_body(sid)
        folder = root / "minimal_body_shape" / sid
        folder.mkdir(parents=True, exist_ok=True)
        np.save(folder / f"{sid}_minimal.npy", body.rest_vertices(shape)[0].numpy())


@pytest.fixture(scope="module")
def both_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("cape")
    synthetic = load_suite(write_suite(root, METHODS))
    run_suite(synthetic, results_dir=root / "synthetic-results", data_dir=root / "data", progress=False)
    data = SyntheticCape(next((root / "data" / "synthetic-cape").iterdir()))
    write_cape(data, root / "cape")
    # the SMPL-layout file: Anny's 24 parts on the test subject's shape (exact posing for it)
    body, shape = data.subject_body(data.test_subjects[0])
    body.export_smpl_layout(root / "model" / "anny24.npz", shape)
    sp = data.split_protocol
    text = CAPE_SUITE.format(train=list(sp.train_subjects), test=list(sp.test_subjects),
                             finetune=list(sp.finetune_actions), extra=list(sp.test_actions),
                             every=sp.interpolation_every, offset=sp.interpolation_offset,
                             methods=", ".join(f"{{name: {m}}}" for m in METHODS))
    suite_path = root / "tiny-cape.yaml"
    suite_path.write_text(text)
    # a real process from another folder: the suite's relative paths are taken from its own folder
    r = subprocess.run([sys.executable, "-m", "avatarbench.cli", "run", str(suite_path), "--results",
                        str(root / "cape-results"), "--quiet"], capture_output=True, text=True, timeout=900,
                       cwd=tmp_path_factory.mktemp("elsewhere"))
    assert r.returncode == 0, r.stderr
    return root, data, r.stdout


def _frame_means(results) -> pd.Series:
    s = ResultsStore(results).read("scores")
    return s.groupby(["method", "budget", "split", "action", "frame", "metric"])["value"].mean()


def test_a_cape_folder_runs_under_avatarbench_run_and_scores_as_the_synthetic_frames(both_runs):
    root, data, stdout = both_runs
    runs = ResultsStore(root / "cape-results").read("runs")
    assert set(runs["dataset"]) == {"cape"} and (runs["status"] == "ok").all()
    assert "Tiny CAPE" in stdout
    cape, synthetic = _frame_means(root / "cape-results"), _frame_means(root / "synthetic-results")
    assert cape.index.equals(synthetic.index)  # the same cells, splits, frames and metrics
    oracle = cape.xs("gt-oracle", level="method")
    assert (oracle.xs("chamfer_cm", level="metric") == 0).all()
    np.testing.assert_allclose(oracle.xs("iou", level="metric"), 1.0, atol=2e-3)  # sampled where GT self-crosses
    # frames stored in float32 and re-posed by the SMPL-layout model: agreement to micrometres
    np.testing.assert_allclose(cape.to_numpy(), synthetic.to_numpy(), atol=2e-3)
    assert cape.xs("body-lbs", level="method").xs("chamfer_cm", level="metric").min() > 0.5  # not trivially 0


def test_cape_splits_match_the_synthetic_protocol_and_bad_folders_are_named(both_runs, tmp_path):
    root, data, _ = both_runs
    sp = data.split_protocol
    options = dict(train_subjects=sp.train_subjects, test_subjects=sp.test_subjects,
                   finetune_actions=sp.finetune_actions, test_actions=sp.test_actions,
                   interpolation_every=sp.interpolation_every, interpolation_offset=sp.interpolation_offset)
    cape = CapeDataset(root / "cape" / "sequences", root / "model" / "anny24.npz", **options)
    subject = sp.test_subjects[0]
    for split, budget in (("finetune", "all"), ("finetune", "every-2"), ("finetune", "one-per-sequence"),
                          ("interpolation", "all"), ("extrapolation", "all")):
        got, want = cape.split_frames(subject, split, budget), data.split_frames(subject, split, budget)
        assert len(got) == len(want) and set(got) == set(want)  # CAPE's sequences come in name order
    assert cape.cloth_types(subject) == data.cloth_types(subject)
    body, shape = cape.subject_body(subject)
    want_body, want_shape = data.subject_body(subject)
    np.testing.assert_allclose(body.rest_vertices(shape)[0].numpy(), want_body.rest_vertices(want_shape)[0].numpy(),
                               atol=1e-9)
    with pytest.raises(DatasetError, match="no folder for subject '32'"):
        CapeDataset(root / "cape" / "sequences", root / "model" / "anny24.npz", **{**options, "test_subjects": [32]})
    with pytest.raises(DatasetError, match="unknown data budget 'one'.*now named 'one-per-sequence'"):
        cape.split_frames(subject, "finetune", "one")
    # a suite naming an unknown dataset key, or missing one, is refused before anything runs
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: b\ndataset: {name: cape, root: x, smpl: y}\nmethods: [body-lbs]\n")
    with pytest.raises(SuiteError, match=r"unknown key\(s\) \['smpl'\]"):
        load_suite(bad)
    bad.write_text("name: b\ndataset: {name: cape, root: x}\nmethods: [body-lbs]\n")
    with pytest.raises(SuiteError, match="needs key"):
        load_suite(bad)
    bad.write_text("name: b\ndataset: {name: cape2}\nmethods: [body-lbs]\n")
    with pytest.raises(SuiteError, match="unknown dataset 'cape2'"):
        load_suite(bad)


GENDERED_SUITE = """
name: tiny-cape-gendered
description: the tiny suite's frames as CAPE with gendered models whose pose blend shapes are not zero
dataset:
  name: cape
  root: cape_release/sequences
  smpl_models: body_models/smpl
  train_subjects: {train}
  test_subjects: {test}
  finetune_actions: {finetune}
  test_actions: {extra}
  interpolation_every: {every}
  interpolation_offset: {offset}
protocol: metaavatar-cape-v1
methods: [{{name: body-lbs}}, {{name: nearest-frame}}]
budgets: [all]
seeds: [0]
eval_splits: [interpolation, extrapolation]
"""


def _gendered_model(data, subject, path, seed, *, perturb_weights: bool):
    """Anny's 24 parts exported on ``subject``'s shape, with random non-zero pose blend shapes
    (and, for one gender, other skinning weights), pickled as SMPL ships its models."""
    import pickle

    from avatarbench.datasets.body import SMPLBody, read_smpl_layout

    body, shape = data.subject_body(subject)
    npz = body.export_smpl_layout(path.with_suffix(".npz"), shape)
    d = read_smpl_layout(npz)
    npz.unlink()
    rng = np.random.default_rng(seed)
    d["posedirs"] = rng.normal(0, 2e-3, d["posedirs"].shape)
    if perturb_weights:  # moves part boundaries, so the part mask differs from the other gender's
        w = d["weights"] + 0.3 * rng.random(d["weights"].shape) * (d["weights"] > 0.2)
        d["weights"] = w / w.sum(axis=1, keepdims=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        pickle.dump(d, fh, protocol=2)
    return SMPLBody(path)


@pytest.fixture(scope="module")
def gendered_run(both_runs, tmp_path_factory):
    """The synthetic frames as CAPE frames of a female test subject and male training subjects,
    each gender with its own model; ``v_cano`` written without the model's pose blend shapes."""
    import pickle

    from avatarbench.datasets.augmentation import unskin

    root, data, _ = both_runs
    out = tmp_path_factory.mktemp("gendered")
    sp = data.split_protocol
    test = sp.test_subjects[0]
    genders = {s: "male" for s in sp.train_subjects} | {test: "female"}
    models = {"female": _gendered_model(data, test, out / "body_models/smpl/SMPL_FEMALE.pkl", 1, perturb_weights=True),
              "male": _gendered_model(data, sp.train_subjects[0], out / "body_models/smpl/SMPL_MALE.pkl", 2,
                                      perturb_weights=False)}
    release = out / "cape_release"
    (release / "misc").mkdir(parents=True)
    with open(release / "misc" / "subj_genders.pkl", "wb") as fh:
        pickle.dump(genders, fh, protocol=2)
    for sid, gender in genders.items():
        body, shape = data.subject_body(sid)
        minimal = body.rest_vertices(shape)[0].numpy()
        (release / "minimal_body_shape" / sid).mkdir(parents=True)
        np.save(release / "minimal_body_shape" / sid / f"{sid}_minimal.npy", minimal)
        model = models[gender].with_template(minimal)
        zero = torch.zeros(1, model.shape_size, dtype=torch.float64)
        for ref in data.frame_refs(sid):
            f = data.load(ref)
            posed = model.pose(zero, torch.as_tensor(f.pose)[None], torch.as_tensor(f.transl)[None])
            v_cano = unskin(f.clothed.vertices, model.skinning_weights, posed.bone_transforms[0].numpy()) - \
                model.pose_offsets(zero, f.pose)
            seq = release / "sequences" / sid / f"{ref.cloth_type}_{ref.action}"
            seq.mkdir(parents=True, exist_ok=True)
            np.savez(seq / f"{seq.name}.{ref.index:06d}.npz", pose=f.pose.reshape(72), transl=f.transl, v_cano=v_cano)
    text = GENDERED_SUITE.format(train=list(sp.train_subjects), test=[test], finetune=list(sp.finetune_actions),
                                 extra=list(sp.test_actions), every=sp.interpolation_every,
                                 offset=sp.interpolation_offset)
    (out / "suite.yaml").write_text(text)
    r = subprocess.run([sys.executable, "-m", "avatarbench.cli", "run", str(out / "suite.yaml"), "--results",
                        str(out / "results"), "--quiet"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    return out, data, models, genders


def test_gendered_models_with_pose_blend_shapes_score_as_computed_from_the_files(gendered_run):
    """Every stored score of body-lbs and nearest-frame equals the metric of the prediction
    built straight from the CAPE files with the subject's own gender's model: its blend shapes
    on the body and on the re-posed clothing, its weights in the part mask."""
    from avatarbench.datasets.lbs_numpy import pose_distance, skin_numpy
    from avatarbench.geometry import Mesh
    from avatarbench.metrics.masks import part_mask
    from avatarbench.metrics.protocols import evaluate, get_protocol

    out, data, models, genders = gendered_run
    scores = ResultsStore(out / "results").read("scores")
    test = data.test_subjects[0]
    female = models["female"].with_template(np.load(out / f"cape_release/minimal_body_shape/{test}/{test}_minimal.npy"))
    weights, faces = female.skinning_weights, female.faces
    assert not np.array_equal(part_mask(weights), part_mask(models["male"].skinning_weights))
    zero = torch.zeros(1, female.shape_size, dtype=torch.float64)
    protocol = get_protocol("metaavatar-cape-v1")

    def cape_file(ref):
        with np.load(out / "cape_release/sequences" / test / f"{ref.cloth_type}_{ref.action}" /
                     f"{ref.cloth_type}_{ref.action}.{ref.index:06d}.npz") as z:
            return z["pose"].reshape(24, 3), z["transl"], z["v_cano"]

    checked, budget = 0, "all"
    fitting = [cape_file(r) for r in data.split_frames(test, "finetune", budget)]
    fit_poses = np.stack([p for p, _, _ in fitting])
    for split in ("interpolation", "extrapolation"):
        for ref in data.split_frames(test, split):
            pose, transl, _ = cape_file(ref)
            posed = female.pose(zero, torch.as_tensor(pose)[None], torch.as_tensor(transl)[None])
            transforms = posed.bone_transforms[0].numpy()
            best = fitting[int(np.argmin(pose_distance(pose, fit_poses)))][2]
            nearest = skin_numpy(best + female.pose_offsets(zero, pose), weights, transforms)
            gt = data.load(ref).clothed  # the synthetic frame the CAPE file was written from
            for method, pred in (("body-lbs", posed.vertices[0].numpy()), ("nearest-frame", nearest)):
                want = evaluate(Mesh(pred, faces), gt, protocol, seed=0, gt_part_weights=weights)
                got = scores[(scores.method == method) & (scores.budget == budget) & (scores.split == split)
                             & (scores.action == ref.action) & (scores.frame == ref.index)]
                for metric in ("chamfer_cm", "p2s_cm", "normal_consistency"):
                    value = got.loc[got.metric == metric, "value"]
                    assert len(value) == 1
                    assert value.iloc[0] == pytest.approx(want[metric], abs=1e-5), (method, split, ref, metric)
                    checked += 1
    # the ground truth here is the synthetic frame, the stored scores' is read from the files
    # (v_cano re-posed with the blend shapes): their equality is that of the two clothed meshes
    assert checked >= 12
