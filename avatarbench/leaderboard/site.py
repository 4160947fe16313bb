"""A static HTML leaderboard from the results store: each suite's tables, a plot of its main
metric per method with 95% intervals, thumbnails of predicted vs ground-truth meshes, and the
provenance of the runs. One folder, no server: open ``index.html``."""
from __future__ import annotations

import hashlib
import html
import io
import re
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from avatarbench.geometry import atomic_write_bytes
from avatarbench.leaderboard.report import SuiteResolver

__all__ = ["build_site"]

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }
table.results, table.provenance { border-collapse: collapse; margin: 1em 0; font-size: 0.9em; }
table.results td, table.results th, table.provenance td, table.provenance th {
  border-bottom: 1px solid #ddd; padding: 4px 8px; text-align: right; }
caption { font-weight: bold; text-align: left; padding: 4px 0; }
.thumbs { display: flex; flex-wrap: wrap; gap: 12px; }
.thumbs figure { margin: 0; text-align: center; font-size: 0.8em; }
.note { color: #666; font-size: 0.85em; }
"""

# Records, once the page has loaded, how many images decoded, for headless checks.
_SCRIPT = """
window.addEventListener('load', () => {
  const imgs = Array.from(document.images);
  document.body.dataset.imagesLoaded = imgs.filter(i => i.complete && i.naturalWidth > 0).length;
  document.body.dataset.imagesTotal = imgs.length;
});
"""


def _png(array: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return buf.getvalue()


def _thumbnails(runs: pd.DataFrame, scores: pd.DataFrame, store, img_dir: Path) -> list[tuple[str, str]]:
    """(caption, file) pairs: one predicted frame per method next to its ground truth."""
    from avatarbench.datasets.render import Camera, normal_image
    from avatarbench.datasets.dataset import FrameRef
    from avatarbench.datasets.errors import DatasetError
    from avatarbench.datasets.registry import dataset_of_run
    from avatarbench.geometry import Mesh

    out: list[tuple[str, str]] = []
    ok = runs[runs["status"] == "ok"]
    gt_done = False
    for method, group in ok.groupby("method", sort=False):
        run = group.iloc[0]
        rows = scores[(scores["cell"] == run["cell"]) & scores["mesh_sha256"].notna()]
        if rows.empty:
            continue
        first = rows.iloc[-1]  # a registration's last stage; an avatar's only mesh
        stage = first["stage"] if isinstance(first.get("stage"), str) and first.get("stage") else ""
        prefix = stage or first["split"]
        mesh_file = _mesh_path(store, run["cell"], prefix, first)
        if not mesh_file.exists():
            continue
        with np.load(mesh_file) as z:
            pred = Mesh(z["vertices"], z["faces"])
        try:  # the ground truth, from the data the run was scored on, if they are still there
            dataset = dataset_of_run(run)
            frame = dataset.load(FrameRef(run["subject"], run["cloth_type"], first["action"], int(first["frame"])))
        except DatasetError:
            continue
        gt = frame.body if stage else frame.clothed  # registration fits the body inside the clothes
        height = float(np.ptp(gt.vertices[:, 1])) + 0.2
        cam = Camera(width=140, height=210, focal=210 * 3.0 / height, yaw_deg=25.0,
                     target=tuple(gt.bounds().mean(axis=0)))
        name = image_name("thumb", method)
        atomic_write_bytes(img_dir / name, _png(normal_image(pred, cam)))
        label = f"{first['split']} {first['action']} #{int(first['frame'])}"
        view = _view_of(first)
        if view >= 0:  # an image method: show its input too
            from avatarbench.datasets.views import render_view, view_camera

            label += f", view {view} deg"
            image = render_view(frame.clothed, view_camera(frame.clothed, view, size=128)).image
            rgb = np.where(image[..., 3:] > 0, (0.5 * (image[..., :3] * [1, -1, -1] + 1)) * 255, 255)
            input_name = image_name("thumb", method, "input")
            atomic_write_bytes(img_dir / input_name, _png(rgb.astype(np.uint8)))
            out.append((f"{method} input: normal map, {label}", input_name))
        out.append((f"{method}{' ' + stage if stage else ''}: {label}", name))
        if stage:
            out.append(_uncertainty_thumbnail(method, run, rows, store, img_dir, cam))
            gt_name = image_name("thumb-ground-truth-body", method)
            atomic_write_bytes(img_dir / gt_name, _png(normal_image(gt, cam)))
            out.append((f"ground-truth body: {label}", gt_name))
        elif not gt_done:
            atomic_write_bytes(img_dir / "thumb-ground-truth.png", _png(normal_image(gt, cam)))
            out.insert(0, (f"ground truth: {label}", "thumb-ground-truth.png"))
            gt_done = True
    return [o for o in out if o is not None]


def image_name(*parts: str) -> str:
    """A PNG file name under the site's ``img/`` made of ``parts`` (a suite, method or plot name
    from the store) joined by ``-``: any character but letters, digits, ``.``, ``_`` and ``-`` is
    replaced, and then a short hash of the parts keeps two names apart, so a name never leaves
    ``img/`` or breaks out of an attribute."""
    joined = "-".join(parts)
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", joined).lstrip(".")
    if safe != joined:
        safe += "-" + hashlib.sha256(joined.encode()).hexdigest()[:8]
    return safe + ".png"


def _view_of(row) -> int:
    """A score row's view (yaw, degrees), -1 for none or rows stored before views existed."""
    view = row.get("view")
    return -1 if view is None or pd.isna(view) else int(view)


def _mesh_path(store, cell: str, prefix: str, row) -> Path:
    """Where the runner stored the prediction a score row refers to."""
    return store.prediction_path(cell, prefix, row["action"], int(row["frame"]), _view_of(row))


def _uncertainty_thumbnail(method, run, rows, store, img_dir: Path, cam) -> tuple[str, str] | None:
    """The forward stage's mesh coloured by its per-vertex uncertainty (LVD Eq. 3), when stored."""
    from avatarbench.datasets.render import value_image
    from avatarbench.geometry import Mesh

    forward = rows[rows["stage"] == "forward"]
    if forward.empty:
        return None
    path = _mesh_path(store, run["cell"], "forward", forward.iloc[0])
    with np.load(path) as z:
        if "uncertainty" not in z.files:
            return None
        mesh, values = Mesh(z["vertices"], z["faces"]), z["uncertainty"]
    name = image_name("thumb", method, "uncertainty")
    atomic_write_bytes(img_dir / name, _png(value_image(mesh, values, cam)))
    return (f"{method} forward, uncertainty (blue 0 to red {values.max() * 1000:.1f} mm)", name)


def build_site(results_dir: str | Path, out_dir: str | Path, *, resolve_suite: SuiteResolver | None = None) -> Path:
    """Write ``out_dir/index.html`` (and ``out_dir/img/``) for every suite in the store, with
    the tables of `avatarbench.leaderboard.report` (the same as `avatarbench table`'s).

    ``resolve_suite`` loads a suite from the name or source its runs recorded; by default
    `avatarbench.benchmarks.suite.stored_suite`."""
    from avatarbench.leaderboard.figures import bar_plot
    from avatarbench.leaderboard.report import read_results, store_reports
    from avatarbench.leaderboard.store import ResultsStore

    if resolve_suite is None:  # suites are parsed in benchmarks, above this package
        from avatarbench.benchmarks.suite import stored_suite as resolve_suite
    results_dir, out_dir = Path(results_dir), Path(out_dir)
    results = read_results(results_dir)
    for warning in results.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    img_dir = out_dir / "img"
    parts = [f"<h1>avatarbench leaderboard</h1><p class='note'>Results in {html.escape(str(results_dir))}.</p>"]
    if results.runs.empty:
        parts.append("<p>No results yet: run <code>avatarbench run smoke</code>.</p>")
    skipped: list[str] = []
    reports = store_reports(results, resolve_suite, skipped)
    for note in skipped:
        print(f"note: {note}", file=sys.stderr)
        parts.append(f"<p class='note'>Note: {html.escape(note)}</p>")
    for report in reports:
        suite = report.suite
        parts.append(f"<h2>Suite {html.escape(suite.name)}</h2><p>{html.escape(suite.description)}</p>")
        for note in report.notes:
            print(f"note: {note}", file=sys.stderr)
            parts.append(f"<p class='note'>Note: {html.escape(note)}</p>")
        for k, table in enumerate(report.tables):
            spec, agg = table.spec, table.aggregated
            parts.append(table.render("html"))
            reported = table.render_reported("html")  # the paper's own numbers on its data, beside ours
            if reported:
                parts.append(reported)
            if k == 0 and not agg.empty:
                name = image_name("plot", suite.name)
                atomic_write_bytes(img_dir / name, bar_plot(agg, spec.metrics[0], spec.title))
                parts.append(f"<p><img src='img/{html.escape(name)}' alt='{html.escape(spec.metrics[0])} per method'></p>")
            if spec.plot and not agg.empty:  # the analyses: budget curves, convergence
                for plot_name, png in table.plots():
                    name = image_name("plot", suite.name, plot_name)
                    atomic_write_bytes(img_dir / name, png)
                    parts.append(f"<p><img src='img/{html.escape(name)}' alt='{html.escape(spec.title)}'></p>")
        thumbs = _thumbnails(report.runs, report.scores, ResultsStore(results_dir), img_dir)
        if thumbs:
            figs = "".join(f"<figure><img src='img/{html.escape(f)}' alt='{html.escape(c)}'><figcaption>{html.escape(c)}"
                           "</figcaption></figure>" for c, f in thumbs)
            parts.append(f"<h3>Predictions</h3><div class='thumbs'>{figs}</div>")
        prov_cols = ["method", "status", "method_distribution", "method_distribution_version", "method_commit",
                     "package_version", "git_commit", "git_dirty", "python", "torch", "cpu", "hostname", "started",
                     "duration_s"]
        prov = report.runs[[c for c in prov_cols if c in report.runs]].copy()
        for commit in ("git_commit", "method_commit"):
            if commit in prov:
                prov[commit] = prov[commit].map(lambda c: c[:10] if isinstance(c, str) else c)
        parts.append("<h3>Provenance</h3>" + prov.to_html(index=False, border=0, classes="provenance",
                                                          float_format=lambda x: f"{x:.2f}"))
    from avatarbench.leaderboard.reported import render_reported, reported_tables

    parts.append("<h2>Reported in the papers</h2><p class='note'>As printed by the papers, for reference; "
                 "not reproduced here and never ranked with reproduced numbers.</p>")
    parts += [render_reported(name, "html") for name in reported_tables()]
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>avatarbench leaderboard</title>"
            f"<style>{_STYLE}</style><script>{_SCRIPT}</script></head><body>{''.join(parts)}</body></html>")
    atomic_write_bytes(out_dir / "index.html", page.encode())
    return out_dir / "index.html"
