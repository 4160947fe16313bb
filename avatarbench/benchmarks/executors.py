"""Where the cells of a run execute: local processes, a Ray cluster, or a Slurm cluster.

An executor takes cells and the arguments `avatarbench.benchmarks.runner.run_cell` needs after
the cell, runs ``run_cell(cell, *args)`` for each, and yields ``(cell, status)`` as cells
finish, in the order they finish. Every worker writes its own cell into the shared results
store (each file atomically, the runs file last), so the submitting side only counts, shows
progress and reads back what failed. On ``KeyboardInterrupt`` an executor cancels the work it
submitted and re-raises; cells already stored stay complete.

- `LocalExecutor`: this process (``jobs=1``) or a pool of spawned worker processes.
- `RayExecutor`: one Ray task per cell on a running cluster (``address``) or a local one,
  asking for the CPUs and GPUs of `cell_resources`.
- `SlurmExecutor`: job arrays through submitit, one array task per cell; ``cluster="local"``
  runs the same jobs as local processes (submitit's local executor), ``dry_run`` only prints
  the sbatch script.

Ray and submitit are optional (``pip install 'avatarbench[ray]'`` / ``'avatarbench[slurm]'``)
and imported only when their executor is used.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, Sequence

if TYPE_CHECKING:
    from avatarbench.benchmarks.runner import Cell

__all__ = ["Executor", "LocalExecutor", "RayExecutor", "SlurmExecutor", "SlurmOptions", "Resources",
           "ExecutorError", "EXECUTORS", "cell_resources", "default_cpus", "run_cell_with_threads", "make_executor",
           "load_slurm_profile", "slurm_options", "parse_time_min", "parse_mem_gb"]

EXECUTORS = ("local", "ray", "slurm")

OnStart = Callable[["Cell"], None]


class ExecutorError(RuntimeError):
    """An executor that cannot run: an optional dependency missing, a cluster out of reach, bad
    options. The message says what to do."""


@dataclass(frozen=True)
class Resources:
    """What one cell asks its scheduler for: CPU cores and GPUs (a fraction shares one)."""

    cpus: int = 1
    gpus: float = 0.0


def default_cpus() -> int:
    """The torch thread count of a local run on this machine (torch's default: its cores)."""
    import torch

    return int(torch.get_num_threads())


def cell_resources(method: str, device: str = "cpu", cpus: int | None = None) -> Resources:
    """The resources a cell of ``method`` asks for when run with ``device``.

    ``cpus`` (default `default_cpus`, what a local run uses) is also the cell's torch thread
    count: float reductions split across threads differ in the last bits, so cells give the
    same scores to the digit as a local run only with the same thread count (and CPU kind).
    On ``cuda`` a cell takes one GPU, since the harness hands the device to every method; a
    method's spec may declare ``gpus`` (a fraction shares one)."""
    from avatarbench.methods.registry import get_method

    spec = get_method(method).spec
    on_gpu = str(device).startswith("cuda")
    declared = getattr(spec, "gpus", None)
    gpus = (float(declared) if declared is not None else 1.0) if on_gpu else 0.0
    return Resources(cpus=int(cpus or default_cpus()), gpus=gpus)


def run_cell_with_threads(threads: int, cell: "Cell", *args: Any) -> str:
    """`avatarbench.benchmarks.runner.run_cell` with torch limited to ``threads`` threads: what
    a Ray task or Slurm job runs, so its scores match a local run with as many threads."""
    import torch

    from avatarbench.benchmarks.runner import run_cell

    torch.set_num_threads(int(threads))
    return run_cell(cell, *args)


def _require(module: str, extra: str):
    """Import an optional dependency or say which pip extra installs it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ExecutorError(f"the {extra} executor needs the {module!r} package: "
                            f"pip install 'avatarbench[{extra}]' ({exc})") from None


class Executor:
    """Runs cells; subclasses implement `run`.

    ``prepare_first``: whether `avatarbench.benchmarks.runner.run_suite` runs one cell per method
    that trains across subjects (``prepare``) before the others, so parallel workers load its
    checkpoint instead of all training at once. `run_prepare_wave` runs those cells."""

    name = "executor"
    prepare_first = True

    def run(self, cells: Sequence["Cell"], args: tuple, on_start: OnStart | None = None
            ) -> Iterator[tuple["Cell", str]]:
        """Run ``run_cell(cell, *args)`` for every cell; yield ``(cell, status)`` as each finishes.
        ``on_start`` is called with a cell when it is handed to a worker, where that is known."""
        raise NotImplementedError

    def run_prepare_wave(self, cells: Sequence["Cell"], args: tuple, on_start: OnStart | None = None
                         ) -> Iterator[tuple["Cell", str]]:
        """Run the cells that train and checkpoint; by default like any other cells."""
        return self.run(cells, args, on_start)

    def close(self) -> None:
        """Release what the executor started (a local Ray cluster); a no-op by default."""


def _run_serially(cells: Sequence["Cell"], args: tuple, on_start: OnStart | None) -> Iterator[tuple["Cell", str]]:
    from avatarbench.benchmarks.runner import run_cell

    for cell in cells:
        if on_start:
            on_start(cell)
        yield cell, run_cell(cell, *args)


class LocalExecutor(Executor):
    """This machine: in this process with ``jobs=1``, else a pool of ``jobs`` spawned worker
    processes. The cells that train across subjects run first, in this process."""

    name = "local"

    def __init__(self, jobs: int = 1):
        self.jobs = int(jobs)
        self.prepare_first = self.jobs > 1  # one process trains each method once anyway

    def run_prepare_wave(self, cells, args, on_start=None):
        return _run_serially(cells, args, on_start)

    def run(self, cells, args, on_start=None):
        if self.jobs <= 1:
            yield from _run_serially(cells, args, on_start)
            return
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        from avatarbench.benchmarks.runner import run_cell

        pool = ProcessPoolExecutor(max_workers=self.jobs, mp_context=mp.get_context("spawn"))
        try:
            futures = {pool.submit(run_cell, cell, *args): cell for cell in cells}
            for fut in as_completed(futures):
                if on_start:
                    on_start(futures[fut])
                yield futures[fut], fut.result()
        except BaseException:  # Ctrl-C, or the consumer stopped: drop the cells not started
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)


class RayExecutor(Executor):
    """One Ray task per cell, asking for `cell_resources` of its method and ``device``.

    ``address``: a running cluster (``auto``, ``host:port`` or ``ray://host:10001``); None
    starts a local cluster of ``num_cpus`` CPUs (default: all) for this run, or uses the one
    this process already initialised. ``cpus_per_cell``: CPUs (and torch threads) per cell,
    default `default_cpus`. Workers must import the same avatarbench (and any
    plugin methods) and reach the results directory at the same path."""

    name = "ray"

    def __init__(self, address: str | None = None, *, num_cpus: int | None = None, device: str = "cpu",
                 cpus_per_cell: int | None = None, max_retries: int = 0):
        self.address, self.num_cpus, self.device = address, num_cpus, device
        self.cpus_per_cell, self.max_retries = cpus_per_cell, max_retries
        self._started = False

    def _connect(self):
        ray = _require("ray", "ray")
        if self.address:
            _probe(self.address)
        if ray.is_initialized():
            return ray
        try:
            if self.address:
                ray.init(address=self.address, include_dashboard=False, log_to_driver=False)
            else:
                ray.init(num_cpus=self.num_cpus, include_dashboard=False, log_to_driver=False)
                self._started = True
        except (ConnectionError, RuntimeError, ValueError) as exc:
            where = f"the Ray cluster at {self.address!r}" if self.address else "a local Ray cluster"
            raise ExecutorError(f"cannot reach {where}: {type(exc).__name__}: {exc}; start one with "
                                "`ray start --head` or pass --ray-address host:port") from None
        return ray

    def run(self, cells, args, on_start=None):
        ray = self._connect()
        task = ray.remote(run_cell_with_threads)
        needs = {cell: cell_resources(cell.method, self.device, self.cpus_per_cell) for cell in cells}
        largest = max((node["Resources"].get("CPU", 0) for node in ray.nodes() if node.get("Alive")), default=0)
        if needs and max(n.cpus for n in needs.values()) > largest:
            # Ray would queue such tasks for ever
            raise ExecutorError(f"cells ask for {max(n.cpus for n in needs.values())} CPUs each (torch threads of "
                                f"a local run here) but the largest Ray node has {largest:g}; ask for fewer with "
                                "RayExecutor(cpus_per_cell=N)")
        pending: dict[Any, "Cell"] = {}
        try:
            for cell in cells:
                need = needs[cell]
                ref = task.options(num_cpus=need.cpus, num_gpus=need.gpus, max_retries=self.max_retries,
                                   name=f"avatarbench {cell.label()}").remote(need.cpus, cell, *args)
                pending[ref] = cell
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
                for ref in done:
                    cell = pending.pop(ref)
                    if on_start:
                        on_start(cell)
                    yield cell, self._status(ray, ref, cell, args)
        except BaseException:
            for ref in pending:  # Ctrl-C: cancel what has not finished; stored cells stay
                ray.cancel(ref, force=True)
            raise

    @staticmethod
    def _status(ray, ref, cell: "Cell", args: tuple) -> str:
        try:
            return ray.get(ref)
        except Exception as exc:  # the worker died (memory, a node lost): run_cell never returned
            return _record_lost(cell, args, f"the Ray task of this cell ended without a result: "
                                            f"{type(exc).__name__}: {_first_line(exc)}")

    def close(self) -> None:
        if self._started:
            import ray

            ray.shutdown()
            self._started = False


def _probe(address: str, timeout_s: float = 10.0) -> None:
    """Fail fast on a Ray address nothing listens on (``ray.init`` waits for minutes there)."""
    import socket

    if address in ("auto", "local"):
        return  # ray finds the running cluster itself, and says so quickly when there is none
    hostport = address.split("://", 1)[-1]
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise ExecutorError(f"Ray address {address!r}: expected host:port, ray://host:port or auto")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except OSError as exc:
        raise ExecutorError(f"cannot reach the Ray cluster at {address!r}: nothing answers on {host}:{port} "
                            f"({exc}); start one with `ray start --head` or check --ray-address") from None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _record_lost(cell: "Cell", args: tuple, error: str) -> str:
    """Store a cell whose worker died before it stored itself as failed, so it is listed, and
    re-run by the next run, like any failed cell."""
    from avatarbench.benchmarks.runner import store_failed_cell

    store_failed_cell(cell, *args, error=error)
    return "failed"


@dataclass
class SlurmOptions:
    """sbatch parameters of the cells' job arrays (submitit's names).

    ``time_min`` per cell; ``gpus_per_node`` None derives each method's GPUs from the device
    (`cell_resources`); ``cpus_per_task`` (also the cell's torch threads) None takes
    `default_cpus`; ``array_parallelism`` caps how many
    array tasks run at once; ``setup`` lines run before the cell (``module load``, ``source
    venv/bin/activate``); ``additional`` any other sbatch option (``{"account": "abc"}``)."""

    partition: str | None = None
    time_min: int = 60
    gpus_per_node: int | None = None
    cpus_per_task: int | None = None
    mem_gb: float | None = None
    array_parallelism: int = 256
    setup: list[str] = field(default_factory=list)
    additional: dict[str, Any] = field(default_factory=dict)

    def merged(self, **overrides: Any) -> "SlurmOptions":
        """These options with the given ones (those not None) on top: CLI flags over a profile."""
        values = {**self.__dict__, **{k: v for k, v in overrides.items() if v is not None}}
        return SlurmOptions(**values)


_PROFILE_KEYS = {"partition": "partition", "time": "time_min", "time_min": "time_min", "timeout_min": "time_min",
                 "gpus": "gpus_per_node", "gpus_per_node": "gpus_per_node", "cpus": "cpus_per_task",
                 "cpus_per_task": "cpus_per_task", "mem_gb": "mem_gb", "mem": "mem_gb",
                 "array_parallelism": "array_parallelism", "setup": "setup", "additional": "additional",
                 "sbatch": "additional"}


def parse_time_min(value: Any) -> int:
    """Minutes from ``90``, ``"90"``, ``"1:30:00"`` (h:m:s), ``"30:00"`` (m:s) or ``"2-00:00:00"``."""
    if isinstance(value, (int, float)):
        return int(value)
    text = str(value).strip()
    days = 0
    if "-" in text:
        d, text = text.split("-", 1)
        days = int(d)
    parts = [int(p) for p in text.split(":")]
    if len(parts) == 1:
        minutes = parts[0]
    elif len(parts) == 2:
        minutes = parts[0] + (parts[1] > 0)  # m:s, rounded up
    elif len(parts) == 3:
        minutes = parts[0] * 60 + parts[1] + (parts[2] > 0)
    else:
        raise ValueError(f"time {value!r}: expected minutes, m:s, h:m:s or d-h:m:s")
    return days * 24 * 60 + minutes


def parse_mem_gb(value: Any) -> float:
    """GiB from ``16``, ``"16G"``, ``"16GB"`` or ``"512M"``."""
    if isinstance(value, (int, float)):
        return float(value)
    text = str(value).strip().upper().removesuffix("B")
    scale = {"K": 1 / 1024 ** 2, "M": 1 / 1024, "G": 1.0, "T": 1024.0}
    if text and text[-1] in scale:
        return float(text[:-1]) * scale[text[-1]]
    return float(text)


def load_slurm_profile(path: str | Path) -> SlurmOptions:
    """`SlurmOptions` from a YAML profile: ``partition``, ``time`` (minutes or h:m:s),
    ``gpus_per_node``, ``cpus_per_task``, ``mem_gb``, ``array_parallelism``, ``setup`` (a list
    of shell lines) and ``sbatch`` (a mapping of any other sbatch options)."""
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ExecutorError(f"{path}: cannot read the Slurm profile ({exc})") from None
    if not isinstance(data, dict):
        raise ExecutorError(f"{path}: a Slurm profile is a mapping of options, got {type(data).__name__}")
    unknown = sorted(set(data) - set(_PROFILE_KEYS))
    if unknown:
        raise ExecutorError(f"{path}: unknown Slurm profile key(s) {unknown}; "
                            f"known: {', '.join(sorted(_PROFILE_KEYS))}")
    values: dict[str, Any] = {}
    try:
        for key, value in data.items():
            name = _PROFILE_KEYS[key]
            if name == "time_min":
                value = parse_time_min(value)
            elif name == "mem_gb":
                value = parse_mem_gb(value)
            elif name in ("gpus_per_node", "cpus_per_task", "array_parallelism"):
                value = int(value)
            elif name == "setup":
                value = [value] if isinstance(value, str) else [str(v) for v in value]
            elif name == "additional" and not isinstance(value, dict):
                raise ValueError(f"{key} is a mapping of sbatch options, got {value!r}")
            values[name] = value
    except (TypeError, ValueError) as exc:
        raise ExecutorError(f"{path}: {exc}") from None
    return SlurmOptions(**values)


class SlurmExecutor(Executor):
    """Cells as Slurm job arrays through submitit: one array per distinct resource request,
    one array task per cell, logs and pickles under ``folder`` (on the shared filesystem).

    ``cluster``: ``"slurm"``, or ``"local"`` for submitit's local executor (the same jobs as
    local processes, at most ``local_parallelism`` at a time; for tests and laptops).
    ``dry_run``: `run` prints the sbatch script of each array to ``out`` and submits nothing."""

    name = "slurm"

    def __init__(self, folder: str | Path, options: SlurmOptions | None = None, *, device: str = "cpu",
                 cluster: str = "slurm", dry_run: bool = False, poll_s: float = 2.0, local_parallelism: int = 2,
                 out=None):
        if cluster not in ("slurm", "local"):
            raise ExecutorError(f"unknown submitit cluster {cluster!r}; use 'slurm' or 'local'")
        self.folder, self.options, self.device = Path(folder), options or SlurmOptions(), device
        self.cluster, self.dry_run, self.poll_s = cluster, dry_run, poll_s
        self.local_parallelism, self.out = local_parallelism, out

    def _parameters(self, need: Resources, n: int) -> dict[str, Any]:
        """submitit's parameters for an array of ``n`` cells that each need ``need``."""
        o = self.options
        gpus = o.gpus_per_node if o.gpus_per_node is not None else int(-(-need.gpus // 1))
        params: dict[str, Any] = {"timeout_min": o.time_min, "cpus_per_task": need.cpus,
                                  "nodes": 1, "tasks_per_node": 1, "name": "avatarbench"}
        if gpus:
            params["gpus_per_node"] = gpus
        if o.mem_gb is not None:
            params["mem_gb"] = o.mem_gb
        if self.cluster == "slurm":
            if o.partition:
                params["slurm_partition"] = o.partition
            params["slurm_array_parallelism"] = min(o.array_parallelism, max(n, 1))
            if o.setup:
                params["slurm_setup"] = list(o.setup)
            if o.additional:
                params["slurm_additional_parameters"] = dict(o.additional)
        return params

    def sbatch_script(self, n_cells: int, need: Resources | None = None) -> str:
        """The sbatch script submitit writes for an array of ``n_cells`` cells needing ``need``
        (rendered by submitit's own sbatch writer, without submitting)."""
        _require("submitit", "slurm")
        from submitit.slurm import slurm as submitit_slurm

        o = self.options
        need = need or Resources(cpus=o.cpus_per_task or default_cpus())
        gpus = o.gpus_per_node if o.gpus_per_node is not None else int(-(-need.gpus // 1))
        params: dict[str, Any] = {"job_name": "avatarbench", "time": o.time_min,
                                  "cpus_per_task": need.cpus, "nodes": 1, "ntasks_per_node": 1,
                                  "array_parallelism": min(o.array_parallelism, max(n_cells, 1))}
        if gpus:
            params["gpus_per_node"] = gpus
        if o.partition:
            params["partition"] = o.partition
        if o.mem_gb is not None:
            params["mem"] = submitit_slurm._convert_mem(o.mem_gb)
        if o.setup:
            params["setup"] = list(o.setup)
        if o.additional:
            params["additional_parameters"] = dict(o.additional)
        command = " ".join([sys.executable, "-u -m submitit.core._submit", str(self.folder)])
        # folder as submitit uses it for arrays: %A (array job) and %a (task) fill the log names
        return submitit_slurm._make_sbatch_string(command=command, folder=self.folder / "%j", map_count=n_cells,
                                                  **params)

    def _executor(self):
        submitit = _require("submitit", "slurm")
        if self.cluster == "local":
            return submitit.AutoExecutor(folder=self.folder / "%j", cluster="local")
        try:
            return submitit.AutoExecutor(folder=self.folder / "%j", cluster="slurm")
        except RuntimeError as exc:  # no sbatch / srun on this machine
            raise ExecutorError(f"cannot submit to Slurm from this machine: {exc}; run on a login node, or use "
                                "--dry-run to print the sbatch script") from None

    def _groups(self, cells: Sequence["Cell"]) -> dict[Resources, list["Cell"]]:
        groups: dict[Resources, list["Cell"]] = {}
        for cell in cells:
            need = cell_resources(cell.method, self.device, self.options.cpus_per_task)
            groups.setdefault(need, []).append(cell)
        return groups

    def run(self, cells, args, on_start=None):
        if not cells:
            return
        groups = self._groups(cells)
        if self.dry_run:
            out = self.out or sys.stdout
            for need, group in groups.items():
                print(f"# {len(group)} cells ({need.cpus} CPU, {need.gpus:g} GPU each): sbatch script", file=out)
                print(self.sbatch_script(len(group), need), file=out)
            return
        executor = self._executor()
        jobs: dict[Any, "Cell"] = {}
        absent: dict[str, int] = {}  # job id -> polls it was missing from squeue without a result
        waiting = [(need, cell) for need, group in groups.items() for cell in group]
        try:
            if self.cluster == "slurm":
                for need, group in groups.items():
                    executor.update_parameters(**self._parameters(need, len(group)))
                    with executor.batch():  # one job array per group
                        submitted = [(executor.submit(run_cell_with_threads, need.cpus, cell, *args), cell)
                                     for cell in group]
                    jobs.update(submitted)
                waiting = []
            while jobs or waiting:
                # submitit's local executor starts every job at once: keep a window of them
                while waiting and len(jobs) < self.local_parallelism:
                    need, cell = waiting.pop(0)
                    executor.update_parameters(**self._parameters(need, 1))
                    jobs[executor.submit(run_cell_with_threads, need.cpus, cell, *args)] = cell
                finished = [job for job in jobs if job.done()]
                lost = self._lost(jobs, finished, absent) if self.cluster == "slurm" else []
                if not finished and not lost:
                    time.sleep(self.poll_s)
                    continue
                for job in finished:
                    cell = jobs.pop(job)
                    if on_start:
                        on_start(cell)
                    yield cell, self._status(job, cell, args)
                for job in lost:
                    cell = jobs.pop(job)
                    yield cell, _record_lost(cell, args, f"the Slurm job {job.job_id} of this cell left the queue "
                                                         f"without a result (time limit, memory, node failure?); "
                                                         f"its log: {job.paths.stderr}")
        except BaseException:
            for job in jobs:  # Ctrl-C: scancel (or kill) what has not finished
                try:
                    job.cancel(check=False)
                except Exception:  # a job that just ended
                    pass
            raise

    def _lost(self, jobs: dict, finished: list, absent: dict[str, int]) -> list:
        """Jobs gone from ``squeue`` on two polls in a row without writing a result: submitit
        learns of those through ``sacct`` only, which a cluster without accounting lacks."""
        import subprocess

        waiting = [job for job in jobs if job not in finished]
        if not waiting:
            return []
        try:
            listed = subprocess.run(["squeue", "-h", "-r", "-o", "%i"], capture_output=True, text=True,
                                    timeout=60, check=True).stdout.split()
        except (OSError, subprocess.SubprocessError):
            return []  # cannot tell: keep waiting for submitit
        queued = set(listed)
        lost = []
        for job in waiting:
            if str(job.job_id) in queued or job.paths.result_pickle.exists():
                absent.pop(str(job.job_id), None)
                continue
            absent[str(job.job_id)] = absent.get(str(job.job_id), 0) + 1
            if absent[str(job.job_id)] >= 2:
                lost.append(job)
        return lost

    @staticmethod
    def _status(job, cell: "Cell", args: tuple) -> str:
        try:
            return job.result()
        except Exception as exc:  # timeout, node failure, out of memory: run_cell never returned
            return _record_lost(cell, args, f"the Slurm job {job.job_id} of this cell ended without a result: "
                                            f"{type(exc).__name__}: {_first_line(exc)}; its log: {job.paths.stderr}")


def slurm_options(profile: str | Path | None = None, *, partition: str | None = None, time: Any = None,
                  gpus: int | None = None, cpus: int | None = None, mem: Any = None) -> SlurmOptions:
    """`SlurmOptions` as ``avatarbench run`` builds them: the YAML ``profile`` (if any), then the
    flags given on top (``time`` in minutes or h:m:s, ``mem`` in GiB or ``16G``)."""
    base = load_slurm_profile(profile) if profile else SlurmOptions()
    try:
        return base.merged(partition=partition, time_min=None if time is None else parse_time_min(time),
                           gpus_per_node=gpus, cpus_per_task=cpus, mem_gb=None if mem is None else parse_mem_gb(mem))
    except ValueError as exc:
        raise ExecutorError(f"Slurm options: {exc}") from None


def make_executor(name: str = "local", *, jobs: int = 1, device: str = "cpu", results_dir: str | Path = ".",
                  ray_address: str | None = None, slurm: SlurmOptions | None = None, slurm_cluster: str = "slurm",
                  dry_run: bool = False, cpus_per_cell: int | None = None) -> Executor:
    """The executor called ``name`` (one of `EXECUTORS`), as ``avatarbench run --executor``
    builds it. Slurm keeps its job files (pickled cells, logs) under ``<results_dir>/submitit``,
    which the nodes must reach at the same path, like the results."""
    if name == "local":
        if dry_run:
            raise ExecutorError("--dry-run prints the sbatch script of --executor slurm")
        return LocalExecutor(jobs)
    if name == "ray":
        if dry_run:
            raise ExecutorError("--dry-run prints the sbatch script of --executor slurm")
        return RayExecutor(ray_address, device=device, cpus_per_cell=cpus_per_cell)
    if name == "slurm":
        return SlurmExecutor(Path(results_dir) / "submitit", slurm, device=device, cluster=slurm_cluster,
                             dry_run=dry_run)
    raise ExecutorError(f"unknown executor {name!r}; executors: {', '.join(EXECUTORS)}")
