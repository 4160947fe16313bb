"""The device check (`avatarbench bench device`, issue 37) on its CPU path: the projection's
arithmetic, the timing plan, the score comparison against a perturbed store, and a small end
to end run through the CLI."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from avatarbench.benchmarks.device_check import DEFAULT_METHODS, PAPER_TIMES, compare_scores, project_stage, timing_plan
from avatarbench.methods.registry import get_method

# two reference baselines on the shipped smoke data: no training, so the comparison runs in seconds
CLI = str(Path(sys.executable).parent / "avatarbench")

SCORE_SUITE = """
name: device-scores
description: reference baselines for the device check's tests
dataset: {name: synthetic-cape, preset: smoke, seed: 0, source: shipped}
protocol: metaavatar-cape-v1
methods: [{name: body-lbs, preset: smoke}, {name: nearest-frame, preset: smoke}]
budgets: [all]
seeds: [0]
eval_splits: [extrapolation]
eval_frame_stride: 20
tables:
  - {name: main, title: scores, rows: method, columns: split, metrics: [chamfer_cm, p2s_cm], where: {budget: all}}
"""


def test_a_stage_projects_linearly_in_each_key():
    # 10 s at 1 epoch and 4 steps; 13 s at 2 epochs, 12 s at 8 steps: 3 s an epoch, 0.5 s a step, 5 s fixed
    p = project_stage("m", "prepare", 10.0, {"epochs": 1, "steps": 4}, {"epochs": 13.0, "steps": 12.0},
                      {"epochs": 2, "steps": 8}, {"epochs": 100, "steps": 1000}, {"epochs": 2.0})
    assert p.per_unit_s == pytest.approx({"epochs": 3.0, "steps": 0.5})
    assert p.projected_s == pytest.approx(5.0 + 3.0 * 100 * 2.0 + 0.5 * 1000)  # epochs over twice the frames
    assert p.data_ratio == {"epochs": 2.0, "steps": 1.0}
    # a doubled run faster than the base (noise on a stage too short to time) adds nothing
    noisy = project_stage("m", "fit", 2.0, {"steps": 4}, {"steps": 1.5}, {"steps": 8}, {"steps": 100}, {})
    assert noisy.per_unit_s == {"steps": 0.0} and noisy.projected_s == pytest.approx(2.0)


def test_the_timing_plan_cuts_every_schedule_key_but_validation_intervals():
    cls = get_method("metaavatar")
    base, plan = timing_plan(cls, "paper", steps=5)
    assert "static_eval_every" not in plan and "skinning_eval_every" not in plan
    assert {"static_iterations", "meta_epochs", "finetune_epochs"} <= set(plan)
    # the full values are the paper's schedule: 256 fine-tuning epochs (MetaAvatar Sup. Sec. 4)
    assert plan["finetune_epochs"][2] == 256 and plan["static_iterations"][2] == 160000
    for key, (low, high, full) in plan.items():
        assert base[key] == low and low < high <= max(full, 2)
        if "epoch" in key:
            assert (low, high) == (1, 2)
        else:
            assert (low, high) == (5, 10)
    lvd_base, lvd_plan = timing_plan(get_method("lvd"), "paper", steps=5)
    assert set(lvd_plan) == {"epochs", "decay_epochs"} and lvd_base == {"epochs": 1, "decay_epochs": 1}
    assert lvd_plan["epochs"] == (1, 2, 500)  # the supplementary's 500 + 500 epochs
    snarf_base, snarf_plan = timing_plan(get_method("snarf"), "paper", steps=5)
    assert snarf_plan == {"steps": (5, 10, 100000)} and snarf_base == {"steps": 5}  # cape.yaml's max_steps
    assert "snarf" in DEFAULT_METHODS and ("snarf", "fit") in PAPER_TIMES


@pytest.fixture(scope="module")
def score_stores(tmp_path_factory):
    from avatarbench.benchmarks.runner import run_suite
    from avatarbench.benchmarks.suite import load_suite

    folder = tmp_path_factory.mktemp("device-scores")
    suite_path = folder / "device-scores.yaml"
    suite_path.write_text(SCORE_SUITE)
    suite = load_suite(suite_path)
    a, b = folder / "a", folder / "b"
    run_suite(suite, results_dir=a, progress=False)
    run_suite(suite, results_dir=b, progress=False)
    return suite_path, a, b


def test_two_cpu_runs_agree_and_a_perturbed_value_is_found(score_stores, tmp_path):
    from avatarbench.leaderboard.gate import _check_tolerances
    from avatarbench.leaderboard.store import ResultsStore

    suite_path, a, b = score_stores
    tol = _check_tolerances({"default": {"abs": 0.001, "rel": 0.01}}, "test")
    same = compare_scores(a, b, tol, suite=str(suite_path))
    assert {r["metric"] for r in same} == {"chamfer_cm", "p2s_cm"}
    assert all(r["largest_difference"] == 0.0 and r["within"] and r["values"] == 2 for r in same)

    moved = tmp_path / "moved"
    shutil.copytree(b, moved)
    store = ResultsStore(moved)
    runs = store.read("runs")
    key = runs.loc[runs["method"] == "nearest-frame", "cell"].iloc[0]
    run = {k: v for k, v in store.read_cell("runs", key).iloc[0].to_dict().items()
           if k not in ("cell", "n_score_rows", "n_timing_rows")}
    scores = store.read_cell("scores", key).drop(columns="cell")
    scores.loc[scores["metric"] == "chamfer_cm", "value"] += 0.25
    store.write_cell(key, run, scores, store.read_cell("timings", key).drop(columns="cell"))
    out = {r["metric"]: r for r in compare_scores(moved, a, tol, suite=str(suite_path))}
    assert out["chamfer_cm"]["largest_difference"] == pytest.approx(0.25, abs=1e-9)
    assert not out["chamfer_cm"]["within"]
    assert out["chamfer_cm"]["allowed"] == pytest.approx(max(0.001, 0.01 * out["chamfer_cm"]["at_value"]))
    assert out["p2s_cm"]["largest_difference"] == 0.0 and out["p2s_cm"]["within"]


@pytest.mark.slow
def test_the_cpu_check_runs_end_to_end_from_the_cli(score_stores, tmp_path):
    suite_path, a, _ = score_stores
    out = tmp_path / "check"
    cmd = [CLI, "bench", "device", "--device", "cpu", "--quick", "--methods",
           "siren,lvd", "--steps", "2", "--out", str(out), "--suite", str(suite_path), "--reference", str(a)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads((out / "device-check.json").read_text())
    assert report["environment"]["device_name"] == "CPU" and report["preset"] == "smoke"
    assert report["scores"] and all(r["within"] for r in report["scores"])
    stages = {(t["method"], t["stage"]): t for t in report["timings"]}
    assert {("siren", "prepare"), ("siren", "fit"), ("lvd", "prepare"), ("lvd", "predict")} <= set(stages)
    siren_fit = stages[("siren", "fit")]
    assert set(siren_fit["per_unit_s"]) == {"finetune_epochs"}
    # the full schedule (its epochs times the target's frames over these) is at least the one epoch run here
    assert siren_fit["full_values"]["finetune_epochs"] * siren_fit["data_ratio"]["finetune_epochs"] >= 1
    assert siren_fit["projected_s"] >= siren_fit["base_s"] - 1e-9
    assert all(t["projected_s"] > 0 for t in report["timings"])
    md = (out / "device-check.md").read_text()
    assert "| siren | fit |" in md and "Projected times" in md and "| chamfer_cm |" in md
    assert md in done.stdout


def test_bad_device_check_requests_are_named(tmp_path):
    from avatarbench.benchmarks.device_check import run_device_check

    with pytest.raises(KeyError, match="no-such-method"):
        run_device_check("cpu", out=tmp_path, methods=["no-such-method"])
    done = subprocess.run([CLI, "bench", "device", "--no-scores", "--no-timings"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode != 0 and "leave nothing to check" in done.stderr
    import torch

    if not torch.cuda.is_available():
        done = subprocess.run([CLI, "bench", "device", "--device", "cuda", "--out",
                               str(tmp_path / "x")], capture_output=True, text=True, timeout=300)
        assert done.returncode != 0 and "no CUDA device" in done.stderr
