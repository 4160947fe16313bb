"""Where a method's code came from (`avatarbench.methods.provenance`), on real git checkouts and
real distribution metadata on disk."""
import importlib
import json
import subprocess

import pytest

from avatarbench.methods.provenance import method_provenance

MODULE = '''
from avatarbench.methods.body_lbs import BodyLBS
from avatarbench.methods.base import MethodSpec


class Shifted(BodyLBS):
    spec = MethodSpec(name="{name}", title="a method in a test package", fits_on="body")
'''


def _git(folder, *args) -> str:
    return subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@example.org", *args], cwd=folder,
                          capture_output=True, text=True, check=True).stdout.strip()


def _package(folder, module: str):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{module}.py").write_text(MODULE.format(name=module.replace("_", "-")))
    return folder


@pytest.fixture
def importable(monkeypatch):
    """Import a module from a folder put first on sys.path (and forget it afterwards)."""
    def load(folder, module):
        monkeypatch.syspath_prepend(str(folder))
        importlib.invalidate_caches()
        return importlib.import_module(module).Shifted

    yield load


def test_a_module_in_a_git_checkout_records_its_commit_and_whether_it_is_dirty(tmp_path, importable):
    repo = _package(tmp_path / "checkout", "prov_checkout")
    _git(repo, "init", "-q")
    _git(repo, "add", ".")
    _git(repo, "commit", "-q", "-m", "a method")
    cls = importable(repo, "prov_checkout")
    facts = method_provenance(cls)
    assert facts["method_commit"] == _git(repo, "rev-parse", "HEAD") and facts["method_dirty"] is False
    assert facts["method_distribution"] is None  # on PYTHONPATH, not installed


def test_an_untracked_module_inside_someone_elses_checkout_gets_no_commit(tmp_path, importable):
    repo = tmp_path / "project"
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / "README").write_text("a project with a virtual environment inside\n")
    _git(repo, "add", "README")
    _git(repo, "commit", "-q", "-m", "readme")
    site = _package(repo / ".venv" / "site-packages", "prov_untracked")  # as a venv's site-packages
    facts = method_provenance(importable(site, "prov_untracked"))
    assert facts["method_commit"] is None and facts["method_dirty"] is None


def test_an_installed_distribution_gives_its_name_version_and_the_commit_pip_recorded(tmp_path, importable):
    site = _package(tmp_path / "site", "prov_installed")
    info = site / "prov_installed-2.3.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: prov-installed\nVersion: 2.3\n")
    (info / "top_level.txt").write_text("prov_installed\n")
    commit = "0123456789abcdef0123456789abcdef01234567"
    (info / "direct_url.json").write_text(json.dumps({"url": "https://example.org/prov.git",
                                                      "vcs_info": {"vcs": "git", "commit_id": commit}}))
    facts = method_provenance(importable(site, "prov_installed"))
    assert facts == {"method_distribution": "prov-installed", "method_distribution_version": "2.3",
                     "method_commit": commit, "method_dirty": None}


def test_a_built_in_method_comes_from_avatarbench():
    from avatarbench import __version__
    from avatarbench.leaderboard.store import _git_state
    from avatarbench.methods.registry import get_method

    facts = method_provenance(get_method("body-lbs"))
    assert facts["method_distribution"] == "avatarbench" and facts["method_distribution_version"] == __version__
    assert facts["method_commit"] == _git_state()[0]  # the checkout's commit, as every runs row records it


def test_a_checkout_ahead_of_an_editable_install_on_the_path_records_its_own_commit(tmp_path, importable, monkeypatch):
    installed = _package(tmp_path / "installed", "prov_shadowed")  # where `pip install -e` pointed
    _git(installed, "init", "-q")
    _git(installed, "add", ".")
    _git(installed, "commit", "-q", "-m", "the installed copy")
    site = tmp_path / "site"
    info = site / "prov_shadowed-1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: prov-shadowed\nVersion: 1.0\n")
    (info / "top_level.txt").write_text("prov_shadowed\n")
    (info / "direct_url.json").write_text(json.dumps({"url": installed.as_uri(), "dir_info": {"editable": True}}))
    other = _package(tmp_path / "other", "prov_shadowed")  # another checkout, first on PYTHONPATH
    _git(other, "init", "-q")
    _git(other, "add", ".")
    _git(other, "commit", "-q", "-m", "the code that runs")
    monkeypatch.syspath_prepend(str(site))
    facts = method_provenance(importable(other, "prov_shadowed"))
    assert facts["method_commit"] == _git(other, "rev-parse", "HEAD") != _git(installed, "rev-parse", "HEAD")
    assert facts["method_distribution"] == "prov-shadowed"
