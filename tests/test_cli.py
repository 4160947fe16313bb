"""The command line, run as a real subprocess the way a user runs it."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from avatarbench.geometry import icosphere, save_mesh


def run_cli(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "avatarbench.cli", *args],
        capture_output=True, text=True, cwd=cwd, timeout=300,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )


@pytest.fixture
def mesh_files(tmp_path):
    gt = icosphere(0.3, 3)
    pred = gt.with_vertices(gt.vertices * (0.31 / 0.30))
    return save_mesh(pred, tmp_path / "pred.ply"), save_mesh(gt, tmp_path / "gt.obj")


def test_metrics_json(mesh_files):
    pred, gt = mesh_files
    r = run_cli("metrics", str(pred), str(gt), "--protocol", "lvd-v1", "--json")
    assert r.returncode == 0, r.stderr
    row = json.loads(r.stdout)
    assert row["protocol"] == "lvd-v1" and row["status"] == "ok"
    assert row["v2v_recon_to_scan_mm"] == pytest.approx(10.0)


def test_body_against_body_protocol_takes_the_gt_mesh_as_the_body(mesh_files):
    pred, gt = mesh_files
    r = run_cli("metrics", str(pred), str(gt), "--protocol", "lvd-image-v1", "--json")
    assert r.returncode == 0, r.stderr
    row = json.loads(r.stdout)
    assert row["status"] == "ok" and row["v2v_mm"] == pytest.approx(10.0) and row["v2s_mm"] <= 10.0 + 1e-9


def test_metrics_table_and_gt_weights(mesh_files, tmp_path):
    pred, gt = mesh_files
    weights = np.zeros((icosphere(0.3, 3).n_vertices, 24))
    weights[:, 0] = 1.0
    np.save(tmp_path / "w.npy", weights)
    r = run_cli("metrics", str(pred), str(gt), "--protocol", "metaavatar-cape-v1", "--gt-weights", str(tmp_path / "w.npy"))
    assert r.returncode == 0, r.stderr
    lines = {line.split()[0]: line.split()[1] for line in r.stdout.splitlines() if line.strip()}
    assert lines["part_mask"] == "metaavatar-14"
    assert float(lines["chamfer_cm"]) == pytest.approx(1.0, rel=1e-4)


def test_demo_runs_every_mesh_pair_protocol(tmp_path):
    r = run_cli("metrics", "--demo", "--demo-dir", str(tmp_path), "--json")
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout)
    assert [row["protocol"] for row in rows] == ["occnet-v1", "metaavatar-cape-v1", "lvd-v1", "lvd-image-v1"]
    assert all(row["status"] == "ok" for row in rows)
    assert (tmp_path / "demo_pred.ply").exists() and (tmp_path / "demo_gt.ply").exists()
    assert 0.5 < rows[0]["iou"] < 1.0


def test_list_protocols():
    r = run_cli("metrics", "--list-protocols")
    assert r.returncode == 0
    for name in ("occnet-v1", "metaavatar-cape-v1", "lvd-v1"):
        assert name in r.stdout


@pytest.mark.parametrize(
    "args, message",
    [
        (["metrics", "missing.ply", "gt.obj"], "missing.ply: no such file"),
        (["metrics", "pred.ply", "gt.obj", "--protocol", "nope"], "unknown protocol 'nope'"),
        (["metrics", "pred.ply", "gt.obj", "--protocol", "lvd-registration-v1"], "scores joints regressed"),
        (["metrics", "pred.ply"], "give PRED and GT"),
        (["metrics", "pred.ply", "gt.obj", "--gt-weights", "w.npy"], "w.npy: cannot read part weights"),
    ],
)
def test_bad_input_is_one_line_with_exit_code_2(mesh_files, args, message):
    r = run_cli(*args, cwd=mesh_files[0].parent)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].startswith("avatarbench: error: ")
    assert message in r.stderr
    assert "Traceback" not in r.stderr


def test_broken_prediction_is_scored_with_penalty(tmp_path):
    gt = icosphere(0.3, 2)
    v = gt.vertices.copy()
    v[0] = np.nan
    np.savez(tmp_path / "pred.npz", vertices=v, faces=gt.faces)
    save_mesh(gt, tmp_path / "gt.ply")
    r = run_cli("metrics", str(tmp_path / "pred.npz"), str(tmp_path / "gt.ply"), "--json")
    assert r.returncode == 0, r.stderr
    row = json.loads(r.stdout)
    assert row["status"] == "failed" and "NaN" in row["error"] and row["iou"] == 0.0


def test_console_script_is_installed():
    # the setup.cfg entry point, as `pip install` creates it
    exe = os.path.join(os.path.dirname(sys.executable), "avatarbench")
    r = subprocess.run([exe, "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("avatarbench ")


def test_degenerate_faces_are_reported(tmp_path):
    gt = icosphere(0.3, 2)
    faces = np.vstack([gt.faces, [[0, 0, 1], [2, 2, 2]]])  # two degenerate faces added
    np.savez(tmp_path / "pred.npz", vertices=gt.vertices, faces=faces)
    save_mesh(gt, tmp_path / "gt.ply")
    r = run_cli("metrics", str(tmp_path / "pred.npz"), str(tmp_path / "gt.ply"), "--protocol", "lvd-v1")
    assert r.returncode == 0, r.stderr
    assert "has 2 degenerate faces" in r.stderr
