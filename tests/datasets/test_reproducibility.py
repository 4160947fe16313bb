"""The data a suite is scored on are pinned: the shipped smoke data are intact, regenerating
them gives the same bytes under the lock, and generation does not depend on thread counts, CPU
feature dispatch or the process (docs/reproducibility.md)."""
import json
import os
import subprocess
import sys

import pytest

from avatarbench.datasets.errors import DatasetError
from avatarbench.datasets.synthetic import (PRESETS, SyntheticCape, dataset_version, frames_content_sha256, made_with,
                                            shipped_dataset, synthesize)
from avatarbench.environment import version_differences

# A few seconds of simulated cloth: smoke's topology and cloth types, two short actions.
MICRO = {"frames_per_action": 3, "interpolation_every": 3, "interpolation_offset": 1,
         "actions": ["walk", "kick"], "finetune_actions": ["walk"], "n_train_subjects": 1}
# Other CPUs as one machine can pretend to be them: torch's kernels without vector extensions,
# OpenBLAS's and NumPy's oldest code paths, MKL limited to SSE4.2; and one thread or two.
VARIANTS = {
    "two threads": {"OMP_NUM_THREADS": "2"},
    "one thread": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "ANNY_CACHE_DIR": None},  # builds its own cache
    "older CPU": {"ATEN_CPU_CAPABILITY": "default", "OPENBLAS_CORETYPE": "Sandybridge",
                  "NPY_DISABLE_CPU_FEATURES": "AVX2 FMA3 AVX512F", "MKL_ENABLE_INSTRUCTIONS": "SSE4_2"},
}


def _why(made: dict, shipped: dict) -> str:
    """The versions that differ between this environment and the one that made the shipped data."""
    diffs = version_differences(made.get("packages", {}), shipped.get("packages", {}),
                                what_now="regenerated here", what_then="shipped data made")
    return "; ".join(diffs) or (f"the same package versions (shipped data made on {shipped.get('cpu')!r}, "
                                f"regenerated on {made.get('cpu')!r})")


def test_the_shipped_smoke_data_are_intact_and_say_what_made_them():
    data = SyntheticCape(shipped_dataset("smoke", seed=0))
    assert frames_content_sha256(data) == data.content_sha256  # every frame file as written
    assert data.manifest["preset"]["name"] == "smoke" and data.manifest["seed"] == 0
    packages = data.made_with["packages"]
    assert {"anny", "mujoco", "warp-lang", "torch", "numpy"} <= set(packages) and all(packages.values())
    # the folder's version is what this generator computes for the preset under those versions
    if {k: packages[k] for k in ("anny", "mujoco")} == {k: made_with()["packages"][k] for k in ("anny", "mujoco")}:
        assert data.version == dataset_version(PRESETS["smoke"], 0)
    with pytest.raises(DatasetError, match="no shipped synthetic-cape data for preset 'default'"):
        shipped_dataset("default", seed=0)


@pytest.mark.slow
def test_regenerating_the_smoke_data_gives_the_shipped_bytes(tmp_path):
    """The `smoke` and `ci` suites score the shipped smoke data; this fails when the generator or
    a package that makes the data (MuJoCo, Anny, Warp, torch, ...) changes what they are."""
    shipped = SyntheticCape(shipped_dataset("smoke", seed=0))
    regenerated = SyntheticCape(synthesize("smoke", seed=0, data_dir=tmp_path, progress=False))
    assert regenerated.content_sha256 == shipped.content_sha256, (
        f"the smoke data (the smoke and ci suites' data) regenerated here are not the shipped ones: content "
        f"sha256 {regenerated.content_sha256[:16]}, shipped {shipped.content_sha256[:16]}; "
        f"{_why(regenerated.made_with, shipped.made_with)}. Install with the lock (pip install -c "
        "requirements.lock ...), or re-ship the data and re-measure (docs/reproducibility.md)")
    assert regenerated.version == shipped.version


@pytest.mark.slow
def test_generation_is_bit_identical_across_threads_cpu_dispatch_and_processes(tmp_path):
    sets = [arg for k, v in MICRO.items() for arg in ("--set", f"{k}={json.dumps(v)}")]
    procs = {}
    for name, env in VARIANTS.items():  # each in a fresh process of its own, all at once
        # None: a fresh Anny cache of the variant's own, so the cache's build is compared too
        env = {k: str(tmp_path / f"anny-{name.replace(' ', '-')}") if v is None else v for k, v in env.items()}
        procs[name] = subprocess.Popen(
            [sys.executable, "-m", "avatarbench.cli", "data", "synth", "--quiet", "--data-dir",
             str(tmp_path / name.replace(" ", "-")), *sets],
            env={**os.environ, **env}, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    hashes = {}
    for name, proc in procs.items():
        out, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, f"{name}: {err}"
        hashes[name] = SyntheticCape(out.strip().splitlines()[-1]).content_sha256
    assert len(set(hashes.values())) == 1, hashes


def test_a_suite_reads_the_shipped_data_in_place_and_refuses_what_cannot_be_shipped(tmp_path):
    from avatarbench.datasets.registry import open_dataset, reopen_dataset
    from avatarbench.datasets.synthetic import SHIPPED_DATA_DIR

    data = open_dataset({"name": "synthetic-cape", "preset": "smoke", "seed": 0, "source": "shipped"},
                        data_dir=tmp_path)
    assert data.path.is_relative_to(SHIPPED_DATA_DIR) and not any(tmp_path.iterdir())  # nothing generated
    assert reopen_dataset(data.locator(), expect_version=data.version).content_sha256 == data.content_sha256
    with pytest.raises(DatasetError, match="source must be one of generated, shipped, got 'downloaded'"):
        open_dataset({"name": "synthetic-cape", "preset": "smoke", "source": "downloaded"}, data_dir=tmp_path)
    with pytest.raises(DatasetError, match="overrides need source: generated"):
        open_dataset({"name": "synthetic-cape", "preset": "smoke", "source": "shipped",
                      "overrides": {"frames_per_action": 3}}, data_dir=tmp_path)
    with pytest.raises(DatasetError, match="no shipped synthetic-cape data for preset 'smoke', seed 1"):
        open_dataset({"name": "synthetic-cape", "preset": "smoke", "seed": 1, "source": "shipped"}, data_dir=tmp_path)


def test_the_ci_baseline_was_made_on_the_shipped_data_under_this_lock():
    """A lock refresh or re-shipped data without a refreshed `.ci/baseline.json` would fail the
    gate at the end of .ci/run with exit code 3; this says so in a second."""
    from pathlib import Path

    from avatarbench.environment import lock_sha256
    from avatarbench.leaderboard.gate import read_baseline

    baseline = read_baseline(Path(__file__).resolve().parents[2] / ".ci" / "baseline.json")
    data = SyntheticCape(shipped_dataset("smoke", seed=0))
    assert baseline.inputs["dataset"]["content_sha256"] == data.content_sha256
    assert baseline.inputs["dataset"]["version"] == data.version
    assert baseline.inputs["lock_sha256"] == lock_sha256(), "requirements.lock changed: refresh .ci/baseline.json"
