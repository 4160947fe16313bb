"""Shared fixtures of the perceptual-study tests: a small real results store and a study built
from it.

`study_store` runs a tiny suite (gt-oracle, body-lbs, nearest-frame on one test subject, four
test sequences, budgets all and one-per-sequence; about 20 s) once per session; `study_suite`
is that suite's YAML file. `built_study` is a study of that store (reference nearest-frame
against body-lbs, one catch trial of the ground truth against body-lbs, clips 96 px high),
built once per session and copied fresh into each test's own folder, so a test may write
answers into it without another test seeing them.
"""
import os
import shutil
import tempfile
from pathlib import Path

import pytest

from tests.benchmarks.conftest import write_suite

STUDY_METHODS = ["gt-oracle", "body-lbs", "nearest-frame"]
# the built study's settings, for tests that check what it holds
BUILT_REFERENCE = "nearest-frame"
BUILT_METHODS = ("body-lbs",)
BUILT_SIZE = 96


@pytest.fixture(scope="session")
def study_run(tmp_path_factory) -> Path:
    """The folder holding ``tiny.yaml``, ``results/`` and ``data/`` of the tiny suite's run."""
    from avatarbench.benchmarks.runner import run_suite
    from avatarbench.benchmarks.suite import load_suite

    root = tmp_path_factory.mktemp("study-store")
    suite = load_suite(write_suite(root, STUDY_METHODS))
    summary = run_suite(suite, results_dir=root / "results", data_dir=root / "data", progress=False)
    assert summary.failed == 0, summary.failures
    return root


@pytest.fixture(scope="session")
def study_suite(study_run) -> Path:
    """The tiny suite's YAML file (`study_store` holds its results)."""
    return study_run / "tiny.yaml"


@pytest.fixture(scope="session")
def study_store(study_run) -> Path:
    """A real results store of the tiny suite: gt-oracle, body-lbs and nearest-frame."""
    return study_run / "results"


@pytest.fixture(scope="session")
def _built_study_master(study_suite, study_store, tmp_path_factory):
    from avatarbench.study.build import build_study

    out = tmp_path_factory.mktemp("study-built") / "study"
    return build_study(study_suite, study_store, out, reference=BUILT_REFERENCE, methods=list(BUILT_METHODS),
                       size=BUILT_SIZE, progress=False)


@pytest.fixture
def built_study(_built_study_master, tmp_path):
    """A fresh copy of a built `Study` (reference nearest-frame vs body-lbs, with catch trials)
    in this test's own folder."""
    from avatarbench.study.folder import Study

    copy = tmp_path / "study"
    shutil.copytree(_built_study_master.root, copy)
    return Study(copy)


# Debian's chromium and its driver, for the tests that drive the study pages in a real browser
CHROMIUM, CHROMEDRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")
BROWSER_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]

# CI installs chromium and chromium-driver (.ci/run); elsewhere the browser test is skipped, never silently in CI.
needs_browser = pytest.mark.skipif(not (CHROMIUM.exists() and CHROMEDRIVER.exists()) and not os.environ.get("CI"),
                                   reason="Debian's chromium and chromium-driver are not installed "
                                          "(bash .ci/run installs them)")


@pytest.fixture
def browser():
    """A headless Chromium driven by Selenium, with its own profile, that plays video without a gesture."""
    assert CHROMIUM.exists() and CHROMEDRIVER.exists(), "chromium and chromium-driver are required in CI"
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    options = Options()
    options.binary_location = str(CHROMIUM)
    profile = tempfile.mkdtemp(prefix="chromium-profile-")
    for flag in [*BROWSER_FLAGS, f"--user-data-dir={profile}", "--autoplay-policy=no-user-gesture-required"]:
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
    driver.set_page_load_timeout(30)
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)
