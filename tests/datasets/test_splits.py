"""The split protocol every dataset shares, and the checks on a suite's dataset entry, on
hand-made frame lists (no data generated)."""
import pytest

from avatarbench.datasets.dataset import BUDGETS, FrameRef, SplitProtocol, check_budget
from avatarbench.datasets.errors import DatasetError
from avatarbench.datasets.registry import check_dataset_spec, open_dataset

PROTOCOL = SplitProtocol(("a", "b"), ("t",), ("walk", "squat"), ("kick",), interpolation_every=3,
                         interpolation_offset=1)
# the held-out subject: two fine-tuning sequences of 10 frames, one test sequence of 4
REFS = ([FrameRef("t", "coat", action, i) for action in ("walk", "squat") for i in range(10)]
        + [FrameRef("t", "coat", "kick", i) for i in range(4)])


def _indices(refs, action):
    return [r.index for r in refs if r.action == action]


def test_splits_and_budgets_select_the_frames_they_name():
    inter = PROTOCOL.select("t", REFS, "interpolation")
    assert _indices(inter, "walk") == [1, 4, 7] and _indices(inter, "kick") == []
    assert _indices(PROTOCOL.select("t", REFS, "extrapolation"), "kick") == [0, 1, 2, 3]
    pool = [0, 2, 3, 5, 6, 8, 9]  # the fine-tuning frames: not held out for interpolation
    assert _indices(PROTOCOL.select("t", REFS, "finetune", "all"), "walk") == pool
    assert _indices(PROTOCOL.select("t", REFS, "finetune", "every-2"), "walk") == pool[::2]
    assert _indices(PROTOCOL.select("t", REFS, "finetune", "every-5"), "squat") == [0, 8]  # pool[0], pool[5]
    assert PROTOCOL.select("t", REFS, "finetune", "one-per-sequence") == [FrameRef("t", "coat", "walk", 0),
                                                                         FrameRef("t", "coat", "squat", 0)]
    for budget in BUDGETS:  # every budget keeps a subset of the fine-tuning frames, never a test frame
        fit = set(PROTOCOL.select("t", REFS, "finetune", budget))
        assert fit and not fit & set(inter) and all(r.action != "kick" for r in fit)
    assert PROTOCOL.select("a", REFS, "all") == REFS
    with pytest.raises(DatasetError, match="training subject; only split 'train'"):
        PROTOCOL.select("a", REFS, "finetune")
    with pytest.raises(DatasetError, match="unknown split 'interp'"):
        PROTOCOL.select("t", REFS, "interp")
    assert check_budget("every-20") == "every-20"
    with pytest.raises(DatasetError, match="'one' is now named 'one-per-sequence'"):
        check_budget("one")


@pytest.mark.parametrize("change, message", [
    ({"test_actions": ("walk",)}, r"\['walk'\] are both fine-tuning and test actions"),
    ({"test_subjects": ("a",)}, r"\['a'\] are in more than one"),
    ({"interpolation_offset": 3}, "0 <= offset < every"),
    ({"interpolation_every": 1, "interpolation_offset": 0}, "every must be an integer >= 2"),
    ({"train_subjects": "ab"}, "train_subjects must be a list of names"),
    ({"test_subjects": ()}, "no test subjects"),
])
def test_a_split_that_would_leak_or_hold_nothing_is_refused(change, message):
    fields = {"train_subjects": ("a", "b"), "test_subjects": ("t",), "finetune_actions": ("walk", "squat"),
              "test_actions": ("kick",), "interpolation_every": 3, "interpolation_offset": 1, **change}
    with pytest.raises(DatasetError, match=message):
        SplitProtocol(**fields)


CAPE = {"name": "cape", "root": "cape", "smpl_model": "smpl.npz", "train_subjects": ["a"], "test_subjects": ["t"],
        "finetune_actions": ["walk"], "test_actions": ["kick"], "interpolation_every": 5}


@pytest.mark.parametrize("spec, message", [
    ({**CAPE, "train_subjects": "00032"}, "train_subjects must be a list, got '00032'"),
    ({**CAPE, "interpolation_every": "five"}, "interpolation_every must be an integer"),
    ({**CAPE, "smpl": "x"}, r"unknown key\(s\) \['smpl'\]"),
    ({k: v for k, v in CAPE.items() if k != "root"}, r"needs key\(s\) \['root'\]"),
    ({**CAPE, "smpl_models": ["m.pkl"]}, "smpl_models must be a path or a mapping"),
    ({**CAPE, "actions": ["walk"]}, "actions must be a mapping"),
    ({"name": "synthetic-cape", "seed": True}, "seed must be an integer"),
    ({"name": "capee"}, "unknown dataset 'capee'; datasets: synthetic-cape, cape"),
])
def test_a_dataset_entry_with_a_wrong_key_or_type_is_named(spec, message):
    with pytest.raises(DatasetError, match=message):
        check_dataset_spec(spec)


def test_cape_paths_expand_variables_and_name_an_unset_one_or_a_missing_folder(tmp_path, monkeypatch):
    monkeypatch.delenv("AVATARBENCH_TEST_UNSET", raising=False)
    with pytest.raises(DatasetError, match="environment variable not set"):
        open_dataset({**CAPE, "root": "$AVATARBENCH_TEST_UNSET/sequences"}, base_dir=tmp_path)
    monkeypatch.setenv("AVATARBENCH_TEST_ROOT", str(tmp_path / "elsewhere"))
    with pytest.raises(DatasetError, match=f"{tmp_path / 'elsewhere' / 'sequences'}: no such CAPE folder"):
        open_dataset({**CAPE, "root": "$AVATARBENCH_TEST_ROOT/sequences"}, base_dir=tmp_path)
    with pytest.raises(DatasetError, match=f"{tmp_path / 'cape'}: no such CAPE folder"):
        open_dataset(CAPE, base_dir=tmp_path)  # a relative root is the suite folder's
