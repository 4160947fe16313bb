"""The `cape` dataset under `avatarbench run`: a CAPE-format folder written from synthetic frames
(sequences named ``<cloth>_<action>``, per-subject minimal shapes) with an SMPL-layout export of
Anny scores as the same frames do under `synthetic-cape`."""
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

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
