"""`avatarbench bench device`: can this device run the benchmark, and what will the papers'
schedules cost on it? One prepared check for the first minutes on a lent accelerator.

1. **Scores.** The `ci` suite runs on the device into a fresh store, and on the CPU into
   another (or a CPU store given with ``reference``); every table value of the two is compared
   and the largest difference per metric is printed beside the gate's tolerance for it
   (`leaderboard.gate`, the tolerances of ``.ci/baseline.json`` where the checkout has it).
2. **Timings.** Each learned method's preset (``paper`` by default) runs on the shipped smoke
   data with every schedule key (`methods.params.schedule_keys`, validation intervals aside)
   cut to a few steps or one epoch, and once more per key with that key doubled, through the
   harness (`benchmarks.runner.run_suite`, so every stage is timed as in a suite). The time a
   key adds per unit gives each stage's projection for the full schedule:

       projected = fixed + sum_k  seconds_per_unit_k x full_value_k x data_ratio_k

   where ``data_ratio_k`` is 1 for a key counted in optimiser steps and, for a key counted in
   epochs, the frames the stage would see on the target data (synthetic-cape ``default`` for
   avatar methods, ``fitting`` for registration) over the frames it saw here. The projections
   are printed beside the training times the papers report.
3. **Environment.** Device name, driver, torch, CUDA and cuDNN versions, CPU.

Everything goes to ``device-check.json`` and ``device-check.md`` in the output folder. The
check runs on the CPU too (``device="cpu"``, fewer steps), which is how it is tested; the
branches only a GPU reaches are listed in docs/performance.md.
"""
from __future__ import annotations

import json
import math
import platform
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["DEFAULT_METHODS", "PAPER_TIMES", "StageProjection", "device_environment", "compare_scores",
           "timing_plan", "project_stage", "run_device_check", "main"]

# the learned methods the check times: MetaAvatar's family and baselines, LVD, then SNARF
DEFAULT_METHODS = ("metaavatar", "mlp", "posenc", "siren", "nasa", "leap", "scanimate", "lvd", "snarf")

# what the papers report, beside the projections (MetaAvatar Sup. Sec. 4 and its timing table:
# a V100; LVD Sup. Fig. 1 and Sec. 5: a GTX 1080 Ti; SNARF's README)
PAPER_TIMES = {
    ("metaavatar", "fit"): "fine-tuning 0.64-3.7 h per subject / cloth type on a V100 (256 epochs, all frames)",
    ("nasa", "fit"): "more than 10 h per model (200k iterations)",
    ("scanimate", "fit"): "more than 10 h, up to 30 h per model (its neural SDF alone 1000 epochs)",
    ("leap", "prepare"): "two days on all training and fine-tuning data",
    ("lvd", "predict"): "the descent converges in about 1 s on voxels (0.1 s on images) on a GTX 1080 Ti",
    ("snarf", "fit"): "about a day per model on CAPE on an RTX 2080 Ti (100k steps; xuchen-ethz/snarf README.md:118)",
}

# what a schedule key times, for the report
STAGE_NAMES = {
    "static_iterations": "Alg. 1 (meta-learned skinning)",
    "skinning_steps": "skinning network",
    "meta_epochs": "Alg. 2 (meta-learned SDF)",
    "finetune_epochs": "fine-tuning",
    "steps": "training",
    "lbs_steps": "LBS networks",
    "occ_steps": "occupancy network",
    "fit_steps": "fitting",
    "pretrain_epochs": "pre-training",
    "cycle_epochs": "skinning cycle",
    "sdf_epochs": "neural SDF",
    "epochs": "training (constant lr)",
    "decay_epochs": "training (decaying lr)",
}


def device_environment(device: str) -> dict:
    """The device's name and driver, torch, CUDA and cuDNN versions, the CPU and Python."""
    import torch

    from avatarbench.environment import cpu_model

    env = {"device": device, "torch": torch.__version__, "cuda": torch.version.cuda,
           "cudnn": torch.backends.cudnn.version() if torch.backends.cudnn.is_available() else None,
           "cpu": cpu_model(), "python": platform.python_version(), "torch_threads": torch.get_num_threads(),
           "device_name": "CPU", "driver": None}
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise RuntimeError(f"device {device!r} was asked for but torch sees no CUDA device "
                               f"(torch {torch.__version__}, built with CUDA {torch.version.cuda})")
        env["device_name"] = torch.cuda.get_device_name(torch.device(device))
        try:  # the driver is not in torch; nvidia-smi ships with it
            out = subprocess.run(["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"],
                                 capture_output=True, text=True, timeout=30)
            env["driver"] = out.stdout.strip().splitlines()[0] if out.returncode == 0 and out.stdout.strip() else None
        except (OSError, subprocess.TimeoutExpired):
            env["driver"] = None
    return env


# ----------------------------------------------------------------------------------- scores


def compare_scores(device_store: Path, reference_store: Path, tolerances: dict, suite: str = "ci") -> list[dict]:
    """Per metric: the largest absolute difference between the two stores' table values (the
    gate's values, `leaderboard.gate.gate_values`, matched on every key field), the reference
    value it was at, the gate's allowed difference there and whether it is within; values
    present in only one store are counted."""
    from avatarbench.leaderboard.gate import _VALUE_FIELDS, _tolerance, gate_values

    now, ref = gate_values(device_store, suite=suite), gate_values(reference_store, suite=suite)
    keys = [c for c in ref.columns if c not in ("suite", *_VALUE_FIELDS) and c in now.columns]
    merged = ref[keys + ["value"]].merge(now[keys + ["value"]], on=keys, how="outer", suffixes=("_cpu", "_device"),
                                         indicator=True)
    rows = []
    for metric, group in merged.groupby("metric", sort=True):
        both = group[group["_merge"] == "both"]
        a = both["value_cpu"].astype(float).to_numpy()
        b = both["value_device"].astype(float).to_numpy()
        diff = np.where(np.isnan(a) & np.isnan(b), 0.0, np.abs(b - a))  # both undefined: the same
        diff = np.where(np.isnan(diff), np.inf, diff)  # one of them undefined: as far apart as can be
        tol = _tolerance(tolerances, str(metric))
        worst = int(np.argmax(diff)) if len(diff) else None
        largest = float(diff[worst]) if worst is not None else 0.0
        allowed = tol.allowed(float(a[worst])) if worst is not None else tol.abs
        rows.append({"metric": str(metric), "values": int(len(both)),
                     "only_one_store": int((group["_merge"] != "both").sum()),
                     "largest_difference": largest if np.isfinite(largest) else None,
                     "at_value": float(a[worst]) if worst is not None else None, "allowed": float(allowed),
                     "within": bool(largest <= allowed and (group["_merge"] == "both").all())})
    return rows


def _gate_tolerances(path: Path | None) -> tuple[dict, str]:
    from avatarbench.leaderboard.gate import DEFAULT_TOLERANCE, _check_tolerances, read_baseline

    if path is not None and Path(path).is_file():
        return read_baseline(path).tolerances, str(path)
    return _check_tolerances({"default": DEFAULT_TOLERANCE}, "default"), "the gate's default"


# ----------------------------------------------------------------------------------- timings


def _is_epochs(key: str) -> bool:
    return "epoch" in key


def timing_plan(method_cls: type, preset: str, steps: int) -> tuple[dict, dict[str, tuple[Any, Any, Any]]]:
    """The base overrides (every timed schedule key at its low value) and, per timed key,
    (low, high, full value): one epoch and two for a key counted in epochs, ``steps`` and
    twice that for one counted in steps, never above the full value. Validation intervals
    (``*_every``) are left as they are: with so few steps no validation runs."""
    from avatarbench.methods.params import parameter_types, resolve_params, schedule_keys

    values = resolve_params(method_cls, preset)
    types = parameter_types(method_cls.Parameters)
    plan = {}
    for key in schedule_keys(method_cls):
        if key.endswith("_every"):
            continue
        full = values[key]
        low, high = (1, 2) if _is_epochs(key) else (steps, 2 * steps)
        if full <= low:  # a schedule already this short: time it at half and at full
            low, high = full / 2, full
        cast = types[key] if types[key] in (int, float) else float
        low, high = cast(low), cast(high)
        if cast is int:
            low = max(1, low)
            high = max(low + 1, high)
        plan[key] = (low, high, full)
    return {k: v[0] for k, v in plan.items()}, plan


@dataclass
class StageProjection:
    """One stage of one method: the seconds it took at the low values (``base_s``), the
    seconds each key adds per unit, and the projected seconds of the full schedule."""

    method: str
    stage: str  # prepare | fit | predict
    base_s: float
    per_unit_s: dict[str, float] = field(default_factory=dict)
    full_values: dict[str, float] = field(default_factory=dict)
    data_ratio: dict[str, float] = field(default_factory=dict)
    projected_s: float = float("nan")
    note: str = ""


def project_stage(method: str, stage: str, base_s: float, low: dict[str, float], doubled_s: dict[str, float],
                  high: dict[str, float], full: dict[str, float], data_ratio: dict[str, float]) -> StageProjection:
    """A stage's projection from its time at the low values (``base_s``) and with each key
    raised to its high value (``doubled_s[k]``): a linear model of time in each key's value,
    so the fixed part is base_s minus what the low values cost. Differences below zero (timing
    noise on a stage too short to measure) count as zero."""
    per_unit = {k: max(0.0, (doubled_s[k] - base_s) / (high[k] - low[k])) for k in doubled_s}
    fixed = max(0.0, base_s - sum(per_unit[k] * low[k] for k in per_unit))
    projected = fixed + sum(per_unit[k] * full[k] * data_ratio.get(k, 1.0) for k in per_unit)
    return StageProjection(method, stage, base_s, per_unit, {k: float(full[k]) for k in per_unit},
                           {k: float(data_ratio.get(k, 1.0)) for k in per_unit}, projected)


def _target_frames(task: str) -> tuple[str, int, int]:
    """(preset, training frames, fitting frames per subject) of the data a projection targets:
    synthetic-cape ``default`` for avatar methods, ``fitting`` for registration (frames as
    its preset plans them, before any are dropped)."""
    from avatarbench.datasets.synthetic import PRESETS

    name = "fitting" if task != "avatar" else "default"
    p = PRESETS[name]
    per_outfit = len(p.actions) * p.frames_per_action
    train = p.n_train_subjects * p.outfits_per_subject * per_outfit
    finetune = len(p.finetune_actions) * p.frames_per_action
    finetune -= len(p.finetune_actions) * math.ceil((p.frames_per_action - p.interpolation_offset)
                                                    / p.interpolation_every)  # the held-out frames
    return name, train, finetune


def _timing_suite(methods: list[tuple[str, str, str, dict]], stride: int) -> str:
    """YAML of a suite on the shipped smoke data with one entry per (name, preset, label, params)."""
    import yaml

    entries = [{"name": n, "preset": p, "label": label, "params": params} for n, p, label, params in methods]
    suite = {"name": "device-timing", "description": "the device check's timing cells",
             "dataset": {"name": "synthetic-cape", "preset": "smoke", "seed": 0, "source": "shipped"},
             "protocol": "metaavatar-cape-v1", "extraction": {"spacing_cm": 1.7, "components": "all", "coarse": 4},
             "priors": {"skinning_body_prior": True}, "methods": entries,
             "registration": {"protocol": "lvd-registration-v1", "frame_stride": 1000}, "budgets": ["all"],
             "seeds": [0], "eval_splits": ["extrapolation"], "eval_frame_stride": stride,
             "tables": [{"name": "main", "title": "device check", "rows": "method", "columns": "split",
                         "metrics": ["chamfer_cm"], "where": {"budget": "all"}}]}
    return yaml.safe_dump(suite, sort_keys=False)


def time_methods(names: list[str], *, preset: str, device: str, out: Path, steps: int,
                 progress: bool = True) -> tuple[list[StageProjection], list[dict], list[str]]:
    """Run the timing cells (`timing_plan` per method) and project every stage; also the
    cells that failed in a stage and those that trained but had no surface to score."""
    from avatarbench.benchmarks.runner import expand_cells, run_suite
    from avatarbench.benchmarks.suite import load_suite_text
    from avatarbench.benchmarks.tasks import task_for
    from avatarbench.datasets.registry import open_dataset
    from avatarbench.leaderboard.store import ResultsStore
    from avatarbench.methods.params import inference_keys
    from avatarbench.methods.registry import get_method

    entries, plans = [], {}
    for name in names:
        cls = get_method(name)
        base, plan = timing_plan(cls, preset, steps)
        plans[name] = (cls, base, plan)
        entries.append((name, preset, f"{name} base", base))
        for key, (_, high, _) in plan.items():
            entries.append((name, preset, f"{name} {key} x2", {**base, key: high}))
    suite = load_suite_text(_timing_suite(entries, stride=1000), "avatarbench:device-timing")
    store_dir = out / f"timing-{device.replace(':', '-')}"
    run_suite(suite, results_dir=store_dir, device=device, progress=progress)
    dataset = open_dataset(suite.dataset, base_dir=suite.base_dir, progress=False)
    store = ResultsStore(store_dir)
    cells_failed, no_surface = [], []

    def stage_seconds(label: str) -> dict[str, float]:
        cell = expand_cells(suite, dataset, [label])[0]
        runs = store.read_cell("runs", cell.key)
        if len(runs) and runs["status"].iloc[0] != "ok":
            error = str(runs["error"].iloc[0]).splitlines()[0]
            if error.startswith("FailedPrediction"):  # it trained; its few steps left no surface to score
                no_surface.append(label)
            else:
                cells_failed.append({"cell": label, "error": error})
        timings = store.read_cell("timings", cell.key)
        return {str(r.stage): float(r.wall_s) for r in timings.itertuples()}

    projections = []
    for name, (cls, base, plan) in plans.items():
        at_base = stage_seconds(f"{name} base")
        task = task_for(cls.spec).name
        target, train_frames, fit_frames = _target_frames(task)
        here_train = sum(len(dataset.split_frames(sid, "train")) for sid in dataset.train_subjects)
        runs = store.read_cell("runs", expand_cells(suite, dataset, [f"{name} base"])[0].key)
        here_fit = float(runs["n_fit_frames"].iloc[0]) if len(runs) and "n_fit_frames" in runs.columns \
            and runs["n_fit_frames"].notna().iloc[0] else float("nan")
        fit_keys = set(inference_keys(cls))
        for stage in ("prepare", "fit"):
            keys = [k for k in plan if (k in fit_keys) == (stage == "fit")]
            if stage not in at_base:
                continue
            doubled = {}
            for k in keys:
                seconds = stage_seconds(f"{name} {k} x2")
                if stage in seconds:
                    doubled[k] = seconds[stage]
            ratio_frames = (fit_frames / here_fit if stage == "fit" else train_frames / here_train)
            ratio = {k: (ratio_frames if _is_epochs(k) and np.isfinite(ratio_frames) else 1.0) for k in doubled}
            p = project_stage(name, stage, at_base[stage], {k: plan[k][0] for k in doubled}, doubled,
                              {k: plan[k][1] for k in doubled}, {k: plan[k][2] for k in doubled}, ratio)
            if any(_is_epochs(k) for k in doubled):
                p.note = (f"epochs scaled from {here_fit if stage == 'fit' else here_train:g} frames here to "
                          f"{fit_frames if stage == 'fit' else train_frames} ({target})")
            projections.append(p)
        if "predict" in at_base:
            projections.append(StageProjection(name, "predict", at_base["predict"], projected_s=at_base["predict"],
                                               note="all queries of the base cell, as run"))
    return projections, cells_failed, no_surface


# ----------------------------------------------------------------------------------- report


def _seconds_text(s: float) -> str:
    if not np.isfinite(s):
        return "-"
    if s < 120:
        return f"{s:.1f} s"
    if s < 7200:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.1f} h"


def to_markdown(report: dict) -> str:
    """The check's Markdown: environment, score agreement, stage projections."""
    env = report["environment"]
    lines = [f"# Device check: {env['device_name']} ({env['device']})", "",
             f"{report['date']}, commit {report['commit'] or 'unknown'}; torch {env['torch']}, CUDA {env['cuda']}, "
             f"cuDNN {env['cudnn']}, driver {env['driver']}; CPU {env['cpu']}, Python {env['python']}; "
             f"preset `{report['preset']}`; {report['wall_s']:.0f} s in all.", ""]
    if report.get("scores") is not None:
        lines += [f"## Scores: `{report['suite']}` on {env['device']} against the CPU", "",
                  f"Tolerances: {report['tolerances_from']}. Reference store: {report['reference']}.", "",
                  "| metric | values | largest difference | at value | allowed | within |", "|---|---|---|---|---|---|"]
        for r in report["scores"]:
            diff = "-" if r["largest_difference"] is None else f"{r['largest_difference']:.3g}"
            at = "-" if r["at_value"] is None else f"{r['at_value']:.4g}"
            lines.append(f"| {r['metric']} | {r['values']} (+{r['only_one_store']} in one store only) | {diff} | "
                         f"{at} | {r['allowed']:.3g} | {'yes' if r['within'] else '**no**'} |")
        lines.append("")
    if report.get("timings") is not None:
        lines += ["## Projected times of the full schedules", "",
                  "Per stage: its seconds at the check's short schedule, the seconds each schedule key adds "
                  "per unit, and the projection for the preset's full values (docs/performance.md).", "",
                  "| method | stage | measured | per unit of each key | projected | papers report |",
                  "|---|---|---|---|---|---|"]
        for t in report["timings"]:
            units = "; ".join(f"{STAGE_NAMES.get(k, k)} (`{k}`: {t['full_values'][k]:g}"
                              f"{' x ' + format(t['data_ratio'][k], '.3g') if t['data_ratio'][k] != 1 else ''}) "
                              f"{t['per_unit_s'][k]:.3g} s" for k in t["per_unit_s"]) or "-"
            note = f" ({t['note']})" if t["note"] else ""
            paper = PAPER_TIMES.get((t["method"], t["stage"]), "-")
            lines.append(f"| {t['method']} | {t['stage']} | {_seconds_text(t['base_s'])} | {units} | "
                         f"{_seconds_text(t['projected_s'])}{note} | {paper} |")
        if report.get("failed_cells"):
            lines += ["", "Failed timing cells: " + "; ".join(f"{c['cell']} ({c['error']})"
                                                              for c in report["failed_cells"])]
        if report.get("no_surface_cells"):
            lines += ["", "No surface to score after the short schedule (their stages are timed; a method trained "
                          "from scratch need not form one in a few steps): " + ", ".join(report["no_surface_cells"])]
        lines.append("")
    return "\n".join(lines)


def run_device_check(device: str = "cpu", *, out: str | Path, preset: str = "paper",
                     methods: list[str] | None = None, steps: int | None = None, reference: str | Path | None = None,
                     tolerances: str | Path | None = ".ci/baseline.json", scores: bool = True, timings: bool = True,
                     suite: str = "ci", progress: bool = True) -> dict:
    """Run the check (see the module docstring) and write ``device-check.json`` and
    ``device-check.md`` to ``out``; returns the report. ``steps``: the low step count of a key
    counted in steps (default 20 on a GPU, 4 on the CPU). ``reference``: a store of the `ci`
    suite run on the CPU (default: run it here). ``tolerances``: a gate baseline whose
    tolerances apply (default ``.ci/baseline.json`` if it exists, else the gate's default).
    ``suite``: the suite whose scores are compared (a shipped name or a YAML path; `ci`)."""
    from avatarbench.benchmarks.runner import run_suite
    from avatarbench.benchmarks.suite import load_suite
    from avatarbench.geometry import atomic_write_bytes
    from avatarbench.leaderboard.store import provenance
    from avatarbench.methods.registry import get_method

    started = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = list(methods or DEFAULT_METHODS)
    for name in names:
        get_method(name)  # an unknown name fails before anything runs
    steps = steps or (20 if device.startswith("cuda") else 4)
    env = device_environment(device)
    report: dict[str, Any] = {"environment": env, "preset": preset, "steps": steps, "methods": names,
                              "date": time.strftime("%Y-%m-%d"), "commit": provenance()["git_commit"], "scores": None,
                              "timings": None, "reference": None, "tolerances_from": None}
    if scores:
        scored = load_suite(suite)
        device_store = out / f"{scored.name}-{device.replace(':', '-')}"
        run_suite(scored, results_dir=device_store, device=device, progress=progress)
        if reference is None:
            reference = out / f"{scored.name}-cpu-reference"
            run_suite(scored, results_dir=reference, device="cpu", progress=progress)
        tol, source = _gate_tolerances(Path(tolerances) if tolerances else None)
        report.update(scores=compare_scores(device_store, Path(reference), tol, suite=str(suite)),
                      reference=str(reference), tolerances_from=source, suite=scored.name)
    if timings:
        projections, failed, no_surface = time_methods(names, preset=preset, device=device, out=out, steps=steps,
                                                       progress=progress)
        report["timings"] = [asdict(p) for p in projections]
        report["failed_cells"], report["no_surface_cells"] = failed, no_surface
    report["wall_s"] = time.perf_counter() - started
    atomic_write_bytes(out / "device-check.json", json.dumps(report, indent=1, default=float).encode())
    atomic_write_bytes(out / "device-check.md", to_markdown(report).encode())
    return report


def main(device: str = "cpu", out: str = "device-check", **kwargs) -> int:
    """The CLI's entry: run the check, print its Markdown; exit 1 if a score differs by more
    than its tolerance or a timing cell failed in a stage (one that only had no surface to
    score after its few steps does not count)."""
    report = run_device_check(device, out=out, **kwargs)
    print(to_markdown(report))
    print(f"wrote {Path(out) / 'device-check.json'} and {Path(out) / 'device-check.md'}", file=sys.stderr)
    bad = [r for r in report["scores"] or [] if not r["within"]]
    return 1 if bad or report.get("failed_cells") else 0
