"""A prediction the protocol cannot score is a failed frame whose rows carry the reason."""
import numpy as np

from avatarbench.benchmarks.tasks import SCORE_COLUMNS, protocol_rows
from avatarbench.datasets.frame import Frame
from avatarbench.geometry import Mesh, icosphere
from avatarbench.metrics.protocols import get_protocol

COORDS = {"method": "m", "subject": "s", "cloth_type": "c", "budget": "all", "seed": 0, "split": "interpolation",
          "stage": "", "iteration": -1, "view": -1, "action": "walk", "frame": 0}


def _frame(surface: Mesh) -> Frame:
    identity = np.tile(np.eye(4), (24, 1, 1))
    return Frame("s", "c", "walk", 0, surface, surface, surface, np.zeros((24, 3)), np.zeros(3), identity,
                 np.zeros((24, 3)))


def test_an_unscorable_prediction_is_a_failed_frame_with_its_reason():
    gt = icosphere(0.3, 2)
    protocol = get_protocol("lvd-v1")
    nan = gt.with_vertices(np.where(np.arange(gt.n_vertices)[:, None] == 5, np.inf, gt.vertices))
    cases = [(None, "prediction is empty"), (Mesh(np.zeros((0, 3)), np.zeros((0, 3), int)), "prediction is empty"),
             (nan, "NaN or inf coordinates"), (Mesh(gt.vertices, np.zeros((0, 3), int)), "point cloud")]
    for prediction, reason in cases:
        rows = protocol_rows(COORDS, protocol, prediction, _frame(gt), seed=0)
        assert len(rows) == len(protocol.metrics) and {r["frame_status"] for r in rows} == {"failed"}
        assert all(reason in r["frame_error"] for r in rows), (reason, rows[0]["frame_error"])
    raised = protocol_rows(COORDS, protocol, None, _frame(gt), seed=0, error="RuntimeError: out of memory")
    assert {r["frame_error"] for r in raised} == {"RuntimeError: out of memory"}
    scored = protocol_rows(COORDS, protocol, gt, _frame(gt), seed=0)
    assert {r["frame_status"] for r in scored} == {"ok"} and all(r["frame_error"] is None for r in scored)
    assert set(scored[0]) == set(SCORE_COLUMNS)  # the rows the store writes, the reason among them
