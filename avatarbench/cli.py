"""The ``avatarbench`` command. Thin: parse arguments, call the library, print.

Exit codes: 0 success; 1 the command ran but found a problem (``run``: a cell failed, every
one listed at the end; ``check``: a damaged cell); 2 bad input (a missing file, a broken mesh,
an unknown protocol, a suite typo), with a one-line ``avatarbench: error: ...`` on stderr.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

EXIT_OK = 0
EXIT_PROBLEM_FOUND = 1
EXIT_BAD_INPUT = 2


class CommandError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


def _format_value(value) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return "-" if value is None else str(value)


def print_rows(rows: list[dict], out=sys.stdout) -> None:
    """Print evaluation rows as an aligned key/value table (one column per row)."""
    keys: list[str] = []
    for row in rows:
        keys += [k for k in row if k not in keys]
    cells = [[k] + [_format_value(r.get(k)) for r in rows] for k in keys]
    widths = [max(len(c[i]) for c in cells) for i in range(len(cells[0]))]
    for c in cells:
        out.write("  ".join(s.ljust(w) for s, w in zip(c, widths)).rstrip() + "\n")


def _write_demo_meshes(folder: Path) -> tuple[Path, Path]:
    """A ground-truth sphere and a 'prediction': the sphere shifted 1 cm with 5 mm bumps."""
    import numpy as np

    from avatarbench.geometry import icosphere, save_mesh

    gt = icosphere(radius=0.3, subdivisions=5)
    v = gt.vertices
    bumps = 0.005 * np.sin(8 * np.arctan2(v[:, 1], v[:, 0]))[:, None] * v / 0.3
    pred = gt.with_vertices(v + bumps + np.array([0.01, 0.0, 0.0]))
    return save_mesh(pred, folder / "demo_pred.ply"), save_mesh(gt, folder / "demo_gt.ply")


# protocols on meshes in any units (Occupancy Networks' normalised shapes); the others score
# people in metres
_UNITLESS_PROTOCOLS = {"occnet-v1"}
BODY_SIZE_LIMIT_M = 5.0  # a person's bounding-box diagonal is about 2 m
SIZE_RATIO_LIMIT = 10.0


def _note(message: str) -> None:
    print(f"note: {message}", file=sys.stderr)


def _mesh_checks(role: str, mesh) -> bool | None:
    """Warn about degenerate faces and holes; return whether the mesh is watertight (None
    when it is empty or invalid: its row says why)."""
    from avatarbench.geometry import MeshError

    try:
        report = mesh.validate()
    except MeshError:
        return None
    if report.n_degenerate_faces:
        _note(f"{role} {mesh.name} has {report.n_degenerate_faces} degenerate faces (of {report.n_faces})")
    watertight = report.n_boundary_edges == 0 and report.n_nonmanifold_edges == 0
    if not watertight:
        _note(f"{role} {mesh.name} is not watertight ({report.n_boundary_edges} boundary and "
              f"{report.n_nonmanifold_edges} non-manifold edges): its inside is ill-defined, so a protocol's "
              "IoU is sampled by winding numbers instead of exact")
    return watertight


def _warn_about_units(pred, gt, protocols: list[str]) -> None:
    import numpy as np

    sizes = {}
    for role, mesh in (("prediction", pred), ("ground truth", gt)):
        if mesh.n_vertices and np.isfinite(mesh.vertices).all():
            sizes[role] = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    if len(sizes) == 2 and min(sizes.values()) > 0:
        ratio = max(sizes.values()) / min(sizes.values())
        if ratio > SIZE_RATIO_LIMIT:
            _note(f"the prediction's bounding box ({sizes['prediction']:.4g}) and the ground truth's "
                  f"({sizes['ground truth']:.4g}) differ in size by {ratio:.0f}x: are both in the same units?")
    body_sized = [p for p in protocols if p not in _UNITLESS_PROTOCOLS]
    for role, size in sizes.items():
        if body_sized and size > BODY_SIZE_LIMIT_M:
            _note(f"the {role}'s bounding box spans {size:.4g} units; {body_sized[0]} expects a person in metres "
                  f"(under {BODY_SIZE_LIMIT_M:g} m): millimetres or centimetres?")


def cmd_metrics(args: argparse.Namespace) -> int:
    from avatarbench.geometry import MeshError, load_mesh
    from avatarbench.metrics.protocols import PROTOCOLS, evaluate, get_protocol

    if args.list_protocols:
        for p in PROTOCOLS.values():
            keys = ", ".join(m.key for m in p.metrics)
            print(f"{p.name}\n  metrics: {keys}\n  {p.description}\n")
        return 0
    if args.demo:
        if args.pred or args.gt:
            raise CommandError("--demo writes its own meshes; give no PRED or GT with it")
        folder = Path(args.demo_dir or tempfile.mkdtemp(prefix="avatarbench-demo-"))
        pred_path, gt_path = _write_demo_meshes(folder)
        print(f"demo meshes: {pred_path} (prediction), {gt_path} (ground truth)", file=sys.stderr)
        protocols = [args.protocol] if args.protocol else list(PROTOCOLS)
    else:
        if not (args.pred and args.gt):
            raise CommandError("give PRED and GT mesh files (or --demo, or --list-protocols)")
        pred_path, gt_path = Path(args.pred), Path(args.gt)
        protocols = [args.protocol or "occnet-v1"]
    try:
        protocols = [get_protocol(p).name for p in protocols]
    except KeyError as exc:
        raise CommandError(exc.args[0]) from None
    joint_fits = [p for p in protocols if get_protocol(p).needs_joint_regressor]
    if joint_fits and not args.demo:
        raise CommandError(f"{joint_fits[0]} scores joints regressed from a body fit with the body model's joint "
                           "regressor; use it from a suite or from Python (evaluate(..., gt_body=..., "
                           "joint_regressor=...))")
    protocols = [p for p in protocols if p not in joint_fits]  # --demo: two meshes, no body to fit
    try:
        gt = load_mesh(gt_path)
        # A broken, empty or faceless prediction is scored with penalties; only an unreadable
        # file is an error.
        pred = load_mesh(pred_path, validate=False, allow_no_faces=True)
    except MeshError as exc:
        raise CommandError(str(exc)) from None
    watertight = {role: _mesh_checks(role, mesh) for role, mesh in (("ground truth", gt), ("prediction", pred))}
    _warn_about_units(pred, gt, protocols)
    masked = [p for p in protocols if get_protocol(p).uses_part_mask]
    if masked and not args.gt_weights:
        _note(f"{masked[0]} scores only the ground truth's body parts that MetaAvatar keeps (no hands, feet or "
              "head); without --gt-weights every vertex is scored (part_mask: none)")
    weights = None
    if args.gt_weights:
        import numpy as np

        try:
            weights = np.load(args.gt_weights, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise CommandError(f"{args.gt_weights}: cannot read part weights ({exc})") from None
    try:
        # a protocol that scores a body against a body (lvd-image-v1): the GT mesh is that body
        rows = [evaluate(pred, gt, p, gt_part_weights=weights, seed=args.seed,
                         gt_body=gt if get_protocol(p).needs_body else None) for p in protocols]
    except (MeshError, ValueError) as exc:
        raise CommandError(str(exc)) from None
    for row in rows:
        row["watertight"] = watertight["prediction"]
        if row.get("iou_method") == "sampled-fallback":
            _note(f"{row['protocol']}: exact IoU fell back to sampling ({row.get('iou_reason') or 'no reason given'})")
    if args.json:
        print(json.dumps(rows if len(rows) > 1 else rows[0], indent=2))
    else:
        print_rows(rows)
    return 0


def cmd_data(args: argparse.Namespace) -> int:
    from avatarbench.datasets.body import BodyModelError
    from avatarbench.datasets.errors import DatasetError

    try:
        if args.data_command == "synth":
            from avatarbench.datasets.synthetic import synthesize

            path = synthesize(args.preset, seed=args.seed, data_dir=args.data_dir, progress=not args.quiet,
                              overrides=_parse_overrides(args.set))
            print(path)
        elif args.data_command == "info":
            from avatarbench.datasets.synthetic import SyntheticCape

            folder = Path(args.dir)
            if (folder / "manifest.json").is_file() or not folder.is_dir() or \
                    not any(p.is_dir() for p in folder.iterdir()):
                print_dataset_info(SyntheticCape(args.dir), verify=args.verify)
            else:  # a folder of subject folders: CAPE as a user holds it
                from avatarbench.datasets.cape import cape_inventory

                print_cape_inventory(cape_inventory(args.dir, genders=args.genders), as_json=args.json)
        elif args.data_command == "preview":
            from avatarbench.datasets.preview import preview_grid

            print(preview_grid(args.dir, args.out, n_frames=args.frames, strip=args.strip))
        elif args.data_command == "stats":
            from avatarbench.datasets.stats import dataset_stats
            from avatarbench.datasets.synthetic import SyntheticCape

            dataset = SyntheticCape(args.dir)
            stats = dataset.manifest.get("stats")
            if stats is None or args.recompute:
                stats = dataset_stats(dataset, progress=not args.quiet)
            print_dataset_stats(stats, as_json=args.json)
        elif args.data_command == "clip":
            from avatarbench.datasets.preview import sequence_clip

            print(sequence_clip(args.dir, args.out, subject=args.subject, action=args.action, cloth_type=args.cloth,
                                fps=args.fps, size=args.size))
    except (DatasetError, BodyModelError) as exc:
        raise CommandError(str(exc)) from None
    return 0


def _parse_overrides(items: list[str] | None) -> dict:
    """``["frames_per_action=5", "actions=[\"walk\",\"run\"]"]`` -> a dict; values are JSON
    (lists become tuples), or plain strings when not valid JSON."""
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise CommandError(f"--set expects KEY=VALUE, got {item!r}")
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError:
            parsed = value
        out[key.strip()] = tuple(parsed) if isinstance(parsed, list) else parsed
    return out


def print_dataset_info(dataset, *, verify: bool = False) -> None:
    from avatarbench.datasets.dataset import BUDGETS

    m = dataset.manifest
    n_frames = sum(1 for _ in dataset.frame_refs())
    print(f"{m['dataset']} {m['preset']['name']} (version {m['version']}, seed {m['seed']})")
    print(f"  folder: {dataset.path}")
    print(f"  body model: {m['body_model']['name']} {m['body_model']['topology']} "
          f"({m['body_model']['n_vertices']} vertices)")
    print(f"  frames: {n_frames} kept, {m['dropped_frames']} dropped for self-intersection")
    engines = sorted({seq["simulation"]["engine"] for cloths in m.get("sequences", {}).values()
                      for actions in cloths.values() for seq in actions.values() if seq.get("simulation")})
    print(f"  garments: {m.get('garments', 'layer')}" + (f" ({', '.join(engines)})" if engines else ""))
    for s in m["subjects"]:
        print(f"  {s['id']} ({s['split']}): {', '.join(s['cloth_types'])}")
    sp = m["splits"]
    print(f"  fine-tuning actions: {', '.join(sp['finetune_actions'])}; test actions: {', '.join(sp['test_actions'])}")
    print(f"  interpolation: frames t % {sp['interpolation']['every']} == {sp['interpolation']['offset']}; "
          f"budgets: {', '.join(BUDGETS)}")
    print(f"  content sha256: {m['content_sha256']}")
    made = m.get("made_with") or {}
    if made:
        packages = ", ".join(f"{k} {v}" for k, v in made.get("packages", {}).items())
        print(f"  made with: {packages}; Python {made.get('python')}, on {made.get('cpu')}")
    else:
        print("  made with: not recorded (generated before versions were recorded)")
    if verify:
        from avatarbench.datasets.synthetic import frames_content_sha256

        files = frames_content_sha256(dataset)
        verdict = "the files match it" if files == m["content_sha256"] else f"the files hash to {files}: CHANGED"
        print(f"  verified: {verdict}")
        if files != m["content_sha256"]:
            raise CommandError(f"{dataset.path}: frame files differ from the manifest's content sha256")


def print_cape_inventory(inventory: dict, *, as_json: bool = False) -> None:
    """`avatarbench data info` on a CAPE folder: subjects, genders, cloth types, sequences and
    frame counts, then a warning per thing a run would have to assume."""
    if as_json:
        print(json.dumps(inventory, indent=2))
        return
    subjects = inventory["subjects"]
    print(f"CAPE folder {inventory['root']}: {len(subjects)} subjects, "
          f"{sum(len(s['sequences']) for s in subjects)} sequences, "
          f"{sum(q['frames'] for s in subjects for q in s['sequences'])} frames")
    print(f"  genders: {inventory['genders_file'] or 'no genders file'}")
    for s in subjects:
        cloths = sorted({q["cloth_type"] for q in s["sequences"]})
        print(f"  {s['id']} ({s['gender'] or 'gender unknown'}; minimal shape "
              f"{'found' if s['minimal_shape'] else 'missing'}): {', '.join(cloths)}")
        for cloth in cloths:
            seqs = [q for q in s["sequences"] if q["cloth_type"] == cloth]
            listed = ", ".join(f"{q['action']} {q['frames']}" + (f" ({q['missing']} missing)" if q["missing"] else "")
                               for q in seqs)
            print(f"    {cloth}: {len(seqs)} sequences, {sum(q['frames'] for q in seqs)} frames: {listed}")
    for w in inventory["warnings"]:
        print(f"warning: {w}", file=sys.stderr)


_STATS_COLUMNS = ("cloth_type", "split", "frames", "offset_mean_mm", "offset_p95_mm", "pose_dependent_share",
                  "nearest_frame_chamfer_cm", "body_lbs_chamfer_cm")


def print_dataset_stats(stats: dict, *, as_json: bool = False) -> None:
    """The `data stats` table (Markdown) and the targets, or the whole dict as JSON."""
    if as_json:
        print(json.dumps(stats, indent=1))
        return
    print("| " + " | ".join(_STATS_COLUMNS) + " |")
    print("|" + "---|" * len(_STATS_COLUMNS))
    for row in stats["rows"]:
        print("| " + " | ".join(_format_value(row.get(c, "")) for c in _STATS_COLUMNS) + " |")
    print()
    for key, value in stats["targets"].items():
        print(f"{key}: {_format_value(value)}")


def cmd_run(args: argparse.Namespace) -> int:
    from avatarbench.benchmarks.executors import ExecutorError, make_executor, slurm_options
    from avatarbench.benchmarks.runner import run_suite
    from avatarbench.metrics.volume import FALLBACK_POINTS
    from avatarbench.benchmarks.suite import SuiteError, load_suite
    from avatarbench.datasets.errors import DatasetError
    from avatarbench.methods.registry import MethodNotFound

    try:
        suite = load_suite(args.suite)
        methods = [m.strip() for m in args.methods.split(",")] if args.methods else None
        if args.dry_run and args.executor != "slurm":
            raise CommandError("--dry-run prints the sbatch scripts of --executor slurm; it needs that executor")
        slurm = (slurm_options(args.slurm_profile, partition=args.slurm_partition, time=args.slurm_time,
                               gpus=args.slurm_gpus, cpus=args.slurm_cpus, mem=args.slurm_mem)
                 if args.executor == "slurm" else None)
        if args.threads is not None:
            _set_threads(args.threads, args.executor)
        executor = make_executor(args.executor, jobs=args.jobs, device=args.device, results_dir=args.results,
                                 ray_address=args.ray_address, slurm=slurm, dry_run=args.dry_run)
        summary = run_suite(suite, results_dir=args.results, data_dir=args.data_dir, methods=methods,
                            overwrite=args.overwrite, jobs=args.jobs, device=args.device,
                            progress=not args.quiet, executor=executor)
    except (SuiteError, DatasetError, MethodNotFound, ExecutorError, ValueError) as exc:
        raise CommandError(exc.args[0] if exc.args else str(exc)) from None
    if args.dry_run:
        print(f"{suite.name}: {summary.total - summary.skipped} cells would be submitted; nothing submitted "
              "(--dry-run)", file=sys.stderr)
        return EXIT_OK
    repaired = f", {len(summary.repaired)} of them damaged and re-run" if summary.repaired else ""
    print(f"{suite.name}: {summary.total} cells, {summary.ran} run{repaired}, {summary.skipped} already stored, "
          f"{summary.failed} failed; results in {args.results}", file=sys.stderr)
    _print_suite_tables(suite, args.results, "md")
    for method, (fallbacks, frames) in summary.iou_fallbacks.items():
        if fallbacks:
            print(f"note: {method}: exact IoU fell back to sampling {FALLBACK_POINTS:,} points on {fallbacks} of "
                  f"{frames} frames, where the mesh booleans did not add up (a prediction, or the ground truth, "
                  "crosses itself or is open); such frames are what make a run slow", file=sys.stderr)
    for method, (failed, frames, reason) in summary.failed_frames.items():
        if failed:
            print(f"note: {method}: {failed} of {frames} predictions could not be scored and got the protocol's "
                  f"penalties (first: {reason}); the scores files keep each one's reason (column frame_error)",
                  file=sys.stderr)
    if summary.failures:
        print(f"failed cells ({len(summary.failures)}; the full tracebacks are in {args.results}/runs/<cell>.parquet, "
              "column error):", file=sys.stderr)
        for method, label, key, error in summary.failures:
            print(f"  {label} [cell {key}]: {error}", file=sys.stderr)
    return EXIT_PROBLEM_FOUND if summary.failed else EXIT_OK


def _set_threads(threads: int, executor: str) -> None:
    """torch's thread count for every cell of a local or Ray run: in this process, in spawned
    workers (which read ``OMP_NUM_THREADS`` when they import torch) and as a Ray cell's CPUs.
    Float reductions split over threads round differently, so a run reproduces another's
    learned numbers only at the same count (docs/reproducibility.md)."""
    import os

    if threads < 1:
        raise CommandError(f"--threads must be at least 1, got {threads}")
    if executor == "slurm":
        raise CommandError("with --executor slurm, --slurm-cpus sets each cell's CPUs and torch threads")
    import torch

    torch.set_num_threads(threads)
    os.environ["OMP_NUM_THREADS"] = str(threads)


def cmd_check(args: argparse.Namespace) -> int:
    from avatarbench.benchmarks.runner import last_error_line
    from avatarbench.leaderboard.report import store_notes
    from avatarbench.leaderboard.store import DAMAGED_REMEDY, ResultsStore

    root = Path(args.results)
    if not root.is_dir():
        raise CommandError(f"{root}: no such results directory")
    store = ResultsStore(root, warn=lambda message: None)  # damaged cells are listed below
    checks = store.checks()
    damaged = [c for c in checks if c.status == "damaged"]
    failed = [c for c in checks if c.status == "failed"]
    for c in damaged:
        print(f"damaged: cell {c.key}: {c.problem}")
    for c in failed:
        run = c.run.iloc[0]
        where = " ".join(str(run.get(k)) for k in ("method", "subject", "cloth_type") if k in run.index)
        print(f"failed: cell {c.key} ({where} budget={run.get('budget')} seed={run.get('seed')}): "
              f"{last_error_line(run.get('error'))}")
    print(f"{root}: {len(checks)} cells, {len(checks) - len(damaged) - len(failed)} ok, {len(failed)} failed, "
          f"{len(damaged)} damaged" + (f"; {DAMAGED_REMEDY}" if damaged else ""), file=sys.stderr)
    for note in store_notes(store.read("runs")):  # what tables leave out, or rank without the registry
        _note(note)
    return EXIT_PROBLEM_FOUND if damaged else EXIT_OK


def _print_report(results, report, fmt: str, plot_dir: str | None = None) -> None:
    """Print a suite's tables (each with the paper's numbers beside it, where it names them),
    on stderr the store's warnings and the report's notes; write its plots into ``plot_dir``."""
    from avatarbench.geometry import atomic_write_bytes

    for warning in results.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    for note in report.notes:
        _note(note)
    for table in report.tables:
        print(table.render(fmt))
        reported = table.render_reported(fmt)
        if reported is not None:
            print(reported)
        if plot_dir:
            for name, png in table.plots():
                path = Path(plot_dir) / f"{report.suite.name}-{name}.png"
                atomic_write_bytes(path, png)
                print(f"plot: {path}")


def _print_suite_tables(suite, results: str, fmt: str, plot_dir: str | None = None) -> None:
    """Print ``suite``'s tables from the store under ``results`` (`_print_report`)."""
    from avatarbench.leaderboard.report import read_results, suite_report

    stored = read_results(results)
    _print_report(stored, suite_report(stored, suite), fmt, plot_dir)


def cmd_table(args: argparse.Namespace) -> int:
    from avatarbench.benchmarks.suite import SuiteError, stored_suite
    from avatarbench.leaderboard.report import read_results, suite_report
    from avatarbench.leaderboard.store import StoreError

    if args.reported:
        from avatarbench.leaderboard.reported import render_reported, reported_tables

        names = list(reported_tables()) if args.suite in (None, "all") else [args.suite]
        try:
            for name in names:
                print(render_reported(name, args.format))
        except KeyError as exc:
            raise CommandError(exc.args[0]) from None
        return 0
    if not args.suite:
        raise CommandError("give a suite (or --reported for the papers' own numbers)")
    try:
        results = read_results(args.results)
        suite, note = stored_suite(args.suite, results.runs)
        _print_report(results, suite_report(results, suite, suite_note=note), args.format, args.plots)
    except (SuiteError, StoreError, ValueError) as exc:
        raise CommandError(str(exc)) from None
    return 0


def cmd_rescore(args: argparse.Namespace) -> int:
    from avatarbench.benchmarks.rescore import RescoreError, rescore
    from avatarbench.leaderboard.store import StoreError

    try:
        n = rescore(args.results, protocol=args.protocol)
    except RescoreError as exc:
        print(f"avatarbench: error: {exc}", file=sys.stderr)
        return EXIT_PROBLEM_FOUND
    except (StoreError, KeyError, ValueError) as exc:
        raise CommandError(exc.args[0] if exc.args else str(exc)) from None
    print(f"rescored {n} cells in {args.results}", file=sys.stderr)
    return 0


def cmd_leaderboard(args: argparse.Namespace) -> int:
    from avatarbench.benchmarks.suite import SuiteError
    from avatarbench.leaderboard.site import build_site
    from avatarbench.leaderboard.store import StoreError

    from avatarbench.benchmarks.suite import stored_suite

    try:
        print(build_site(args.results, args.out, resolve_suite=stored_suite))
    except (StoreError, SuiteError) as exc:
        raise CommandError(str(exc)) from None
    return 0


def cmd_methods(args: argparse.Namespace) -> int:
    from avatarbench.methods.registry import get_method, method_table

    from avatarbench.methods.base import FIT_INPUTS

    for name, target in sorted(method_table().items()):
        spec = get_method(name).spec
        print(f"{name:16s} {spec.task:12s} {spec.status:9s} presets: {', '.join(spec.presets):14s} {spec.title}"
              + ("" if spec.ranked else " (not ranked)"))
        print(f"{'':16s} fits on {FIT_INPUTS[spec.fits_on]}")
        if spec.description:
            print(f"{'':16s} {spec.description}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from avatarbench.benchmarks import metrics_speed, neural_speed

    if args.target == "device":
        from avatarbench.benchmarks import device_check

        if args.no_scores and args.no_timings:
            raise CommandError("--no-scores and --no-timings together leave nothing to check")
        methods = [m.strip() for m in args.methods.split(",") if m.strip()] if args.methods else None
        try:
            return device_check.main(args.device, out=args.out, preset=args.preset or ("smoke" if args.quick else "paper"),
                                     methods=methods, steps=args.steps, reference=args.reference,
                                     tolerances=args.tolerances, scores=not args.no_scores,
                                     timings=not args.no_timings, suite=args.suite)
        except (KeyError, RuntimeError) as exc:  # an unknown method, no CUDA device
            raise CommandError(str(exc).strip("'\"")) from None
    bench = {"metrics": metrics_speed, "neural": neural_speed}[args.target]
    return bench.main(repeats=args.repeats, quick=args.quick)


def cmd_gate(args: argparse.Namespace) -> int:
    """Compare a run's tables with a baseline (exit 0 passed, 1 regression, 3 the run's data or
    environment are not the baseline's), or write one."""
    from avatarbench.leaderboard.gate import GateError, compare, write_baseline

    try:
        if args.keep_tolerances and not args.write_baseline:
            raise CommandError("--keep-tolerances goes with --write-baseline FILE (it keeps FILE's tolerances)")
        if args.allow_failed and not args.write_baseline:
            raise CommandError("--allow-failed goes with --write-baseline FILE (the gate itself always fails a "
                               "failed cell)")
        if args.write_baseline:
            tolerances = None
            if args.keep_tolerances:  # the tolerances of the file being refreshed, as edited
                from avatarbench.leaderboard.gate import read_baseline

                tolerances = read_baseline(args.write_baseline).tolerances
            path = write_baseline(args.results, args.write_baseline, suite=args.suite, tolerances=tolerances,
                                  allow_failed=args.allow_failed)
            print(f"wrote the baseline {path}", file=sys.stderr)
            return EXIT_OK
        result = compare(args.results, args.baseline, suite=args.suite, allow_missing=args.allow_missing,
                         allow_input_change=args.allow_input_change)
    except GateError as exc:
        raise CommandError(str(exc)) from None
    summary = result.to_markdown()
    print(summary)
    if args.summary:
        from avatarbench.geometry import atomic_write_bytes

        atomic_write_bytes(args.summary, summary.encode())
    return result.exit_code


def cmd_study(args: argparse.Namespace) -> int:
    """``avatarbench study build|export|import|serve|simulate|score``: MetaAvatar's perceptual
    study (`avatarbench.study`)."""
    from avatarbench.benchmarks.suite import SuiteError
    from avatarbench.study.folder import StudyError, open_study

    try:
        if args.study_command == "build":
            from avatarbench.study.build import build_study

            methods = [m.strip() for m in args.methods.split(",")] if args.methods else None
            study = build_study(args.suite, args.results, args.out, reference=args.reference, methods=methods,
                                raters_per_clip=args.raters, seed=args.seed, budget=args.budget,
                                catch_method=None if args.catch_method == "none" else args.catch_method,
                                catch_share=args.catch_share, max_sequences=args.max_sequences, fps=args.fps,
                                size=args.size, progress=not args.quiet, sequence_videos=args.sequence_videos)
            hits = study.hits()
            print(f"study in {study.root}: {len(hits)} clips ({int((hits['kind'] == 'catch').sum())} catch trials), "
                  f"{study.info().raters_per_clip} raters per clip; the key is {study.hits_path}")
            return EXIT_OK
        study = open_study(args.study)
        if args.study_command == "export":
            from avatarbench.study.crowd import export_batch

            batch, template = export_batch(study, args.base_url)
            print(f"upload {batch} as the batch and {template} as the question; publish {study.clips_dir} under "
                  f"{args.base_url}")
        elif args.study_command == "import":
            from avatarbench.study.crowd import import_results

            report = import_results(study, Path(args.file), name=args.name, drop_flagged=args.drop_flagged)
            print(report.summary())
        elif args.study_command == "serve":
            from avatarbench.study.web import serve

            serve(study.root, host=args.host, port=args.port,
                  access_code=args.code or os.environ.get("AVATARBENCH_STUDY_CODE") or None)
        elif args.study_command == "simulate":
            from avatarbench.study.simulate import simulate_raters

            given = {k: getattr(args, k) for k in ("noise", "not_playing", "metric", "floor")
                     if getattr(args, k) is not None}  # the rest: the noise model's documented defaults
            path = simulate_raters(study, raters=args.raters, seed=args.seed, **given)
            print(f"simulated answers in {path} (labelled simulated; never mixed with human answers)")
        else:  # score
            from avatarbench.study.score import score_study, store_study_scores
            from avatarbench.study.web import sync_answers

            sync_answers(study.root)
            scores = score_study(study, source=args.source, exclude_flagged=args.exclude_flagged)
            stored = store_study_scores(study, scores)
            print(scores.to_json() if args.json else scores.to_markdown())
            print(f"stored for the suite's tables in {stored}", file=sys.stderr)
    except (StudyError, SuiteError, FileNotFoundError) as exc:
        raise CommandError(exc.args[0] if exc.args else str(exc)) from None
    return EXIT_OK


def _add_study_parser(sub) -> None:
    s = sub.add_parser("study", help="MetaAvatar's perceptual study: clips, HITs, web study, import, scores")
    ssub = s.add_subparsers(dest="study_command", metavar="STUDY_COMMAND")
    ssub.required = True
    b = ssub.add_parser("build", help="render side-by-side clips of stored predictions and write the HITs")
    b.add_argument("suite", help="the suite whose stored results the clips show (name or YAML)")
    b.add_argument("--results", default="avatarbench-results", help="results directory")
    b.add_argument("--reference", default="metaavatar", help="the method every clip compares against")
    b.add_argument("--out", required=True, help="the study folder to write")
    b.add_argument("--methods", help="comma-separated methods to compare (default: the suite's avatar methods)")
    b.add_argument("--raters", type=int, default=3, help="raters per clip (default 3, as MetaAvatar)")
    b.add_argument("--seed", type=int, default=0, help="seed of the left/right draws and the catch trials")
    b.add_argument("--budget", help="fitting budget whose cells are shown (default: the largest)")
    b.add_argument("--max-sequences", type=int, help="at most this many test sequences (default: all)")
    b.add_argument("--catch-method", default="body-lbs",
                   help="shown against the ground truth in catch trials (default body-lbs; 'none': no catch trials)")
    b.add_argument("--catch-share", type=float, default=0.1, help="share of sequences with a catch trial (0.1)")
    b.add_argument("--fps", type=float, help="playback rate (default: real time, the data's recorded rate)")
    b.add_argument("--size", type=int, default=256, help="clip height in pixels (default 256)")
    b.add_argument("--sequence-videos", action="store_true",
                   help="also write each method's own video of every sequence under S/videos/<method>/")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    e = ssub.add_parser("export", help="write the crowd-sourcing batch (batch.csv) and question template")
    e.add_argument("study", help="the study folder")
    e.add_argument("--base-url", required=True, help="where the clips folder will be published")
    i = ssub.add_parser("import", help="read a crowd-sourcing batch results file into the study")
    i.add_argument("study", help="the study folder")
    i.add_argument("file", help="the platform's batch results CSV")
    i.add_argument("--name", help="answer-set name (default: the file's stem)")
    i.add_argument("--drop-flagged", action="store_true",
                   help="also leave out every answer of a worker whom this file's catch trials flag")
    w = ssub.add_parser("serve", help="run the local web study (answers in the study's SQLite database)")
    w.add_argument("study", help="the study folder")
    w.add_argument("--host", default="127.0.0.1")
    w.add_argument("--port", type=int, default=8000)
    w.add_argument("--code", metavar="CODE",
                   help="an access code the start page asks for before any clip is shown (for a study that is "
                        "reachable by others; default: none, AVATARBENCH_STUDY_CODE if set)")
    m = ssub.add_parser("simulate", help="answer every HIT by simulated raters (for smoke and CI; labelled)")
    m.add_argument("study", help="the study folder")
    m.add_argument("--raters", type=int, default=3)
    m.add_argument("--noise", type=float, help="log-normal sigma of a rater's error perception (default 0.3)")
    m.add_argument("--not-playing", type=float, help="probability of a 'not playing' answer (default 0.02)")
    m.add_argument("--metric", help="the per-frame error a simulated rater perceives (default chamfer_cm)")
    m.add_argument("--floor", type=float, help="added to each side's error before the noise, in the metric's unit, "
                                               "so the ground truth can lose (default 0.1)")
    m.add_argument("--seed", type=int, default=0)
    c = ssub.add_parser("score", help="perceptual score, Bradley-Terry strengths, agreement, catch trials")
    c.add_argument("study", help="the study folder")
    c.add_argument("--json", action="store_true", help="print JSON")
    c.add_argument("--source", choices=["human", "simulated"], help="whose answers (default: human if any)")
    c.add_argument("--exclude-flagged", action="store_true", help="drop raters flagged by the catch trials")
    s.set_defaults(func=cmd_study)


def build_parser() -> argparse.ArgumentParser:
    from avatarbench import __version__

    parser = argparse.ArgumentParser(
        prog="avatarbench",
        description="Benchmarks for neural clothed-human avatars and learned body-model fitting.",
    )
    parser.add_argument("--version", action="version", version=f"avatarbench {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    m = sub.add_parser("metrics", help="score a predicted mesh against a ground-truth mesh")
    m.add_argument("pred", nargs="?", help="predicted mesh (.ply, .obj or .npz)")
    m.add_argument("gt", nargs="?", help="ground-truth mesh (.ply, .obj or .npz)")
    m.add_argument("--protocol", help="protocol name (default occnet-v1; --demo runs all)")
    m.add_argument("--gt-weights", help=".npy of GT skinning weights (V, 24) or part labels (V,) "
                   "for protocols that mask body parts")
    m.add_argument("--seed", type=int, default=None, help="sampling seed (default: the protocol's)")
    m.add_argument("--json", action="store_true", help="print JSON instead of a table")
    m.add_argument("--demo", action="store_true", help="write two demo meshes and score them")
    m.add_argument("--demo-dir", help="where --demo writes its meshes (default: a temporary folder)")
    m.add_argument("--list-protocols", action="store_true", help="list the protocols and exit")
    m.set_defaults(func=cmd_metrics)

    r = sub.add_parser("run", help="run a benchmark suite (resumes; prints its tables)")
    r.add_argument("suite", help="a shipped suite name (smoke) or a suite YAML file")
    r.add_argument("--methods", help="comma-separated subset of the suite's methods")
    r.add_argument("--results", default="avatarbench-results", help="results directory (default ./avatarbench-results)")
    r.add_argument("--data-dir", help="data directory (default $AVATARBENCH_DATA or ~/.cache/avatarbench/data)")
    r.add_argument("--overwrite", action="store_true", help="re-run cells that are already stored")
    r.add_argument("--jobs", type=int, default=1, help="parallel worker processes (same results as 1)")
    r.add_argument("--threads", type=int, default=None,
                   help="torch threads per cell (default: torch's, this machine's cores); learned methods "
                        "reproduce another run's numbers at the same count")
    r.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="torch device for methods")
    r.add_argument("--executor", default="local", choices=["local", "ray", "slurm"],
                   help="where cells run: local processes, a Ray cluster, a Slurm job array (docs/scale-out.md)")
    r.add_argument("--ray-address", help="a running Ray cluster (host:port, ray://host:10001, auto); default: a local one")
    r.add_argument("--slurm-partition", help="Slurm partition")
    r.add_argument("--slurm-time", help="time limit per cell: minutes or h:m:s")
    r.add_argument("--slurm-gpus", type=int, help="GPUs per cell")
    r.add_argument("--slurm-cpus", type=int, help="CPUs (and torch threads) per cell")
    r.add_argument("--slurm-mem", help="memory per cell: GiB or e.g. 16G")
    r.add_argument("--slurm-profile", metavar="FILE", help="a YAML of the Slurm options; the flags override it")
    r.add_argument("--dry-run", action="store_true", help="with --executor slurm: print the sbatch scripts, submit nothing")
    r.add_argument("--quiet", action="store_true", help="no progress bars")
    r.set_defaults(func=cmd_run)

    t = sub.add_parser("table", help="render a suite's tables from stored results")
    t.add_argument("suite", nargs="?", help="suite name or YAML; with --reported, a reported table name or 'all'")
    t.add_argument("--results", default="avatarbench-results")
    t.add_argument("--format", default="md", choices=["md", "tex", "html", "csv"])
    t.add_argument("--reported", action="store_true", help="print the numbers the papers report, with sources")
    t.add_argument("--plots", metavar="DIR", help="also write the suite's plots (e.g. metric vs fitting frames) here")
    t.set_defaults(func=cmd_table)

    rs = sub.add_parser("rescore", help="recompute metrics from stored predicted meshes (no method re-run)")
    rs.add_argument("--results", default="avatarbench-results")
    rs.add_argument("--protocol", help="score under another protocol (new cells); default: each cell's own")
    rs.set_defaults(func=cmd_rescore)

    lb = sub.add_parser("leaderboard", help="write a static HTML leaderboard from stored results")
    lb.add_argument("--results", default="avatarbench-results")
    lb.add_argument("--out", default="site", help="output folder (index.html and img/)")
    lb.set_defaults(func=cmd_leaderboard)

    ck = sub.add_parser("check", help="list damaged and failed cells in a results store (exit code 1 if a cell is "
                                      "damaged)")
    ck.add_argument("--results", default="avatarbench-results")
    ck.set_defaults(func=cmd_check)

    ms = sub.add_parser("methods", help="list the registered methods")
    ms.set_defaults(func=cmd_methods)

    d = sub.add_parser("data", help="generate and inspect datasets")
    dsub = d.add_subparsers(dest="data_command", metavar="DATA_COMMAND")
    dsub.required = True
    synth = dsub.add_parser("synth", help="generate the synthetic CAPE-like dataset (or reuse it)")
    synth.add_argument("--preset", default="smoke", help="smoke (seconds), default (CAPE-like size) or fitting (body fitting: many widely spread shapes in random poses)")
    synth.add_argument("--seed", type=int, default=0, help="generation seed (default 0)")
    synth.add_argument("--data-dir", help="data directory (default $AVATARBENCH_DATA or ~/.cache/avatarbench/data)")
    synth.add_argument("--quiet", action="store_true", help="no progress bar")
    synth.add_argument("--set", action="append", metavar="KEY=VALUE",
                       help="override a preset field, e.g. --set frames_per_action=5 (repeatable; JSON values)")
    info = dsub.add_parser("info", help="describe a generated dataset, or a CAPE folder a user holds")
    info.add_argument("dir", help="the dataset folder that `data synth` printed, or a folder of CAPE subject "
                                  "folders (cape_release/sequences, or MetaAvatar's CAPE_ROOT)")
    info.add_argument("--verify", action="store_true",
                      help="hash every frame file again and check it against the manifest (exit 2 if changed)")
    info.add_argument("--genders", help="CAPE: the subjects' genders file (default: subj_genders.pkl where the "
                                        "release keeps it)")
    info.add_argument("--json", action="store_true", help="CAPE: print the inventory as JSON")
    prev = dsub.add_parser("preview", help="render a PNG grid of frames (body vs clothed)")
    prev.add_argument("dir", help="the dataset folder")
    prev.add_argument("--out", required=True, help="PNG file to write")
    prev.add_argument("--frames", type=int, default=6, help="frames (columns) to show")
    prev.add_argument("--strip", type=int, default=6,
                      help="frames of one loose-garment sequence in a motion strip below the grid (0: none)")
    st = dsub.add_parser("stats", help="clothing offset, pose-dependent share and re-posing residual per cloth type "
                                       "and split")
    st.add_argument("dir", help="the dataset folder")
    st.add_argument("--recompute", action="store_true", help="recompute instead of reading manifest.json")
    st.add_argument("--json", action="store_true", help="print JSON")
    st.add_argument("--quiet", action="store_true", help="no progress bar")
    clip = dsub.add_parser("clip", help="write a shaded video (MP4) of one sequence, clothed beside the body")
    clip.add_argument("dir", help="the dataset folder")
    clip.add_argument("--subject", required=True, help="subject id, e.g. subject02")
    clip.add_argument("--action", required=True, help="action, e.g. walk")
    clip.add_argument("--cloth", help="cloth type (default: the subject's first)")
    clip.add_argument("--out", required=True, help="video file to write (.mp4)")
    clip.add_argument("--fps", type=float, help="playback frame rate (default: the sequence's recorded rate)")
    clip.add_argument("--size", type=int, default=320, help="frame height in pixels (default 320)")
    d.set_defaults(func=cmd_data)

    b = sub.add_parser("bench", help="speed benchmarks against named peer libraries")
    b.add_argument("target", choices=["metrics", "neural", "device"],
                   help="metrics: metric kernels vs trimesh / scipy; neural: SDF training step with and without "
                        "denormals, coarse-to-fine grid vs every sample, VTK vs libigl marching cubes; device: the "
                        "ci suite's scores on --device against the CPU and the learned methods' projected "
                        "schedule times (docs/performance.md#device-check)")
    b.add_argument("--repeats", type=int, default=5, help="timed repeats per case (median shown)")
    b.add_argument("--quick", action="store_true",
                   help="smaller meshes and fewer points; device: the methods' smoke presets")
    b.add_argument("--device", default="cpu", help="device: the device to check (cuda, cuda:1, cpu; default cpu)")
    b.add_argument("--out", default="device-check",
                   help="device: folder for device-check.json / .md and the check's stores (default ./device-check)")
    b.add_argument("--preset", help="device: the preset to time (default paper; smoke with --quick)")
    b.add_argument("--methods", help="device: comma-separated methods to time (default: every learned avatar "
                                     "method and lvd)")
    b.add_argument("--steps", type=int, help="device: steps of a key counted in steps (default 20 on a GPU, 4 on "
                                             "the CPU; twice that for the second point)")
    b.add_argument("--suite", default="ci", help="device: the suite whose scores are compared (default ci)")
    b.add_argument("--reference", help="device: a store of that suite run on the CPU (default: run it now)")
    b.add_argument("--tolerances", default=".ci/baseline.json",
                   help="device: gate baseline whose tolerances apply (default .ci/baseline.json if present)")
    b.add_argument("--no-scores", action="store_true", help="device: skip the ci score comparison")
    b.add_argument("--no-timings", action="store_true", help="device: skip the timing projections")
    b.set_defaults(func=cmd_bench)

    g = sub.add_parser("gate", help="compare a run's tables with a stored baseline (exit 1 on a regression, "
                                    "3 on other data or package versions)")
    g.add_argument("results", help="results directory of the run")
    mode = g.add_mutually_exclusive_group(required=True)
    mode.add_argument("--baseline", help="the baseline JSON file to compare the run with")
    mode.add_argument("--write-baseline", metavar="FILE", help="write the run's values and tolerances to FILE (JSON)")
    g.add_argument("--suite", help="the suite to gate (name or YAML; default: the baseline's, else the store's only one)")
    g.add_argument("--summary", metavar="OUT.md", help="also write the Markdown summary to this file")
    g.add_argument("--allow-missing", action="store_true",
                   help="values in the baseline but not in the run are listed but do not fail the gate")
    g.add_argument("--keep-tolerances", action="store_true",
                   help="with --write-baseline: keep the tolerances of the baseline file being overwritten")
    g.add_argument("--allow-failed", action="store_true",
                   help="with --write-baseline: store values with failed frames or from failed cells (their "
                        "penalties) instead of refusing the run")
    g.add_argument("--allow-input-change", action="store_true",
                   help="compare the values even where the run's data or package versions differ from the "
                        "baseline's (otherwise the gate names the differences and exits 3)")
    g.set_defaults(func=cmd_gate)

    _add_study_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except CommandError as exc:
        print(f"avatarbench: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
