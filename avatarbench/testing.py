"""A contract check for method authors: call `check_method` from your own tests.

>>> from avatarbench.testing import check_method
>>> check_method(MyMethod)            # raises AssertionError naming the broken promise

It runs the method on a tiny synthetic-cape dataset the way the harness does and checks that
it honours the contract: `prepare` (when the method has one) trains on the training subjects
and its checkpoint (`prepared_state` -> `load_prepared_state`) restores the same method; `fit`
receives only fine-tuning frames; `predict` returns a valid, non-empty mesh placed where the
query's body is; `predict` does not change the method (the same query twice gives the same
mesh); and two instances with the same seed agree. For a method whose surface the harness
extracts (`avatarbench.methods.params.owns_extraction`), the grid spacing of
`Method.extracted_mesh` is measured on every axis and must be the parameters' ``spacing_cm``
within 1% (the method converted its normalisation to world units). Frames carry the
observations the spec's ``inputs`` ask for, as in the harness. A registration method (``spec.task`` ``"registration"``)
gets scan queries, an image method (``"image"``) one query per view, and each must return a
`Registration` whose every stage is a valid mesh on the body topology, placed where the frame's
body is. ``max_frames`` caps the queries checked (for image methods, views of one frame).
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

__all__ = ["check_method", "TINY_DATASET"]

# A smoke dataset that builds in seconds for contract checks: few frames, and the static
# clothing layer instead of the cloth simulation (which takes a minute for the smoke preset).
TINY_DATASET = {"frames_per_action": 4, "interpolation_every": 2, "interpolation_offset": 1, "garments": "layer"}


def check_method(method_cls, *, preset: str = "smoke", data_dir: str | Path | None = None, seed: int = 0,
                 max_frames: int = 3, overrides: dict | None = None) -> None:
    """Run ``method_cls`` (a `Method` subclass) through a tiny protocol and assert the contract.

    ``overrides`` replace preset parameters (e.g. fewer training steps, to keep a test short).
    """
    from itertools import islice

    from avatarbench.benchmarks.runner import Cell, training_data
    from avatarbench.benchmarks.tasks import CellContext, task_for
    from avatarbench.datasets.synthetic import SyntheticCape, synthesize
    from avatarbench.geometry import MeshError
    from avatarbench.methods.base import Method
    from avatarbench.methods.checkpoint import state_from_bytes, state_to_bytes
    from avatarbench.methods.observations import observe
    from avatarbench.methods.params import owns_extraction

    assert isinstance(method_cls, type) and issubclass(method_cls, Method), \
        f"{method_cls!r} is not a subclass of avatarbench.methods.base.Method"
    spec = getattr(method_cls, "spec", None)
    assert spec is not None and spec.name, f"{method_cls.__name__} has no MethodSpec"
    assert preset in spec.presets, f"{spec.name}: no preset {preset!r} (presets: {', '.join(spec.presets)})"
    task = task_for(spec)
    registration = task.name != "avatar"
    with tempfile.TemporaryDirectory(prefix="avatarbench-check-") as tmp:
        data = SyntheticCape(synthesize("smoke", seed=0, data_dir=data_dir or tmp, overrides=TINY_DATASET,
                                        progress=False))
        subject = data.test_subjects[0]
        params = {**spec.presets[preset], **(overrides or {})}
        cell = Cell(spec.name, preset, tuple(sorted(params.items())), subject, data.cloth_types(subject)[0],
                    "all" if task.fits_subjects else "none", seed, data.version, "")
        ctx = CellContext(cell, data, method_cls, None, Path(tmp) / "meshes", ("interpolation", "extrapolation"))

        def observe_frame(ref, test, view_index=None):
            return observe(data.load(ref), spec, seed, test=test, view_index=view_index)

        probes = list(islice(task.probes(ctx, observe_frame), max_frames))
        fit_refs = set(data.split_frames(subject, "finetune")) if task.fits_subjects else set()
        shown = {(p.frame.subject, p.frame.cloth_type, p.frame.action, p.frame.index) for p in probes}
        assert not {(r.subject, r.cloth_type, r.action, r.index) for r in fit_refs} & shown, \
            "internal error: fitting and test frames overlap"
        checkpoint = None
        if method_cls.needs_prepare():
            trainer = method_cls(seed=seed, **params)
            trainer.prepare(training_data(data, method_cls, seed, cache_dir=Path(tmp) / "cache"))
            checkpoint = state_to_bytes(trainer.prepared_state())  # the harness's weights-only round trip

        def fitted():
            m = method_cls(seed=seed, **params)
            if checkpoint is not None:
                m.load_prepared_state(state_from_bytes(checkpoint, source=f"{spec.name}'s prepared state"))
            if task.fits_subjects:
                task.fit(m, ctx, observe_frame)
            return m

        n_vertices = data.body_model.n_vertices
        first, second = fitted(), fitted()
        extraction = first.params if owns_extraction(method_cls) else None
        for probe in probes:
            frame, query = probe.frame, probe.query
            assert isinstance(query, task.query_type), "internal error: the task made the wrong query type"
            meshes = _predicted_meshes(spec, first.predict(query), registration, n_vertices)
            for stage, pred in meshes.items():
                try:
                    pred.validate()
                except MeshError as exc:
                    raise AssertionError(f"{spec.name}.predict returned an invalid {stage} mesh: {exc}") from None
                if registration:  # a body on the body's topology: its vertex centroid (robust to strays)
                    offset = float(np.linalg.norm(pred.vertices.mean(0) - frame.body.vertices.mean(0)))
                else:  # the surface's area-weighted centroid: a missing or extra hand moves it little
                    offset = float(np.linalg.norm(_surface_centroid(pred) - _surface_centroid(frame.clothed)))
                assert offset < 0.2, (f"{spec.name}: {stage} prediction for {frame.action}/{frame.index} is centred "
                                      f"{offset:.2f} m from the query's body; is the pose or translation applied?")
            if extraction is not None:
                _check_extraction(spec.name, first.extracted_mesh(query), extraction)
            again = _predicted_meshes(spec, first.predict(query), registration, n_vertices)
            assert all(np.array_equal(again[k].vertices, m.vertices) for k, m in meshes.items()), \
                f"{spec.name}.predict is not pure: the same query gave a different mesh the second time"
            other = _predicted_meshes(spec, second.predict(query), registration, n_vertices)
            assert all(np.array_equal(other[k].vertices, m.vertices) for k, m in meshes.items()), \
                f"{spec.name} is not deterministic: two instances with seed {seed} disagree"


def _predicted_meshes(spec, pred, registration: bool, n_vertices: int) -> dict:
    """A prediction as {stage: mesh}, asserting its type (a Mesh, or a Registration on the
    body topology for registration methods)."""
    from avatarbench.geometry import Mesh
    from avatarbench.methods.base import Registration

    if not registration:
        assert isinstance(pred, Mesh), f"{spec.name}.predict returned {type(pred).__name__}, not a Mesh"
        return {"mesh": pred}
    assert isinstance(pred, Registration), f"{spec.name}.predict returned {type(pred).__name__}, not a Registration"
    for stage, mesh in pred.stages.items():
        assert isinstance(mesh, Mesh), f"{spec.name}: stage {stage} is a {type(mesh).__name__}, not a Mesh"
        assert mesh.n_vertices == n_vertices, (f"{spec.name}: stage {stage} has {mesh.n_vertices} vertices, the body "
                                               f"topology {n_vertices}")
    return dict(pred.stages)


def _surface_centroid(mesh) -> np.ndarray:
    """(3,) the area-weighted mean of a mesh's face centroids, in metres: where its surface is,
    which a thin part the method misses (a hand, a forearm) barely moves, unlike its bounding
    box's centre."""
    areas = mesh.face_areas()
    return (mesh.triangles().mean(axis=1) * areas[:, None]).sum(axis=0) / max(float(areas.sum()), 1e-12)


def _check_extraction(name: str, mesh, params) -> None:
    """Assert that ``mesh`` (`Method.extracted_mesh`) lies on a lattice of ``params.spacing_cm``
    on every axis, within 1%."""
    from avatarbench.methods.nn.extraction import lattice_spacing

    measured = lattice_spacing(mesh.vertices) * 100.0
    assert np.allclose(measured, params.spacing_cm, rtol=0.01), (
        f"{name}: the extracted mesh's grid spacing is {np.round(measured, 4).tolist()} cm along x, y, z, not the "
        f"harness's spacing_cm={params.spacing_cm} on every axis; extract with spacing=params.spacing_m converted "
        "to the SDF's own units")
