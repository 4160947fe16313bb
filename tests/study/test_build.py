"""Building a perceptual study from a real results store: the HITs, the clips and the errors."""
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from avatarbench.datasets.errors import DatasetError
from avatarbench.datasets.preview import sequence_camera
from avatarbench.study.build import build_study, plan_study
from avatarbench.study.clips import SEPARATOR_GREY, SEPARATOR_PX, shade_meshes
from avatarbench.study.folder import GROUND_TRUTH, HIT_COLUMNS, Study, StudyError
from tests.study.conftest import BUILT_METHODS, BUILT_REFERENCE, BUILT_SIZE

REFERENCE = "nearest-frame"
SIZE = 96


def _decode(path: Path) -> list[np.ndarray]:
    import imageio_ffmpeg

    frames = imageio_ffmpeg.read_frames(str(path))
    meta = next(frames)
    w, h = meta["size"]
    return [np.frombuffer(b, np.uint8).reshape(h, w, 3) for b in frames]


def _stored(store: Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The store's runs and its scores rows with a stored mesh, read straight from Parquet."""
    runs = pd.concat([pd.read_parquet(p) for p in sorted((store / "runs").glob("*.parquet"))], ignore_index=True)
    scores = pd.concat([pd.read_parquet(p) for p in sorted((store / "scores").glob("*.parquet"))], ignore_index=True)
    return runs, scores[scores["mesh_sha256"].notna()]


def _expected_sequences(store: Path, method: str, budget: str = "all") -> dict[str, str]:
    """sequence label -> its frames ("1 4") as the store holds them for ``method``."""
    runs, scores = _stored(store)
    cell = runs[(runs["method"] == method) & (runs["budget"] == budget)]["cell"]
    assert len(cell) == 1
    rows = scores[scores["cell"] == cell.iloc[0]]
    out = {}
    for (split, subject, cloth, action), g in rows.groupby(["split", "subject", "cloth_type", "action"]):
        out[f"{split}/{subject}/{cloth}/{action}"] = " ".join(str(f) for f in sorted(set(g["frame"].astype(int))))
    return out


@pytest.fixture(scope="module")
def oracle_study(study_suite, study_store, tmp_path_factory) -> Study:
    """nearest-frame against gt-oracle and body-lbs, with catch trials (ground truth vs body-lbs)."""
    out = tmp_path_factory.mktemp("oracle-study") / "study"
    return build_study(study_suite, study_store, out, reference=REFERENCE, methods=["gt-oracle", "body-lbs"],
                       size=SIZE, progress=False)


def test_hits_pair_every_method_with_the_reference_once_per_sequence(oracle_study, study_store):
    hits = oracle_study.hits()
    assert list(hits.columns) == list(HIT_COLUMNS)
    expected = _expected_sequences(study_store, REFERENCE)
    assert len(expected) == 4  # the tiny suite: 3 interpolation sequences and 1 extrapolation sequence
    study = hits[hits["kind"] == "study"]
    pairs = Counter((s, frozenset((l, r))) for s, l, r in zip(study["sequence"], study["left_method"],
                                                              study["right_method"]))
    assert set(pairs) == {(s, frozenset((REFERENCE, m))) for s in expected for m in ("gt-oracle", "body-lbs")}
    assert set(pairs.values()) == {1}
    for _, h in hits.iterrows():
        assert h["frames"] == expected[h["sequence"]]
        assert h["sequence"] == f"{h['split']}/{h['subject']}/{h['cloth_type']}/{h['action']}"
        assert h["video"] == f"clips/{h['clip_id']}.mp4"
        assert len(h["clip_id"]) == 10 and not any(m in h["clip_id"] for m in ("body", "oracle", "nearest"))
    # the cells named are the runs' cells of each side's method at budget all
    runs, _ = _stored(study_store)
    cell_of = {m: runs[(runs["method"] == m) & (runs["budget"] == "all")]["cell"].iloc[0] for m in runs["method"]}
    for side in ("left", "right"):
        for m, c in zip(hits[f"{side}_method"], hits[f"{side}_cell"]):
            assert c == ("" if m == GROUND_TRUTH else cell_of[m])
    # sides balanced per method: the reference left on half the clips, right on the other half
    for m in ("gt-oracle", "body-lbs"):
        mine = study[(study["left_method"] == m) | (study["right_method"] == m)]
        assert (mine["left_method"] == REFERENCE).sum() == (mine["right_method"] == REFERENCE).sum() == 2
    info = oracle_study.info()
    assert info.reference == REFERENCE and info.methods == ("gt-oracle", "body-lbs") and info.size == SIZE
    assert info.results == str(study_store.resolve()) and info.results_commit == ",".join(
        sorted(set(runs["git_commit"].dropna())))
    assert info.budget == "all" and info.catch_method == "body-lbs" and info.created.endswith("+00:00")


def test_catch_trials_show_the_ground_truth_against_the_catch_method(oracle_study, study_suite, study_store):
    hits = oracle_study.hits()
    catch = hits[hits["kind"] == "catch"]
    assert len(catch) == 1  # 10% of 4 sequences, at least one
    h = catch.iloc[0]
    assert {h["left_method"], h["right_method"]} == {GROUND_TRUTH, "body-lbs"}
    assert (h["left_cell"] == "") == (h["left_method"] == GROUND_TRUTH)
    every = plan_study(study_suite, study_store, reference=REFERENCE, methods=["body-lbs"], catch_share=1.0,
                       size=SIZE).hits
    assert sorted(every.loc[every["kind"] == "catch", "sequence"]) == sorted(_expected_sequences(study_store,
                                                                                                 REFERENCE))
    none = plan_study(study_suite, study_store, reference=REFERENCE, methods=["body-lbs"], catch_method=None).hits
    assert set(none["kind"]) == {"study"}


def test_every_clip_decodes_with_the_sequence_frames_and_two_sides(oracle_study):
    for _, h in oracle_study.hits().iterrows():
        path = oracle_study.root / h["video"]
        assert path.is_file()
        frames = _decode(path)
        assert len(frames) == len(h["frames"].split())
        height, width = frames[0].shape[:2]
        side = (width - SEPARATOR_PX) // 2
        assert height == SIZE and 2 * side + SEPARATOR_PX == width
        strip = frames[0][:, side:side + SEPARATOR_PX].astype(float)
        assert np.abs(strip[:, 1:-1] - SEPARATOR_GREY).mean() < 12  # the separator sits in the middle
        for half in (frames[0][:, :side], frames[0][:, side + SEPARATOR_PX:]):
            assert (half.mean(axis=2) < 200).mean() > 0.03  # a body was drawn on each white side
    assert not list(oracle_study.clips_dir.glob(".*"))  # no partial files left behind


def _halves(frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    side = (frame.shape[1] - SEPARATOR_PX) // 2
    return frame[:, :side].astype(float), frame[:, side + SEPARATOR_PX:].astype(float)


def test_each_side_shows_its_own_method(oracle_study, study_store):
    """The left half of a clip is a render of the left method's stored mesh (not the right's),
    and a catch trial's ground-truth side looks like gt-oracle's side of the same sequence."""
    from avatarbench.datasets.dataset import FrameRef
    from avatarbench.datasets.registry import dataset_of_run
    from avatarbench.geometry import Mesh

    runs, _ = _stored(study_store)
    dataset = dataset_of_run(runs.iloc[0])
    hits = oracle_study.hits()
    distinct = 0
    for _, h in hits[hits["kind"] == "study"].iterrows():
        frames = [int(f) for f in h["frames"].split()]
        truth = [dataset.load(FrameRef(h["subject"], h["cloth_type"], h["action"], f)).clothed for f in frames]
        camera = sequence_camera(truth, SIZE)

        def render(cell):
            meshes = []
            for f in frames:
                with np.load(study_store / "meshes" / cell / f"{h['split']}-{h['action']}-{f:04d}.npz") as z:
                    meshes.append(Mesh(z["vertices"], z["faces"]))
            return [im.astype(float) for im in shade_meshes(meshes, camera)]

        left, right = render(h["left_cell"]), render(h["right_cell"])
        for decoded, a, b in zip(_decode(oracle_study.root / h["video"]), left, right):
            dl, dr = _halves(decoded)
            assert np.abs(dl - a).mean() < 3 and np.abs(dr - b).mean() < 3  # H.264 loses a little
            if np.abs(a - b).mean() > 2:  # the two methods look different here: the sides are not swapped
                assert np.abs(dl - b).mean() > 2 * np.abs(dl - a).mean()
                assert np.abs(dr - a).mean() > 2 * np.abs(dr - b).mean()
                distinct += 1
    assert distinct >= 8  # of the 18 frames of the 8 study clips
    catch = hits[hits["kind"] == "catch"].iloc[0]
    oracle = hits[(hits["sequence"] == catch["sequence"]) & ((hits["left_method"] == "gt-oracle")
                                                             | (hits["right_method"] == "gt-oracle"))].iloc[0]
    for c, o in zip(_decode(oracle_study.root / catch["video"]), _decode(oracle_study.root / oracle["video"])):
        truth_side = _halves(c)[0 if catch["left_method"] == GROUND_TRUTH else 1]
        oracle_side = _halves(o)[0 if oracle["left_method"] == "gt-oracle" else 1]
        other_side = _halves(c)[1 if catch["left_method"] == GROUND_TRUTH else 0]  # body-lbs
        assert np.abs(truth_side - oracle_side).mean() < 1.0
        assert np.abs(truth_side - other_side).mean() > 3 * np.abs(truth_side - oracle_side).mean() + 0.5


def test_sides_are_reproducible_for_a_seed_and_differ_across_seeds(built_study, study_suite, study_store):
    kwargs = dict(reference=BUILT_REFERENCE, methods=list(BUILT_METHODS), size=BUILT_SIZE)
    stored = pd.read_csv(built_study.hits_path, dtype=str, keep_default_na=False)
    again = plan_study(study_suite, study_store, **kwargs).hits
    pd.testing.assert_frame_equal(stored, again)
    sides = set()
    for seed in range(8):
        plan = plan_study(study_suite, study_store, seed=seed, **kwargs).hits
        study = plan[plan["kind"] == "study"]
        sides.add(tuple(sorted(zip(study["sequence"], study["left_method"]))))
        if seed:
            assert not set(plan["clip_id"]) & set(stored["clip_id"])  # another seed, other names
    assert len(sides) >= 3  # 6 ways to put the reference left on 2 of 4 sequences


def test_defaults_compare_every_ranked_method_at_the_largest_budget(study_suite, study_store):
    plan = plan_study(study_suite, study_store, reference=REFERENCE)
    assert plan.info.methods == ("body-lbs",)  # gt-oracle reads the ground truth: never ranked, never compared
    assert plan.info.budget == "all" and plan.info.fps > 0
    runs, _ = _stored(study_store)
    small = plan_study(study_suite, study_store, reference=REFERENCE, budget="one-per-sequence").hits
    cells = set(runs.loc[runs["budget"] == "one-per-sequence", "cell"])
    assert {c for c in small["left_cell"].tolist() + small["right_cell"].tolist() if c} <= cells
    two = plan_study(study_suite, study_store, reference=REFERENCE, max_sequences=2).hits
    assert two["sequence"].nunique() == 2
    assert set(two["sequence"]) <= set(_expected_sequences(study_store, REFERENCE))


def test_unknown_reference_or_method_is_refused(study_suite, study_store, tmp_path):
    with pytest.raises(StudyError, match="reference 'metaavatar' is not a method of suite 'tiny'"):
        build_study(study_suite, study_store, tmp_path / "s", progress=False)
    with pytest.raises(StudyError, match="method 'lvd'"):
        plan_study(study_suite, study_store, reference=REFERENCE, methods=["lvd"])
    with pytest.raises(StudyError, match="budget 'every-5'"):
        plan_study(study_suite, study_store, reference=REFERENCE, budget="every-5")
    assert not (tmp_path / "s").exists()
    twice = tmp_path / "twice.yaml"  # two entries of one method: which one would the clips show?
    twice.write_text(study_suite.read_text().replace("methods: [", "methods: [{name: body-lbs, label: lbs-2, "
                                                                   "params: {}, preset: paper}, ", 1))
    with pytest.raises(StudyError, match="lists body-lbs more than once"):
        plan_study(twice, study_store, reference=REFERENCE)


def test_a_folder_holding_another_study_is_refused_and_the_same_study_reuses_its_clips(
        built_study, study_suite, study_store, tmp_path):
    kwargs = dict(reference=BUILT_REFERENCE, methods=list(BUILT_METHODS), size=BUILT_SIZE, progress=False)
    clips = sorted(built_study.clips_dir.glob("*.mp4"))
    stamps = {p.name: p.stat().st_mtime_ns for p in clips}
    created = built_study.info().created
    again = build_study(study_suite, study_store, built_study.root, **kwargs)
    assert {p.name: p.stat().st_mtime_ns for p in sorted(again.clips_dir.glob("*.mp4"))} == stamps
    assert again.info().created == created
    clips[0].unlink()
    build_study(study_suite, study_store, built_study.root, **kwargs)
    assert clips[0].is_file() and len(_decode(clips[0])) > 0  # only the missing clip was rendered again
    assert all(p.stat().st_mtime_ns == stamps[p.name] for p in clips[1:])
    with pytest.raises(StudyError, match="different study .*seed"):
        build_study(study_suite, study_store, built_study.root, **{**kwargs, "seed": 1})
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(StudyError, match="not empty and not a study folder"):
        build_study(study_suite, study_store, other, **kwargs)


def _store_copy(store: Path, tmp_path: Path) -> tuple[Path, pd.DataFrame]:
    copy = tmp_path / "results"
    shutil.copytree(store, copy, symlinks=True)
    runs, _ = _stored(copy)
    return copy, runs


def test_missing_cells_and_meshes_are_named(study_suite, study_store, tmp_path, capsys):
    copy, runs = _store_copy(study_store, tmp_path)
    body = runs[(runs["method"] == "body-lbs") & (runs["budget"] == "all")]["cell"].iloc[0]
    mesh = next(p for p in sorted((copy / "meshes" / body).glob("interpolation-walk-*.npz")))
    mesh.unlink()
    frame = int(mesh.stem.rsplit("-", 1)[1])
    with pytest.raises(StudyError, match=rf"cell {body} \(body-lbs\).*interpolation walk #{frame}"):
        build_study(study_suite, copy, tmp_path / "s1", reference=REFERENCE, methods=["body-lbs"], size=64,
                    progress=False)
    (copy / "runs" / f"{body}.parquet").unlink()
    with pytest.raises(StudyError, match="body-lbs has no stored ok cell for subject02/coat .*which sequence"):
        plan_study(study_suite, copy, reference=REFERENCE, methods=["body-lbs"])
    plan = plan_study(study_suite, copy, reference=REFERENCE, methods=["gt-oracle"])
    assert set(plan.hits["kind"]) == {"study"} and plan.info.catch_method is None
    assert any("catch method 'body-lbs'" in w for w in plan.warnings)
    build_study(study_suite, copy, tmp_path / "s2", reference=REFERENCE, methods=["gt-oracle"], size=64,
                progress=False)
    assert "warning: catch method 'body-lbs'" in capsys.readouterr().err
    ref = runs[(runs["method"] == REFERENCE) & (runs["budget"] == "all")]["cell"].iloc[0]
    (copy / "runs" / f"{ref}.parquet").unlink()
    with pytest.raises(StudyError, match="no stored ok cells of the reference 'nearest-frame'"):
        plan_study(study_suite, copy, reference=REFERENCE)


def test_write_mp4_round_trips_frames_and_refuses_odd_sizes(tmp_path):
    from avatarbench.datasets.preview import write_mp4
    from avatarbench.study.clips import side_by_side

    images = []
    for k in range(5):  # a dark square moving right on white, one side mirrored
        left = np.full((32, 16, 3), 255, np.uint8)
        left[8:20, 2 + 2 * k:8 + 2 * k] = 30
        images.append(side_by_side(left, left[:, ::-1]))
    out = write_mp4(tmp_path / "clip.mp4", images, fps=5)
    decoded = _decode(out)
    assert len(decoded) == 5 and decoded[0].shape == (32, 16 + SEPARATOR_PX + 16, 3)
    centres = []
    for got, sent in zip(decoded, images):
        assert np.abs(got.astype(float) - sent).mean() < 8
        dark = got[:, :16].mean(axis=2) < 128
        centres.append(np.nonzero(dark)[1].mean())
    assert np.all(np.diff(centres) > 1)  # the frames came back in order: the square moves right
    assert [p.name for p in tmp_path.iterdir()] == ["clip.mp4"]  # the temporary file was renamed
    with pytest.raises(DatasetError, match="even sizes"):
        write_mp4(tmp_path / "odd.mp4", [np.zeros((31, 16, 3), np.uint8)], fps=5)
    assert not (tmp_path / "odd.mp4").exists()


def test_sequence_videos_show_each_method_alone(study_suite, study_store, tmp_path):
    """``sequence_videos``: one video per method and sequence; gt-oracle predicts the ground
    truth, so its own video matches a render of the ground-truth meshes from the clip camera."""
    from avatarbench.datasets.dataset import FrameRef
    from avatarbench.datasets.synthetic import SyntheticCape

    study = build_study(study_suite, study_store, tmp_path / "s", reference=REFERENCE, methods=["gt-oracle"],
                        catch_method=None, size=SIZE, progress=False, sequence_videos=True)
    hits = study.hits()
    dataset = SyntheticCape(pd.read_parquet(next((study_store / "runs").glob("*.parquet")))["dataset_path"].iloc[0])
    for _, h in hits.iterrows():
        name = h["sequence"].replace("/", "-") + ".mp4"
        frames = [int(f) for f in h["frames"].split()]
        for method in (REFERENCE, "gt-oracle"):
            assert len(_decode(study.root / "videos" / method / name)) == len(frames)
        truth = [dataset.load(FrameRef(h["subject"], h["cloth_type"], h["action"], f)).clothed for f in frames]
        expected = shade_meshes(truth, sequence_camera(truth, SIZE))
        decoded = _decode(study.root / "videos" / "gt-oracle" / name)
        assert decoded[0].shape == expected[0].shape
        assert np.mean([np.abs(d.astype(float) - e).mean() for d, e in zip(decoded, expected)]) < 6
