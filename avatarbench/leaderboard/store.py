"""The embedded results store: Parquet files under a results directory.

Each finished cell writes its own files, each atomically (temporary file, then rename):
``scores/<key>.parquet`` (one row per frame x metric), ``timings/<key>.parquet`` (one row per
stage) and last ``runs/<key>.parquet`` (identity, config, provenance, status, and how many
score and timing rows it wrote), which marks the cell as finished. Parallel writers therefore
never share a file, a killed run leaves no partial cell, and reading concatenates the parts.
Every file carries the store's schema version. Predicted meshes lie beside them, under
``meshes/<cell>/`` (`ResultsStore.prediction_path`), so metrics can be recomputed.

A cell counts as stored only when all three files are present, readable and agree with the
row counts its runs row records (`ResultsStore.check`). Reading skips a damaged cell with a
one-line warning naming the file and the remedy; `avatarbench run` re-runs it and `avatarbench
check` lists it.
"""
from __future__ import annotations

import io
import json
import os
import platform
import socket
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pandas as pd

from avatarbench.geometry import atomic_write_bytes, remove_stale_temporaries

__all__ = ["ResultsStore", "StoreError", "CellCheck", "SCHEMA_VERSION", "provenance", "prediction_name",
           "DAMAGED_REMEDY"]

SCHEMA_VERSION = "1"
TABLES = ("runs", "scores", "timings")
_META_KEY = b"avatarbench_schema"


DAMAGED_REMEDY = "`avatarbench run` re-runs the cell; `avatarbench check` lists every damaged cell"
_COUNT_COLUMNS = {"scores": "n_score_rows", "timings": "n_timing_rows"}


def prediction_name(action: str, index: int, view: int = -1) -> str:
    """The stem of a stored prediction's file (after its split or stage): action, frame and,
    for image queries, the view's yaw."""
    return f"{action}-{index:04d}" + (f"-yaw{view:03d}" if view >= 0 else "")


class StoreError(ValueError):
    """A results file that cannot be read; the message names it."""


@dataclass(frozen=True)
class CellCheck:
    """One stored cell: ``key``; its runs row (None if that file is unreadable); ``problem``,
    a sentence naming the damaged file, or None when the cell is complete."""

    key: str
    run: pd.DataFrame | None
    problem: str | None

    @property
    def status(self) -> str:
        """``ok`` or ``failed`` (the cell's own status), or ``damaged``."""
        if self.problem is not None or self.run is None:
            return "damaged"
        return "ok" if bool((self.run["status"] == "ok").all()) else "failed"


def _warn_stderr(message: str) -> None:
    import sys

    print(f"warning: {message}", file=sys.stderr)


def _git_state() -> tuple[str | None, bool | None]:
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True,
                                timeout=10).stdout.strip()
        if not commit:
            return None, None
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=here, capture_output=True, text=True,
                               timeout=10).stdout.strip() != ""
        return commit, dirty
    except (OSError, subprocess.SubprocessError):
        return None, None


def provenance() -> dict:
    """Where and with what a result was produced (lm-evaluation-harness style): the package
    and git state, the machine, ``versions`` (a JSON object) of
    `avatarbench.environment.SCORE_DEPENDENCIES`, the lock file's sha256 and torch's threads
    and determinism setting."""
    from avatarbench import __version__
    from avatarbench.environment import SCORE_DEPENDENCIES, cpu_model, lock_sha256, package_versions, torch_settings

    commit, dirty = _git_state()
    versions = package_versions(SCORE_DEPENDENCIES)
    return {
        "package_version": __version__, "git_commit": commit, "git_dirty": dirty,
        "python": platform.python_version(), "torch": versions["torch"], "versions": versions,
        "lock_sha256": lock_sha256(), **torch_settings(),
        "cpu": cpu_model(), "n_cpus": os.cpu_count(), "hostname": socket.gethostname(),
    }


class ResultsStore:
    """Read and write the runs, scores and timings of cells under ``root``."""

    def __init__(self, root: str | os.PathLike, *, warn: Callable[[str], None] = _warn_stderr):
        self.root = Path(root)
        self._warn = warn
        self._warned: set[str] = set()

    def prediction_path(self, cell: str, prefix: str, action: str, index: int, view: int = -1) -> Path:
        """Where a cell's predicted mesh of one frame is stored: ``meshes/<cell>/<prefix>-<name>.npz``
        with ``prefix`` the split (avatar methods) or the stage (registrations) and the name
        `prediction_name`."""
        return self.root / "meshes" / cell / f"{prefix}-{prediction_name(action, index, view)}.npz"

    def _path(self, table: str, key: str) -> Path:
        return self.root / table / f"{key}.parquet"

    def _write(self, table: str, key: str, frame: pd.DataFrame) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        t = pa.Table.from_pandas(frame, preserve_index=False)
        t = t.replace_schema_metadata({**(t.schema.metadata or {}), _META_KEY: SCHEMA_VERSION.encode(),
                                       b"avatarbench_table": table.encode()})
        buf = io.BytesIO()
        pq.write_table(t, buf)
        atomic_write_bytes(self._path(table, key), buf.getvalue())

    def write_cell(self, key: str, run: dict, scores: pd.DataFrame, timings: pd.DataFrame) -> None:
        """Store one cell: scores and timings first, the run row last (it marks completion and
        records how many rows the other two hold)."""
        self._write("scores", key, scores.assign(cell=key))
        self._write("timings", key, timings.assign(cell=key))
        row = {k: (json.dumps(v, sort_keys=True) if isinstance(v, (dict, list)) else v) for k, v in run.items()}
        row.update(n_score_rows=len(scores), n_timing_rows=len(timings))
        self._write("runs", key, pd.DataFrame([{**row, "cell": key}]))

    def remove_stale_temporaries(self, key: str) -> list[Path]:
        """Delete what a killed writer of cell ``key`` left half-written: temporary files of its
        parquet files and of its predicted meshes. Call it when the cell starts again; a cell
        runs in one worker at a time, so no live writer owns these files."""
        stale = remove_stale_temporaries(self.root / "meshes" / key)
        for table in _COUNT_COLUMNS.keys() | {"runs"}:
            stale += remove_stale_temporaries(self.root / table, f"{key}.parquet")
        return stale

    def check(self, key: str) -> CellCheck | None:
        """The state of one cell, or None if it has no runs row (never finished)."""
        path = self._path("runs", key)
        if not path.exists():
            return None
        try:
            run = self._read_file(path)
        except StoreError as exc:
            return CellCheck(key, None, str(exc))
        return CellCheck(key, run, self._problem(key, run))

    def _problem(self, key: str, run: pd.DataFrame) -> str | None:
        import pyarrow.parquet as pq

        for table, count_col in _COUNT_COLUMNS.items():
            path = self._path(table, key)
            if not path.exists():
                return f"{path}: missing (its runs row is stored)"
            try:
                n = pq.read_metadata(path).num_rows
            except Exception as exc:
                return f"{path}: not a readable Parquet file ({type(exc).__name__}: {exc})"
            # stores written before the counts existed have no count column: readability only
            expected = run[count_col].iloc[0] if count_col in run.columns else None
            if expected is not None and not pd.isna(expected) and int(expected) != n:
                return f"{path}: {n} rows, its runs row recorded {int(expected)}"
        return None

    def checks(self) -> list[CellCheck]:
        """Every cell with a runs file, in key order."""
        return [self.check(p.stem) for p in sorted((self.root / "runs").glob("*.parquet"))]

    def damaged(self) -> list[CellCheck]:
        """The cells whose files are missing, unreadable or inconsistent."""
        return [c for c in self.checks() if c.status == "damaged"]

    def finished(self, key: str) -> bool:
        """Whether the cell ran to the end with status ok and all its files are intact."""
        state = self.check(key)
        return state is not None and state.status == "ok"

    def _read_file(self, path: Path) -> pd.DataFrame:
        import pyarrow.parquet as pq

        try:
            t = pq.read_table(path)
        except Exception as exc:
            raise StoreError(f"{path}: not a readable Parquet file ({type(exc).__name__}: {exc})") from exc
        meta = t.schema.metadata or {}
        version = meta.get(_META_KEY)
        if version is None:
            raise StoreError(f"{path}: not an avatarbench results file (no schema version)")
        if version.decode() != SCHEMA_VERSION:
            raise StoreError(f"{path}: results schema version {version.decode()}, this avatarbench reads "
                             f"{SCHEMA_VERSION}; re-run or rescore with a matching version")
        return t.to_pandas()

    def read_cell(self, table: str, key: str) -> pd.DataFrame:
        """One cell's rows of ``table`` (a `StoreError` names a file that cannot be read)."""
        if table not in TABLES:
            raise StoreError(f"unknown results table {table!r}; tables: {', '.join(TABLES)}")
        return self._read_file(self._path(table, key))

    def _skip(self, problem: str) -> None:
        if problem not in self._warned:
            self._warned.add(problem)
            self._warn(f"skipping a damaged cell: {problem}; {DAMAGED_REMEDY}")

    def read(self, table: str) -> pd.DataFrame:
        """All rows of ``runs``, ``scores`` or ``timings`` of the complete cells (empty frame
        if none). A damaged cell is left out with one warning (the store's ``warn``); files of
        a cell that never finished (no runs row) are ignored."""
        if table not in TABLES:
            raise StoreError(f"unknown results table {table!r}; tables: {', '.join(TABLES)}")
        parts = []
        for state in self.checks():
            if state.problem is not None:
                self._skip(state.problem)
                continue
            if table == "runs":
                parts.append(state.run)
                continue
            try:
                parts.append(self._read_file(self._path(table, state.key)))
            except StoreError as exc:  # the footer read but the data did not
                self._skip(str(exc))
        parts = [p for p in parts if len(p)]
        if not parts:
            return pd.DataFrame()
        return pd.concat(parts, ignore_index=True)
