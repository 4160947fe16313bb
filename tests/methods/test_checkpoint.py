"""Weights-only, hash-checked checkpoints (`avatarbench.methods.checkpoint`)."""
import hashlib
import io
import pathlib
from collections import OrderedDict

import numpy as np
import pytest
import torch

from avatarbench.methods.checkpoint import (CheckpointError, CheckpointWarning, check_weights_only, digest_path,
                                            load_checkpoint, save_checkpoint, state_from_bytes)

STATE = {"model": OrderedDict(weight=torch.arange(6.0).reshape(2, 3), bias=torch.zeros(2)),
         "faces": torch.tensor([[0, 1, 2]]), "losses": [0.5, 0.25], "steps": 3, "name": "net", "none": None}


class Trap:
    """Unpickling this touches a file: a stand-in for a checkpoint that runs code."""

    def __init__(self, marker: pathlib.Path):
        self.marker = marker

    def __reduce__(self):
        return pathlib.Path.touch, (self.marker,)


def _trap_bytes(marker: pathlib.Path) -> bytes:
    buf = io.BytesIO()
    torch.save({"model": STATE["model"], "hook": Trap(marker)}, buf)
    return buf.getvalue()


def _assert_same(a, b):
    assert a.keys() == b.keys()
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key])
    assert torch.equal(a["faces"], b["faces"])
    assert (a["losses"], a["steps"], a["name"], a["none"]) == (b["losses"], b["steps"], b["name"], b["none"])


def test_round_trip_writes_the_files_sha256_beside_it(tmp_path):
    path = tmp_path / "m.pt"
    digest = save_checkpoint(path, STATE)
    assert digest_path(path).read_text().strip() == digest == hashlib.sha256(path.read_bytes()).hexdigest()
    _assert_same(load_checkpoint(path), STATE)
    assert load_checkpoint(tmp_path / "absent.pt") is None  # nothing there: no warning, nothing to load


@pytest.mark.parametrize("bad, where", [
    ({"faces": np.zeros((1, 3), dtype=np.int64)}, "state['faces']"),
    ({"nets": [{"w": torch.ones(1)}, {"hook": print}]}, "state['nets'][1]['hook']"),
    ({"model": torch.nn.Linear(2, 2)}, "state['model']"),
    # a subclass of float that pickles as a numpy scalar, which the weights-only loader refuses
    ({"losses": [0.5, np.float64(0.25)]}, "state['losses'][1]"),
])
def test_a_state_that_is_not_weights_only_is_refused_when_saved_naming_its_key(tmp_path, bad, where):
    with pytest.raises(CheckpointError) as err:
        save_checkpoint(tmp_path / "m.pt", bad)
    assert str(err.value).startswith(where)
    assert not any(tmp_path.iterdir())  # nothing written, not even the digest
    check_weights_only(STATE)  # the good state passes


def test_a_pickled_callable_is_refused_without_running_it(tmp_path):
    marker = tmp_path / "ran"
    data = _trap_bytes(marker)
    torch.load(io.BytesIO(data), weights_only=False)  # the trap works: a full unpickle runs it
    assert marker.exists()
    marker.unlink()
    with pytest.raises(CheckpointError, match="weights-only loader"):
        state_from_bytes(data)
    # even with a matching digest (someone who can write both files), it is a warning, not a load
    path = tmp_path / "m.pt"
    path.write_bytes(data)
    digest_path(path).write_text(hashlib.sha256(data).hexdigest())
    with pytest.warns(CheckpointWarning, match="refused by the weights-only loader"):
        assert load_checkpoint(path) is None
    assert not marker.exists()


def test_truncated_replaced_and_undigested_files_are_not_loaded(tmp_path):
    path = tmp_path / "m.pt"
    save_checkpoint(path, STATE)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.warns(CheckpointWarning, match="does not match its recorded sha256"):
        assert load_checkpoint(path) is None
    other = tmp_path / "other.pt"
    save_checkpoint(other, {**STATE, "steps": 4})
    path.write_bytes(other.read_bytes())  # a valid checkpoint, but not the one recorded
    with pytest.warns(CheckpointWarning, match="does not match its recorded sha256"):
        assert load_checkpoint(path) is None
    digest_path(path).unlink()
    with pytest.warns(CheckpointWarning, match="has no m.pt.sha256"):
        assert load_checkpoint(path) is None
    save_checkpoint(path, STATE)  # writing again repairs both files
    _assert_same(load_checkpoint(path), STATE)
