"""Where a method's code comes from, for every runs row and the gate's baseline: the
distribution that provides its module, that distribution's version, and the git commit of the
code when it can be known.

The commit comes from the installer's record (PEP 610 ``direct_url.json``): ``pip install
git+URL`` stores the commit it installed, ``pip install [-e] DIR`` the folder, whose git
checkout is then asked. A module found on ``sys.path`` without a distribution (a checkout on
``PYTHONPATH``) is asked its checkout directly, when git tracks its file there, so a virtual
environment inside a repository never lends that repository's commit to an installed package.
"""
from __future__ import annotations

import functools
import json
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from urllib.parse import unquote, urlparse

__all__ = ["method_provenance", "PROVENANCE_FIELDS"]

# the runs row's columns this module fills
PROVENANCE_FIELDS = ("method_distribution", "method_distribution_version", "method_commit", "method_dirty")


def _git(folder: Path, *args: str) -> str | None:
    try:
        done = subprocess.run(["git", *args], cwd=folder, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def _checkout_state(folder: Path, tracked: Path | None = None) -> tuple[str | None, bool | None]:
    """The commit of the git checkout holding ``folder`` and whether it has uncommitted
    changes; (None, None) outside a checkout, or where git does not track ``tracked``."""
    if not folder.is_dir():
        return None, None
    if tracked is not None and _git(folder, "ls-files", "--error-unmatch", tracked.name) is None:
        return None, None
    commit = _git(folder, "rev-parse", "HEAD")
    if not commit:
        return None, None
    status = _git(folder, "status", "--porcelain")
    return commit, (status != "") if status is not None else None


def _distribution_of(module: str) -> metadata.Distribution | None:
    names = metadata.packages_distributions().get(module.split(".")[0], [])
    for name in dict.fromkeys(names):
        try:
            return metadata.distribution(name)
        except metadata.PackageNotFoundError:
            continue
    return None


def _recorded_commit(dist: metadata.Distribution, source: Path | None) -> tuple[str | None, bool | None]:
    """The commit an installer recorded for ``dist`` (a VCS install), or that of the local
    folder it was installed from; (None, None) for an install from an index, and for a local
    folder that does not hold ``source`` (the module actually imported: another checkout of
    the package put ahead of the install on ``PYTHONPATH`` runs its own code)."""
    try:
        text = dist.read_text("direct_url.json")
        direct = json.loads(text) if text else None
    except (OSError, ValueError):
        return None, None
    if not isinstance(direct, dict):
        return None, None
    vcs = direct.get("vcs_info")
    if isinstance(vcs, dict) and vcs.get("commit_id"):
        return str(vcs["commit_id"]), None
    url = urlparse(str(direct.get("url", "")))
    if "dir_info" in direct and url.scheme == "file":
        folder = Path(unquote(url.path)).resolve()
        if source is not None and folder not in source.parents:
            return None, None
        return _checkout_state(folder)
    return None, None


@functools.lru_cache(maxsize=None)
def _provenance(module: str) -> tuple:
    dist = _distribution_of(module)
    name = dist.metadata["Name"] if dist is not None else None
    version = dist.version if dist is not None else None
    file = getattr(sys.modules.get(module), "__file__", None)
    source = Path(file).resolve() if file else None
    commit, dirty = _recorded_commit(dist, source) if dist is not None else (None, None)
    if commit is None and source is not None:
        commit, dirty = _checkout_state(source.parent, source)
    return name, version, commit, dirty


def method_provenance(method_cls: type) -> dict:
    """``method_distribution`` (the distribution providing the class's module, None for a
    module outside any), ``method_distribution_version``, ``method_commit`` (the git commit of
    its code, None where unknown) and ``method_dirty`` (uncommitted changes in that checkout;
    None where unknown)."""
    return dict(zip(PROVENANCE_FIELDS, _provenance(method_cls.__module__)))
