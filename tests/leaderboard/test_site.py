"""The leaderboard page, checked in a real headless Chromium (Debian's chromium package)."""
import os
import re
import shutil
import subprocess
import tempfile

import pytest

from avatarbench.benchmarks.runner import run_suite
from avatarbench.benchmarks.suite import load_suite
from avatarbench.leaderboard.site import build_site
from tests.benchmarks.conftest import write_suite

pytestmark = pytest.mark.slow  # runs real pipelines end to end; `pytest -m "not slow"` skips it

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# CI installs chromium (.ci/run); elsewhere the browser test is skipped, never silently in CI.
needs_browser = pytest.mark.skipif(CHROMIUM is None and not os.environ.get("CI"),
                                   reason="Debian's chromium is not installed (bash .ci/run installs it)")


def _chromium(*args):
    assert CHROMIUM, "chromium is required in CI"
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={tempfile.mkdtemp()}"]
    return subprocess.run([CHROMIUM, *flags, *args], capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    root = tmp_path_factory.mktemp("site")
    suite = load_suite(write_suite(root, ["gt-oracle", "body-lbs", "nearest-frame"]))
    run_suite(suite, results_dir=root / "results", data_dir=root / "data", progress=False)
    return build_site(root / "results", root / "site")


def test_site_holds_tables_plot_thumbnails_and_provenance(site):
    page = site.read_text()
    assert page.count("dataframe results") == 1 and page.count("dataframe provenance") == 1
    assert page.count("dataframe reported") == 4 and "Reported in the paper: LVD" in page
    assert "<b>" in page and "nearest-frame" in page and "gt-oracle" in page
    imgs = re.findall(r"<img src='(img/[^']+)'", page)
    assert "img/plot-tiny.png" in imgs and "img/thumb-ground-truth.png" in imgs and len(imgs) == 5
    for src in imgs:
        assert (site.parent / src).stat().st_size > 1000


@needs_browser
def test_site_renders_in_headless_chromium(site, tmp_path):
    dom = _chromium("--virtual-time-budget=5000", "--dump-dom", site.as_uri())
    assert dom.returncode == 0, dom.stderr[-2000:]
    assert 'data-images-total="5"' in dom.stdout and 'data-images-loaded="5"' in dom.stdout  # every image decoded
    assert dom.stdout.count("<table") == 6  # suite table, provenance, four reported tables
    shot = tmp_path / "shot.png"
    r = _chromium("--window-size=1200,1600", f"--screenshot={shot}", site.as_uri())
    assert r.returncode == 0 and shot.exists()
    import numpy as np
    from PIL import Image

    pixels = np.asarray(Image.open(shot).convert("L"))
    assert pixels.shape == (1600, 1200)
    assert (pixels < 200).mean() > 0.02  # text, tables and images were drawn on the white page


def test_empty_store_gives_a_page_that_says_so(tmp_path):
    page = build_site(tmp_path / "none", tmp_path / "site").read_text()
    assert "No results yet" in page
