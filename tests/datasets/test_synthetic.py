import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from avatarbench.datasets.actions import ACTIONS, JOINT_LIMITS_DEG, action_poses
from avatarbench.datasets.anny_body import AnnyBody
from avatarbench.datasets.cloth import CLOTH_TYPES, MAX_OFFSET, MIN_OFFSET, ClothLayer
from avatarbench.datasets.errors import DatasetError
from avatarbench.datasets.render import Camera, depth_frame, rasterize, raycast, render_depth
from avatarbench.datasets.skeleton import SMPL_PART_NAMES, part_index
from avatarbench.datasets.synthetic import SyntheticCape, synthesize
from avatarbench.geometry import Mesh, icosphere
from avatarbench.metrics.distances import point_to_surface

pytestmark = pytest.mark.slow  # runs real pipelines end to end; `pytest -m "not slow"` skips it

# smoke's subjects and cloth types with short motions, simulated: about half a minute
TINY = {"frames_per_action": 6, "interpolation_every": 3, "interpolation_offset": 1,
        "actions": ("walk", "run", "jumping_jacks"), "finetune_actions": ("walk", "jumping_jacks")}
LAYER = {**TINY, "garments": "layer"}  # the static layer: seconds


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = synthesize("smoke", seed=0, data_dir=tmp_path_factory.mktemp("data"), overrides=TINY, progress=False)
    return SyntheticCape(path)


@pytest.fixture(scope="module")
def body():
    return AnnyBody()


@pytest.fixture(scope="module")
def rest(body):
    v, j = body.rest_state(body.default_shape())
    v = v[0].numpy()
    return v, j[0].numpy(), Mesh(v, body.faces).vertex_normals()


def test_frames_are_watertight_registered_and_consistent(dataset):
    refs = list(dataset.frame_refs())
    assert len(refs) == 3 * 3 * 6 - dataset.manifest["dropped_frames"]
    assert dataset.manifest["dropped_frames"] <= 0.2 * 3 * 3 * 6
    weights = torch.as_tensor(dataset.skinning_weights)
    from avatarbench.datasets.lbs import skin

    for ref in refs:
        f = dataset.load(ref)
        assert f.clothed.validate().is_watertight
        assert f.clothed.n_vertices == f.body.n_vertices == f.canonical.n_vertices == 1229
        np.testing.assert_array_equal(f.clothed.faces, dataset.faces)
        # the clothed frame is the canonical clothed mesh posed by the stored bone transforms
        posed = skin(torch.tensor(f.canonical.vertices)[None], weights, torch.tensor(f.bone_transforms)[None])[0]
        np.testing.assert_allclose(posed.numpy(), f.clothed.vertices, atol=1e-5)
    stats = dataset.manifest["frames"]["subject00"]
    assert all("self_intersecting_vertices" in s for seq in stats.values() for st in seq.values() for s in st)


def test_clothing_offset_is_3_to_30_mm_where_clothed_and_zero_elsewhere(body, rest):
    v, joints, normals = rest
    zero = np.zeros((24, 3))
    for cloth in CLOTH_TYPES:
        layer = ClothLayer(cloth, v, normals, joints, body.skinning_weights, body.faces, seed=1)
        offset = np.linalg.norm(layer.displacement(zero), axis=1)
        covered, bare = layer.coverage >= 0.99, layer.coverage == 0
        assert covered.sum() > 200, cloth
        assert offset[covered].min() >= MIN_OFFSET - 1e-12 and offset[covered].max() <= MAX_OFFSET + 1e-12, cloth
        assert offset[bare].max() == 0.0, cloth
        head = body.skinning_weights.argmax(axis=1) == part_index("head")
        assert offset[head].max() == 0.0  # no garment covers the head
    long, short = (ClothLayer(c, v, normals, joints, body.skinning_weights, body.faces) for c in ("longlong", "shortshort"))
    forearm = body.skinning_weights.argmax(axis=1) == part_index("left_elbow")
    assert long.coverage[forearm].mean() > 0.9 and short.coverage[forearm].mean() < 0.1


def test_wrinkles_follow_the_bend_on_the_compressed_side(body, rest):
    v, joints, normals = rest
    layer = ClothLayer("longlong", v, normals, joints, body.skinning_weights, body.faces)
    knee = part_index("left_knee")
    heights = []
    for deg in (0, 45, 90):
        rot = np.zeros((24, 3))
        rot[knee, 0] = np.deg2rad(deg)
        heights.append(layer.wrinkles(rot))
    assert heights[0].max() == 0.0
    assert 0 < heights[1].max() < heights[2].max()
    assert 0.005 < heights[2].max() < 0.025  # visible: about 1-2 cm at a 90 degree knee
    near = np.linalg.norm(v - joints[knee], axis=1) < 0.12
    behind = near & (normals[:, 2] < -0.3)  # the back of the knee is compressed in flexion
    front = near & (normals[:, 2] > 0.3)
    assert heights[2][behind].mean() > 5 * heights[2][front].mean()


def test_actions_stay_within_joint_limits(rest):
    _, joints, _ = rest
    assert len(ACTIONS) >= 8
    limits = np.deg2rad([JOINT_LIMITS_DEG[p] for p in SMPL_PART_NAMES])
    for action in ACTIONS:
        rot, transl = action_poses(action, 12, joints)
        assert rot.shape == (12, 24, 3) and transl.shape == (12, 3)
        assert np.isfinite(rot).all()
        assert (np.linalg.norm(rot, axis=2) <= limits + 1e-9).all(), action
        assert np.abs(rot).max() > np.deg2rad(10), f"{action} barely moves"
    with pytest.raises(KeyError, match="unknown action 'moonwalk'"):
        action_poses("moonwalk", 3, joints)


def test_generation_is_deterministic_across_processes_and_reused(dataset, tmp_path):
    """`data synth` in a new process (with `--set` overrides) writes the module's data bit for
    bit; a second call reuses it; `data info`, `preview`, `stats` and `clip` read it."""
    sets = [arg for k, v in TINY.items() for arg in ("--set", f"{k}={json.dumps(v)}")]
    r = subprocess.run([sys.executable, "-m", "avatarbench.cli", "data", "synth", "--data-dir", str(tmp_path), "--quiet",
                        *sets], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "Warp" not in r.stderr  # Anny's skinning kernels initialise Warp; a CPU run stays quiet
    folder = r.stdout.strip().splitlines()[-1]
    again = SyntheticCape(folder)
    assert again.manifest["content_sha256"] == dataset.manifest["content_sha256"]
    ref = next(dataset.frame_refs())
    np.testing.assert_array_equal(again.load(ref).clothed.vertices, dataset.load(ref).clothed.vertices)
    stamp = (again.path / "manifest.json").stat().st_mtime_ns
    assert synthesize("smoke", seed=0, data_dir=tmp_path, overrides=TINY, progress=False) == again.path
    assert (again.path / "manifest.json").stat().st_mtime_ns == stamp  # reused, not rewritten
    layered = synthesize("smoke", seed=0, data_dir=tmp_path, overrides=LAYER, progress=False)
    other = synthesize("smoke", seed=1, data_dir=tmp_path, overrides=LAYER, progress=False)
    assert len({again.path, layered, other}) == 3
    assert SyntheticCape(other).manifest["content_sha256"] != SyntheticCape(layered).manifest["content_sha256"]
    assert not list((tmp_path / "synthetic-cape").glob(".*partial*"))
    _check_info_and_preview(folder, tmp_path)
    _check_stats_against_a_direct_computation(again, folder)
    _check_clip(again, folder, tmp_path)


def test_a_dataset_of_another_version_is_not_overwritten(tmp_path):
    path = synthesize("smoke", seed=0, data_dir=tmp_path, overrides=LAYER, progress=False)
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["version"] = "something-else"
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="holds version something-else"):
        synthesize("smoke", seed=0, data_dir=tmp_path, overrides=LAYER, progress=False)


def test_splits_follow_metaavatar(dataset):
    sp = dataset.splits
    test = sp["test_subjects"][0]
    fine = dataset.split_frames(test, "finetune")
    inter = dataset.split_frames(test, "interpolation")
    extra = dataset.split_frames(test, "extrapolation")
    assert fine and inter and extra
    assert not set(fine) & set(inter)
    assert {r.action for r in extra} == set(sp["test_actions"]) and not {r.action for r in extra} & set(sp["finetune_actions"])
    assert all(r.index % 3 == 1 for r in inter)
    assert all(r.index % 3 != 1 for r in fine)
    assert dataset.split_frames(test, "finetune", budget="all") == fine
    assert len(dataset.split_frames(test, "finetune", budget="every-2")) < len(fine)
    one = dataset.split_frames(test, "finetune", budget="one-per-sequence")
    assert len(one) == len({(r.cloth_type, r.action) for r in fine})
    with pytest.raises(DatasetError, match="training subject"):
        dataset.split_frames(sp["train_subjects"][0], "finetune")
    with pytest.raises(DatasetError, match="unknown data budget 3"):
        dataset.split_frames(test, "finetune", budget=3)
    with pytest.raises(DatasetError, match="'1' is now named 'all'"):
        dataset.split_frames(test, "finetune", budget=1)


def test_depth_points_lie_on_the_visible_surface(dataset):
    frame = dataset.load(next(dataset.frame_refs()))
    mesh = frame.clothed
    for yaw in (0.0, 45.0, 90.0):
        cam = Camera(yaw_deg=yaw, target=tuple(mesh.bounds().mean(axis=0)))
        points, normals = depth_frame(mesh, cam, n_points=5000, seed=0)
        assert points.shape == (5000, 3) and normals.shape == (5000, 3)
        assert point_to_surface(points, mesh).max() < 1e-5
        to_camera = cam.cam_to_world[:3, 3] - points
        assert (np.einsum("ij,ij->i", normals, to_camera) > 0).mean() > 0.99  # front-facing hits
    image = raycast(mesh, Camera(target=tuple(mesh.bounds().mean(axis=0))))
    assert image.depth.shape == (250, 250)
    hit = image.depth > 0
    assert 2.0 < image.depth[hit].min() < image.depth[hit].max() < 4.0
    assert abs(np.median(image.depth[hit]) - 3.0) < 0.2  # the body is 3 m away


@pytest.mark.parametrize("yaw", [0.0, 45.0, 200.0])
def test_rasteriser_matches_embree_ray_casting(dataset, yaw):
    mesh = dataset.load(next(dataset.frame_refs())).clothed
    cam = Camera(yaw_deg=yaw, target=tuple(mesh.bounds().mean(axis=0)))
    ref, ours = raycast(mesh, cam), rasterize(mesh, cam)
    np.testing.assert_array_equal(ref.face >= 0, ours.face >= 0)  # same silhouette, pixel for pixel
    both = ref.face >= 0
    assert (ref.face[both] == ours.face[both]).mean() > 0.995  # only ties on shared edges differ
    assert np.abs(ref.depth[both] - ours.depth[both]).max() < 1e-4  # embree is float32


def test_rasterised_sphere_depth_is_analytic():
    sphere = icosphere(radius=0.5, subdivisions=6)
    cam = Camera(distance=3.0)
    image = render_depth(sphere, cam)
    hit = image.depth > 0
    # silhouette: the tangent cone of half-angle asin(r / d) (the mesh is inscribed: a hair smaller)
    radius_px = cam.focal * np.tan(np.arcsin(0.5 / 3.0))
    assert abs(np.sqrt(hit.sum() / np.pi) - radius_px) < 1.0
    assert abs(image.depth[125, 125] - 2.5) < 1e-3  # the nearest point, 3 m - r
    with pytest.raises(ValueError, match="unknown renderer 'opengl'"):
        render_depth(sphere, cam, "opengl")


def test_bad_dataset_folders_give_clear_errors(tmp_path, dataset):
    with pytest.raises(DatasetError, match="no manifest.json"):
        SyntheticCape(tmp_path)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(DatasetError, match="corrupt manifest"):
        SyntheticCape(tmp_path)
    r = subprocess.run([sys.executable, "-m", "avatarbench.cli", "data", "info", str(tmp_path / "nowhere")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "no manifest.json" in r.stderr
    with pytest.raises(DatasetError, match="unknown preset 'huge'"):
        synthesize("huge", data_dir=tmp_path)
    with pytest.raises(DatasetError, match="unknown preset field"):
        synthesize("smoke", data_dir=tmp_path, overrides={"n_subjects": 3})


def _check_info_and_preview(folder, tmp_path):
    info = subprocess.run([sys.executable, "-m", "avatarbench.cli", "data", "info", folder], capture_output=True, text=True)
    assert info.returncode == 0 and "synthetic-cape smoke" in info.stdout and "subject02 (test)" in info.stdout
    assert "Warp" not in info.stderr
    out = tmp_path / "grid.png"
    prev = subprocess.run([sys.executable, "-m", "avatarbench.cli", "data", "preview", folder, "--out", str(out), "--frames", "3"],
                          capture_output=True, text=True, timeout=300)
    assert prev.returncode == 0, prev.stderr
    from PIL import Image

    img = np.asarray(Image.open(out))
    assert img.shape == (2 * 240 + 8 + 240, 6 * 160, 3)  # 3 columns above, a strip of 6 frames below
    assert (img < 250).any(axis=2).mean() > 0.05  # bodies were drawn, not a blank image


def _check_stats_against_a_direct_computation(data, folder):
    """`data stats` (stored in the manifest at generation) against the `nearest-frame` and
    `body-lbs` adapters scored by `evaluate` under metaavatar-cape-v1, and offsets from the frames."""
    from avatarbench.datasets.cloth import LOOSE_CLOTH_TYPES
    from avatarbench.methods.base import AvatarQuery, SubjectData
    from avatarbench.methods.nearest_frame import NearestFrame
    from avatarbench.metrics import evaluate

    r = subprocess.run([sys.executable, "-m", "avatarbench.cli", "data", "stats", folder, "--json", "--recompute",
                        "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    stats = json.loads(r.stdout)
    assert stats == data.manifest["stats"]  # recomputed = stored at generation
    rows = {(row["cloth_type"], row["split"]): row for row in stats["rows"]}
    test = data.splits["test_subjects"][0]
    cloth = data.subject(test)["cloth_types"][0]
    assert cloth in LOOSE_CLOTH_TYPES  # smoke's held-out subject wears a loose garment
    weights = data.skinning_weights
    method = NearestFrame()
    fit = [data.load(x) for x in data.split_frames(test, "finetune")]
    method.fit(SubjectData(test, cloth, None, None, weights, data.faces, tuple(fit)))
    for split in ("interpolation", "extrapolation"):
        nearest, body = [], []
        for ref in data.split_frames(test, split):
            f = data.load(ref)
            pred = method.predict(AvatarQuery.of_frame(f))
            nearest.append(evaluate(pred, f.clothed, "metaavatar-cape-v1", gt_part_weights=weights)["chamfer_cm"])
            body.append(evaluate(f.body, f.clothed, "metaavatar-cape-v1", gt_part_weights=weights)["chamfer_cm"])
        row = rows[(cloth, split)]
        assert row["nearest_frame_chamfer_cm"] == pytest.approx(np.mean(nearest), abs=1e-3)
        assert row["body_lbs_chamfer_cm"] == pytest.approx(np.mean(body), abs=1e-3)
    assert rows[(cloth, "extrapolation")]["nearest_frame_chamfer_cm"] >= 0.3  # re-posing cannot explain it
    train = data.splits["train_subjects"][0]
    tcloth = data.subject(train)["cloth_types"][0]
    frames = [data.load(x) for x in data.split_frames(train, "train")]
    offsets = np.stack([np.linalg.norm(f.clothed.vertices - f.body.vertices, axis=1) for f in frames])
    covered = offsets.mean(axis=0) > 2e-3
    cano = np.stack([f.canonical.vertices for f in frames])
    deviation = np.linalg.norm(cano - cano.mean(axis=0), axis=2)[:, covered].mean()
    row = rows[(tcloth, "train")]
    assert row["offset_mean_mm"] == pytest.approx(offsets[:, covered].mean() * 1000, abs=1e-2)
    assert row["pose_dependent_share"] == pytest.approx(deviation / offsets[:, covered].mean(), abs=1e-3)


def _check_clip(data, folder, tmp_path):
    import imageio_ffmpeg

    test = data.splits["test_subjects"][0]
    clip = tmp_path / "clip.mp4"
    r = subprocess.run([sys.executable, "-m", "avatarbench.cli", "data", "clip", folder, "--subject", test,
                        "--action", "walk", "--out", str(clip), "--size", "160"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    kept = [x for x in data.frame_refs(test) if x.action == "walk"]
    reader = imageio_ffmpeg.read_frames(str(clip))
    meta = reader.__next__()
    frames = [np.frombuffer(b, np.uint8).reshape(meta["size"][1], meta["size"][0], 3) for b in reader]
    assert len(frames) == len(kept) and meta["size"] == (2 * 96, 160)
    assert meta["fps"] == pytest.approx(data.manifest["sequences"][test][data.subject(test)["cloth_types"][0]]["walk"]["fps"],
                                        rel=0.01)
    assert np.abs(frames[0].astype(int) - frames[len(frames) // 2]).mean() > 1.0  # the body moves
    bad = subprocess.run([sys.executable, "-m", "avatarbench.cli", "data", "clip", folder, "--subject", test,
                          "--action", "moonwalk", "--out", str(clip)], capture_output=True, text=True)
    assert bad.returncode == 2 and "no frames of action 'moonwalk'" in bad.stderr


def test_metaavatar_cameras_turn_45_degrees_per_test_frame(dataset):
    from avatarbench.datasets.render import metaavatar_camera

    mesh = dataset.load(next(dataset.frame_refs())).clothed
    yaws = [metaavatar_camera(mesh, view_index=i).yaw_deg for i in range(9)]
    assert yaws == [0, 45, 90, 135, 180, 225, 270, 315, 0]
    cam = metaavatar_camera(mesh, view_index=2)
    assert (cam.width, cam.height, cam.focal, cam.distance) == (250, 250, 250.0, 3.0)
    np.testing.assert_allclose(cam.intrinsics[:2, 2], [125, 125])
    assert metaavatar_camera(mesh, seed=3).yaw_deg == metaavatar_camera(mesh, seed=3).yaw_deg
    assert metaavatar_camera(mesh, seed=3).yaw_deg != metaavatar_camera(mesh, seed=4).yaw_deg
    with pytest.raises(ValueError, match="exactly one"):
        metaavatar_camera(mesh)


def test_training_view_rotations_follow_metaavatars_augmentation():
    from avatarbench.datasets.render import training_view_rotation

    rng = np.random.default_rng(0)
    draws = [training_view_rotation(rng) for _ in range(4000)]
    for r in draws[:50]:
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)
    up = np.array([r[:, 1] for r in draws])  # where the body's vertical axis goes
    upright = np.isclose(up[:, 1], 1.0)
    # no roll and no tilt with probability 0.6 x 0.6; the vertical axis never leans past 20 + 20
    # degrees (each clipped at twice its 10-degree deviation; the turn between them can align them)
    lean = np.degrees(np.arccos(np.clip(up[:, 1], -1, 1)))
    assert upright.mean() == pytest.approx(0.36, abs=0.03)
    assert lean.max() <= 40.0 + 1e-9 and lean.max() > 20.0
    # the turn about the vertical axis is uniform in +-180 degrees: mean |turn| 90
    still = [training_view_rotation(rng, still_share=1.0) for _ in range(4000)]
    turns = np.degrees(np.arctan2([r[0, 2] for r in still], [r[2, 2] for r in still]))
    assert all(np.allclose(r[:, 1], [0, 1, 0]) for r in still)
    assert np.abs(turns).mean() == pytest.approx(90.0, abs=3.0)
    assert (turns < -150).any() and (turns > 150).any()


def test_a_rotated_view_sees_the_side_the_inverse_rotation_faces_and_stays_on_the_mesh():
    from avatarbench.datasets.render import _axis_rotation, rotated_view_hits

    centre = np.array([0.2, 1.0, -0.3])
    sphere = icosphere(0.4, 4, center=centre)
    for turn in (0.0, 90.0, -135.0):
        r = _axis_rotation(1, turn)
        hits = rotated_view_hits(sphere, r, n_points=2000, seed=1)
        # every point on the sphere, in its own frame, and where its triangle and barycentrics say
        np.testing.assert_allclose(np.linalg.norm(hits.points - centre, axis=1), 0.4, atol=2e-3)
        np.testing.assert_allclose(np.einsum("nk,nkd->nd", hits.barycentric, sphere.vertices[sphere.faces[hits.faces]]),
                                   hits.points, atol=1e-9)
        # the front camera (+Z side) of the turned sphere sees, in the sphere's frame, the side R^T e_z
        seen = hits.points.mean(0) - centre
        np.testing.assert_allclose(seen / np.linalg.norm(seen), r.T @ [0.0, 0.0, 1.0], atol=0.02)
        assert (np.einsum("nd,nd->n", hits.normals, hits.points - centre) > 0).all()  # outward normals turned back


def test_fitting_frames_views_turn_45_degrees_each(dataset):
    from avatarbench.methods.metaavatar import MetaAvatar
    from avatarbench.methods.observations import observe

    frame = dataset.load(next(dataset.frame_refs()))
    seen = {k: observe(frame, MetaAvatar.spec, 0, test=False, view_index=k).depth_points.mean(0) for k in range(8)}
    # the camera circles the body: at 90 degrees (k = 2) it sees the +X side, at 270 the -X side,
    # at 0 the front (+Z), at 180 the back
    assert seen[2][0] - seen[6][0] > 0.05 and seen[0][2] - seen[4][2] > 0.05
    np.testing.assert_allclose(observe(frame, MetaAvatar.spec, 0, test=False, view_index=8).depth_points.mean(0), seen[0])  # 360
    seeded = observe(frame, MetaAvatar.spec, 0, test=False)
    assert not np.allclose(seeded.depth_points, observe(frame, MetaAvatar.spec, 0, test=False, view_index=2).depth_points)
