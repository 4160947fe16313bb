"""A tiny suite and a third-party method package installed through a real entry point."""
import sys
import textwrap
from pathlib import Path

import pytest

TINY_SUITE = """
name: tiny
description: smoke suite on tiny data, for tests
dataset: {name: synthetic-cape, preset: smoke, seed: 0, overrides: {frames_per_action: 5, interpolation_every: 3, interpolation_offset: 1, garments: layer}}
protocol: metaavatar-cape-v1
methods: [%s]
budgets: [all, one-per-sequence]
seeds: [0]
eval_splits: [interpolation, extrapolation]
tables:
  - {name: main, title: Tiny, rows: method, columns: split, metrics: [chamfer_cm, iou], where: {budget: all}}
"""


def write_suite(folder: Path, methods: list[str]) -> Path:
    path = folder / "tiny.yaml"
    path.write_text(TINY_SUITE % ", ".join(f"{{name: {m}}}" for m in methods))
    return path


PLUGIN = '''
from avatarbench.methods.body_lbs import BodyLBS
from avatarbench.methods.base import Method, MethodSpec
from avatarbench.methods.params import inference, parameters


class ShiftedBody(BodyLBS):
    """A third-party method: the body moved 1 cm up."""

    spec = MethodSpec(name="shifted-body", title="Body shifted 1 cm", status="partial")

    def predict(self, query):
        mesh = super().predict(query)
        return mesh.with_vertices(mesh.vertices + [0.0, 0.01, 0.0])


class MeanOffset(BodyLBS):
    """Learns across training subjects (prepare): the mean clothing thickness; wears it."""

    spec = MethodSpec(name="mean-offset", title="Body plus the training subjects' mean clothing offset")

    def prepare(self, train):
        import os

        import numpy as np

        offsets = [np.linalg.norm(f.canonical.vertices - s.body.rest_vertices(s.shape)[0].numpy(), axis=1).mean()
                   for s in train.subjects for f in s.frames]
        self.offset = float(np.mean(offsets))
        with open(os.environ["ABPLUGIN_PREPARE_LOG"], "a") as fh:
            fh.write(f"{len(train.subjects)} {len(offsets)}\\n")

    def prepared_state(self):
        return {"offset": self.offset}

    def load_prepared_state(self, state):
        self.offset = state["offset"]

    def predict(self, query):
        mesh = super().predict(query)
        return mesh.with_vertices(mesh.vertices + self.offset * mesh.vertex_normals())


class Recorder(BodyLBS):
    """Logs every frame the harness hands to prepare and fit (subject, cloth type, action, index)."""

    spec = MethodSpec(name="recorder", title="Body; records the frames it is given")

    def _log(self, stage, subjects):
        import json
        import os

        with open(os.environ["ABPLUGIN_FRAME_LOG"], "a") as fh:
            for s in subjects:
                for f in s.frames:
                    fh.write(json.dumps([stage, f.subject, f.cloth_type, f.action, f.index]) + "\\n")

    def prepare(self, train):
        self._log("prepare", train.subjects)

    def prepared_state(self):
        return {}

    def load_prepared_state(self, state):
        pass

    def fit(self, subject):
        self._log("fit", [subject])
        super().fit(subject)


@parameters
class ShiftParameters:
    shift_cm: float = inference(1.0)  # how far up the body moves


class ShiftBy(BodyLBS):
    """The body moved ``shift_cm`` up: a method whose parameter changes its numbers."""

    spec = MethodSpec(name="shift-by", title="Body shifted by a parameter", fits_on="body",
                      presets={"smoke": {}, "paper": {}})
    Parameters = ShiftParameters

    def predict(self, query):
        mesh = super().predict(query)
        return mesh.with_vertices(mesh.vertices + [0.0, self.params.shift_cm / 100, 0.0])


@parameters
class NaNParameters:
    every: int = inference(1)  # every how-many-th prediction has NaN coordinates


class NaNBody(BodyLBS):
    """The body, with NaN coordinates in every ``every``-th prediction (counted per instance)."""

    spec = MethodSpec(name="nan-body", title="Body with NaN predictions", fits_on="body")
    Parameters = NaNParameters

    def predict(self, query):
        import numpy as np

        self.calls = getattr(self, "calls", 0) + 1
        mesh = super().predict(query)
        if self.calls % self.params.every == 0:
            return mesh.with_vertices(np.full_like(mesh.vertices, np.nan))
        return mesh


class Broken(Method):
    spec = MethodSpec(name="broken", title="Always fails")

    def fit(self, subject):
        raise RuntimeError("this method is broken on purpose")

    def predict(self, query):
        raise RuntimeError("unreachable")
'''


@pytest.fixture(scope="session")
def plugin_path(tmp_path_factory):
    """A folder holding a module and its dist-info with entry points, like a pip install."""
    root = tmp_path_factory.mktemp("plugin")
    (root / "abplugin.py").write_text(PLUGIN)
    info = root / "abplugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: abplugin\nVersion: 0.1\n")
    (info / "top_level.txt").write_text("abplugin\n")
    (info / "entry_points.txt").write_text(textwrap.dedent("""
        [avatarbench.methods]
        shifted-body = abplugin:ShiftedBody
        broken = abplugin:Broken
        mean-offset = abplugin:MeanOffset
        recorder = abplugin:Recorder
        shift-by = abplugin:ShiftBy
        nan-body = abplugin:NaNBody
    """))
    sys.path.insert(0, str(root))
    yield root
    sys.path.remove(str(root))
