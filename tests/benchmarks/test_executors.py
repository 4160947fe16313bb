"""Executors: local processes, Ray (a real local cluster) and Slurm through submitit (a real
cluster where one runs, else submitit's local executor) give the same stores as a local run."""
import io
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pandas as pd
import pytest

from avatarbench.benchmarks.executors import (ExecutorError, RayExecutor, Resources, SlurmExecutor,
                                              SlurmOptions, cell_resources, load_slurm_profile, make_executor)
from avatarbench.benchmarks.runner import Cell, run_suite
from avatarbench.benchmarks.suite import load_suite
from avatarbench.leaderboard.store import ResultsStore
from tests.benchmarks.conftest import write_suite

BASELINES = ["gt-oracle", "body-lbs", "nearest-frame"]
SCORE_KEY = ["cell", "split", "stage", "view", "action", "frame", "metric"]
REPO = Path(__file__).resolve().parents[2]


def _scores(results) -> pd.DataFrame:
    s = ResultsStore(results).read("scores")
    return s.sort_values(SCORE_KEY).reset_index(drop=True)


def _assert_same_store(a, b, methods=None):
    """The same cells, statuses and score rows, every value equal to the last bit."""
    ra, rb = ResultsStore(a).read("runs"), ResultsStore(b).read("runs")
    if methods is not None:
        ra = ra[ra.method.isin(methods)]
    assert sorted(ra.cell) == sorted(rb.cell)
    assert dict(zip(ra.cell, ra.status)) == dict(zip(rb.cell, rb.status))
    sa, sb = _scores(a), _scores(b)
    if methods is not None:
        sa = sa[sa.method.isin(methods)].reset_index(drop=True)
    cols = SCORE_KEY + ["value", "frame_status", "mesh_sha256"]
    pd.testing.assert_frame_equal(sa[cols], sb[cols], check_exact=True)


def _slurm_up() -> bool:
    """Whether a Slurm cluster answers here with a node that takes jobs (.ci/slurm/start.sh)."""
    if shutil.which("sinfo") is None:
        return False
    try:
        states = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True, timeout=20).stdout
    except (OSError, subprocess.SubprocessError):
        return False
    return any(s.rstrip("*") in ("idle", "mixed", "allocated", "completing") for s in states.split())


SLURM_UP = _slurm_up()


def _cell(method: str) -> Cell:
    return Cell(method, "smoke", (), "subject", "coat", "all", 0, "v", "metaavatar-cape-v1")


# --- fast: options, scripts and errors ------------------------------------------------------------------------


def test_unknown_executor_and_missing_packages_say_what_to_do(monkeypatch, tmp_path):
    with pytest.raises(ExecutorError, match="unknown executor 'dask'; executors: local, ray, slurm"):
        make_executor("dask")
    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed
    with pytest.raises(ExecutorError, match=r"pip install 'avatarbench\[ray\]'"):
        RayExecutor()._connect()
    monkeypatch.setitem(sys.modules, "submitit", None)
    with pytest.raises(ExecutorError, match=r"pip install 'avatarbench\[slurm\]'"):
        SlurmExecutor(tmp_path).sbatch_script(3)


def test_a_slurm_profile_is_merged_under_the_flags_and_checked(tmp_path):
    profile = tmp_path / "cluster.yaml"
    profile.write_text(textwrap.dedent("""
        partition: gpu
        time: "2:30:00"
        gpus_per_node: 1
        cpus_per_task: 4
        mem_gb: 32G
        setup: ["source /shared/venv/bin/activate"]
        sbatch: {account: proj42, qos: normal}
    """))
    opts = load_slurm_profile(profile)
    assert (opts.partition, opts.time_min, opts.gpus_per_node, opts.cpus_per_task, opts.mem_gb) == \
        ("gpu", 150, 1, 4, 32.0)
    merged = opts.merged(partition="debug", time_min=None, mem_gb=8)  # flags given win, None keeps the profile
    assert (merged.partition, merged.time_min, merged.mem_gb, merged.additional) == ("debug", 150, 8, opts.additional)
    profile.write_text("partition: gpu\nwalltime: 10\n")
    with pytest.raises(ExecutorError, match=r"cluster.yaml: unknown Slurm profile key\(s\) \['walltime'\]"):
        load_slurm_profile(profile)


def test_slurm_dry_run_prints_the_sbatch_script_and_submits_nothing(tmp_path):
    pytest.importorskip("submitit")
    opts = SlurmOptions(partition="gpu", time_min=90, gpus_per_node=1, cpus_per_task=4, mem_gb=16,
                        array_parallelism=2, setup=["module load cuda"], additional={"account": "proj42"})
    out = io.StringIO()
    ex = SlurmExecutor(tmp_path / "jobs", opts, device="cuda", dry_run=True, out=out)
    assert list(ex.run([_cell("body-lbs"), _cell("gt-oracle"), _cell("nearest-frame")], ())) == []
    script = out.getvalue()
    for line in ("#SBATCH --partition=gpu", "#SBATCH --time=90", "#SBATCH --gpus-per-node=1",
                 "#SBATCH --cpus-per-task=4", "#SBATCH --mem=16GB", "#SBATCH --array=0-2%2",
                 "#SBATCH --account=proj42", "module load cuda", "-m submitit.core._submit"):
        assert line in script, line
    assert script.count("#!/bin/bash") == 1  # one array: the three cells ask for the same resources
    assert not (tmp_path / "jobs").exists()
    # without flags, a cell on cuda asks for one GPU, on cpu for none
    assert cell_resources("body-lbs", "cuda", 2) == Resources(cpus=2, gpus=1.0)
    assert cell_resources("body-lbs", "cpu", 2) == Resources(cpus=2, gpus=0.0)


# --- slow: real runs --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def local_run(tmp_path_factory, plugin_path):
    """The tiny suite with a method that fails, run serially here: the reference store."""
    root = tmp_path_factory.mktemp("local")
    suite = load_suite(write_suite(root, BASELINES + ["broken"]))
    summary = run_suite(suite, results_dir=root / "results", data_dir=root / "data", progress=False)
    assert summary.ran == 8 and summary.failed == 2
    return suite, root


@pytest.fixture(scope="module")
def ray_cluster(plugin_path):
    """A real local Ray cluster of 2 CPUs; its workers import the plugin methods too."""
    ray = pytest.importorskip("ray")
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(plugin_path), str(REPO), old) if p)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()
    if old is None:
        os.environ.pop("PYTHONPATH", None)
    else:
        os.environ["PYTHONPATH"] = old


@pytest.mark.slow
def test_ray_and_local_give_identical_stores_and_failed_cells(local_run, ray_cluster, tmp_path):
    suite, root = local_run
    summary = run_suite(suite, results_dir=tmp_path / "ray", data_dir=root / "data", progress=False,
                        executor=RayExecutor())
    assert (summary.ran, summary.failed) == (8, 2)
    assert {f[0] for f in summary.failures} == {"broken"}
    assert all(f[3] == "RuntimeError: this method is broken on purpose" for f in summary.failures)
    _assert_same_store(root / "results", tmp_path / "ray")
    runs = ResultsStore(tmp_path / "ray").read("runs")
    assert runs[runs.method == "broken"].error.str.contains("broken on purpose").all()


@pytest.mark.slow
def test_a_killed_ray_run_resumes_with_only_the_missing_cells(local_run, ray_cluster, tmp_path):
    """The submitting process is killed once two cells are stored; the next run runs only the
    cells that are missing and the store equals the local one."""
    suite, root = local_run
    suite_path = write_suite(tmp_path, BASELINES)
    results = tmp_path / "res"
    address = ray_cluster.get_runtime_context().gcs_address
    script = textwrap.dedent(f"""
        from avatarbench.benchmarks.executors import RayExecutor
        from avatarbench.benchmarks.runner import run_suite
        from avatarbench.benchmarks.suite import load_suite
        run_suite(load_suite({str(suite_path)!r}), results_dir={str(results)!r}, data_dir={str(root / 'data')!r},
                  progress=False, executor=RayExecutor({address!r}))
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], env={**os.environ, "PYTHONWARNINGS": "ignore"},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    runs_dir = results / "runs"
    deadline = time.time() + 240
    while time.time() < deadline and len(list(runs_dir.glob("*.parquet"))) < 2 and proc.poll() is None:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    time.sleep(3)  # the driver is gone: Ray ends its tasks, none stores a cell afterwards
    done_before = len(list(runs_dir.glob("*.parquet")))
    assert 2 <= done_before < 6, "the run should have been killed part-way"
    assert not ResultsStore(results).damaged()
    summary = run_suite(load_suite(suite_path), results_dir=results, data_dir=root / "data", progress=False,
                        executor=RayExecutor())
    assert (summary.skipped, summary.ran, summary.failed) == (done_before, 6 - done_before, 0)
    _assert_same_store(root / "results", results, methods=BASELINES)
    assert not list(results.rglob("*.tmp"))


@pytest.mark.slow
def test_ctrl_c_cancels_the_submitted_ray_tasks_and_reraises(local_run, ray_cluster, tmp_path):
    from avatarbench.benchmarks.runner import expand_cells
    from avatarbench.datasets.registry import open_dataset

    suite, root = local_run
    dataset = open_dataset(suite.dataset, data_dir=root / "data", progress=False)
    cells = expand_cells(suite, dataset, BASELINES)
    args = (dataset.locator(), str(tmp_path / "res"), suite.name, suite.eval_splits, "cpu", suite.source, suite.text)
    results = RayExecutor().run(cells, args)
    first, status = next(results)  # one cell done (one at a time: each takes the 2 CPUs)
    assert status == "ok"
    with pytest.raises(KeyboardInterrupt):
        results.throw(KeyboardInterrupt)  # Ctrl-C while the submitting side holds a result
    time.sleep(3)
    store = ResultsStore(tmp_path / "res")
    assert len(store.checks()) < len(cells), "cancelled tasks went on storing cells"
    assert not store.damaged()


@pytest.mark.slow
def test_submitit_jobs_give_the_local_scores(local_run, tmp_path):
    """Cells as submitit jobs: on a real Slurm cluster where one answers `sinfo`, else submitit's
    local executor (the same pickled jobs, run as local processes)."""
    pytest.importorskip("submitit")
    suite, root = local_run
    cluster = "slurm" if SLURM_UP else "local"
    if cluster == "local" and os.environ.get("AVATARBENCH_SLURM") == "1":
        pytest.fail("AVATARBENCH_SLURM=1 (set by .ci/run) but no Slurm node answers sinfo: "
                    "did .ci/slurm/start.sh run?")
    methods = ["body-lbs"]  # the method whose scores depend on the torch thread count
    ex = SlurmExecutor(tmp_path / "jobs", SlurmOptions(time_min=10), cluster=cluster, poll_s=1.0)
    summary = run_suite(suite, results_dir=tmp_path / "res", data_dir=root / "data", progress=False,
                        methods=methods, executor=ex)
    assert (summary.ran, summary.failed) == (2, 0)
    _assert_same_store(root / "results", tmp_path / "res", methods=methods)
    assert list((tmp_path / "jobs").rglob("*_result.pkl"))  # they ran as submitit jobs


@pytest.mark.slow
@pytest.mark.skipif(not SLURM_UP and os.environ.get("AVATARBENCH_SLURM") != "1",
                    reason="needs a running Slurm cluster (bash .ci/slurm/start.sh, as root)")
def test_a_slurm_job_that_leaves_the_queue_without_a_result_is_a_failed_cell(local_run, tmp_path):
    """One array task cancelled by the scheduler's side (scancel, as a time limit or a lost
    node would end it) is stored as failed and the others as ok."""
    import threading

    suite, root = local_run
    ex = SlurmExecutor(tmp_path / "jobs", SlurmOptions(time_min=10, array_parallelism=1), poll_s=1.0)
    killed = []

    def cancel_the_last_task():
        deadline = time.time() + 120
        while time.time() < deadline and not killed:
            ids = subprocess.run(["squeue", "-h", "-r", "-n", "avatarbench", "-o", "%i"], capture_output=True,
                                 text=True).stdout.split()
            if len(ids) == 2:  # both tasks of this run's array are queued: cancel the pending one
                last = max(ids, key=lambda i: int(i.split("_")[1]))
                subprocess.run(["scancel", last], check=True)
                killed.append(last)
            time.sleep(0.2)

    watcher = threading.Thread(target=cancel_the_last_task)
    watcher.start()
    summary = run_suite(suite, results_dir=tmp_path / "res", data_dir=root / "data", progress=False,
                        methods=["gt-oracle"], executor=ex)
    watcher.join()
    assert killed
    assert (summary.ran, summary.failed) == (2, 1)
    assert "left the queue without a result" in summary.failures[0][3]
    runs = ResultsStore(tmp_path / "res").read("runs")
    assert sorted(runs.status) == ["failed", "ok"]


def test_an_unreachable_ray_address_is_a_clear_error():
    pytest.importorskip("ray")
    import socket

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(ExecutorError, match=f"cannot reach the Ray cluster at '127.0.0.1:{port}'"):
        RayExecutor(f"127.0.0.1:{port}")._connect()
    with pytest.raises(ExecutorError, match="expected host:port"):
        RayExecutor("nowhere")._connect()


@pytest.mark.slow
def test_cells_that_no_ray_node_can_hold_are_an_error_not_a_hang(local_run, ray_cluster, tmp_path):
    suite, root = local_run
    with pytest.raises(ExecutorError, match="ask for 64 CPUs each .* the largest Ray node has 2"):
        run_suite(suite, results_dir=tmp_path / "res", data_dir=root / "data", progress=False,
                  methods=["gt-oracle"], executor=RayExecutor(cpus_per_cell=64))
    assert not (tmp_path / "res" / "runs").exists()
