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


# markup that would run script or add an element if a page passed it on unescaped
METHOD_MARKUP = "<img src=x onerror=\"document.body.dataset.injected='method'\">"
HOST_MARKUP = "<script>document.body.dataset.injected='host'</script>"
NOTE_MARKUP = "<svg onload=\"document.body.dataset.injected='note'\"></svg>"
SUITE_MARKUP = "<b onmouseover=x>tiny"


def _crafted_store(results, out):
    """A copy of the store at ``results`` whose method, host, suite name and suite description
    strings are markup (as a third-party plugin or a hand-edited store could make
    them); its runs name a suite file that is gone, so the page reads the suite they stored."""
    import yaml

    from avatarbench.leaderboard.store import ResultsStore

    shutil.copytree(results / "meshes", out / "meshes")  # the predictions the thumbnails show
    source, crafted = ResultsStore(results), ResultsStore(out)
    for check in source.checks():
        key = check.key
        run = source.read_cell("runs", key).iloc[0].to_dict()
        scores, timings = source.read_cell("scores", key), source.read_cell("timings", key)
        suite = yaml.safe_load(run["suite_text"])
        suite.update(name=SUITE_MARKUP, description=NOTE_MARKUP)
        for entry in suite["methods"]:
            if entry["name"] == "nearest-frame":
                entry["name"] = METHOD_MARKUP
        run["suite_text"] = yaml.safe_dump(suite)
        if run["method"] == "nearest-frame":
            run["method"] = METHOD_MARKUP
            scores = scores.assign(method=METHOD_MARKUP)
        run.update(hostname=HOST_MARKUP, suite=SUITE_MARKUP, suite_source=str(out / "gone.yaml"))
        crafted.write_cell(key, {k: v for k, v in run.items() if k not in ("cell", "n_score_rows", "n_timing_rows")},
                           scores.drop(columns="cell"), timings.drop(columns="cell"))
    return out


@needs_browser
def test_markup_from_the_store_is_shown_as_text_in_headless_chromium(site, tmp_path):
    from html.parser import HTMLParser

    page = build_site(_crafted_store(site.parent.parent / "results", tmp_path / "results"), tmp_path / "site")
    dom = _chromium("--virtual-time-budget=5000", "--dump-dom", page.as_uri())
    assert dom.returncode == 0, dom.stderr[-2000:]

    class Collect(HTMLParser):
        def __init__(self):
            super().__init__()
            self.tags, self.text, self.body = [], [], {}

        def handle_starttag(self, tag, attrs):
            self.tags.append((tag, dict(attrs)))
            if tag == "body":
                self.body = dict(attrs)

        def handle_data(self, data):
            self.text.append(data)

    parsed = Collect()
    parsed.feed(dom.stdout)
    text = "".join(parsed.text)
    assert "data-injected" not in parsed.body  # no injected handler or script ran
    assert [t for t, _ in parsed.tags].count("script") == 1  # the page's own
    assert not [a for t, a in parsed.tags if t in ("img", "svg") and (a.get("src") == "x" or "onload" in a)]
    # each string is on the page as the characters it holds: the method in the results table, the
    # notes, the thumbnails' captions and the provenance
    assert text.count(METHOD_MARKUP) >= 4 and HOST_MARKUP in text and NOTE_MARKUP in text
    assert f"Suite {SUITE_MARKUP}" in text
    images = [a["src"] for t, a in parsed.tags if t == "img"]
    assert len(images) == 5 and all(src.startswith("img/") and (page.parent / src).is_file() for src in images)
