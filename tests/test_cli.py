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
    assert [row["protocol"] for row in rows] == ["occnet-v1", "metaavatar-cape-v1", "metaavatar-cape-bidirectional-v1",
                                                      "lvd-v1", "lvd-image-v1"]
    assert all(row["status"] == "ok" for row in rows)
    assert (tmp_path / "demo_pred.ply").exists() and (tmp_path / "demo_gt.ply").exists()
    assert 0.5 < rows[0]["iou"] < 1.0


def test_list_protocols():
    r = run_cli("metrics", "--list-protocols")
    assert r.returncode == 0
    for name in ("occnet-v1", "metaavatar-cape-v1", "lvd-v1"):
        assert name in r.stdout


def test_listing_methods_prints_no_warp_warning_on_a_cpu_machine():
    r = run_cli("methods")
    assert r.returncode == 0 and "metaavatar" in r.stdout
    assert "Warp" not in r.stderr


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


def _metrics_json(pred, gt, *extra):
    r = run_cli("metrics", str(pred), str(gt), "--json", *extra)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout), r.stderr


def test_an_empty_ply_is_empty_and_a_point_cloud_is_failed(tmp_path):
    import trimesh

    gt = save_mesh(icosphere(0.3, 2), tmp_path / "gt.ply")
    (tmp_path / "empty.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                                        "property float z\nelement face 0\nproperty list uchar int vertex_indices\n"
                                        "end_header\n")
    row, _ = _metrics_json(tmp_path / "empty.ply", gt)
    assert row["status"] == "empty" and row["iou"] == 0.0
    trimesh.PointCloud(icosphere(0.3, 2).vertices).export(tmp_path / "cloud.ply")
    row, _ = _metrics_json(tmp_path / "cloud.ply", gt)
    assert row["status"] == "failed" and "point cloud" in row["error"] and "162 vertices" in row["error"]
    assert row["iou"] == 0.0


def test_an_open_mesh_is_flagged_not_watertight(tmp_path):
    sphere = icosphere(0.3, 3)
    gt = save_mesh(sphere, tmp_path / "gt.ply")
    pred = save_mesh(sphere.__class__(sphere.vertices, sphere.faces[10:]), tmp_path / "open.ply")
    row, err = _metrics_json(pred, gt, "--protocol", "lvd-v1")
    assert row["watertight"] is False and "is not watertight" in err and "boundary" in err
    row, err = _metrics_json(gt, gt, "--protocol", "lvd-v1")
    assert row["watertight"] is True and "watertight" not in err


def test_an_iou_fallback_says_why_and_stores_the_reason(tmp_path):
    sphere = icosphere(0.3, 3)
    gt = save_mesh(sphere, tmp_path / "gt.ply")
    pred = save_mesh(sphere.__class__(sphere.vertices, sphere.faces[10:]), tmp_path / "open.ply")  # a hole
    row, err = _metrics_json(pred, gt, "--protocol", "metaavatar-cape-v1")
    assert row["iou_method"] == "sampled-fallback" and "not a closed oriented 2-manifold" in row["iou_reason"]
    assert "exact IoU fell back to sampling (" in err and "not a closed oriented 2-manifold" in err
    row, err = _metrics_json(gt, gt, "--protocol", "metaavatar-cape-v1")
    assert row["iou_method"] == "exact" and row["iou_reason"] is None and "fell back" not in err


def test_units_and_the_part_mask_are_warned_about(tmp_path):
    sphere = icosphere(0.3, 2)
    gt = save_mesh(sphere, tmp_path / "gt.ply")
    mm = save_mesh(sphere.with_vertices(sphere.vertices * 1000), tmp_path / "mm.ply")
    _, err = _metrics_json(mm, gt, "--protocol", "lvd-v1")
    assert "differ in size by 1000x" in err and "expects a person in metres" in err
    _, err = _metrics_json(mm, mm, "--protocol", "occnet-v1")  # any units, same size: nothing to say
    assert "note:" not in err
    _, err = _metrics_json(gt, gt, "--protocol", "metaavatar-cape-v1")
    assert "without --gt-weights every vertex is scored" in err
    np.save(tmp_path / "w.npy", np.zeros(sphere.n_vertices, dtype=np.int64) + 9)  # part 9: spine3, kept
    _, err = _metrics_json(gt, gt, "--protocol", "metaavatar-cape-v1", "--gt-weights", str(tmp_path / "w.npy"))
    assert "gt-weights" not in err
