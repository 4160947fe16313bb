"""MetaAvatar's meta-learning data and the smaller fidelity items, as the official code has them
(issue 18, items 2 and 6): depth points carried to the canonical surface, frames drawn once per
epoch, He-normal initialisation, hands and feet posed with their parents' transforms, filtered
points in the off-surface and eikonal terms. Analytic registered meshes, tiny networks."""
import math

import igl
import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from avatarbench.datasets.render import (barycentric_coordinates, depth_frame, depth_frame_hits,
                                         metaavatar_camera)
from avatarbench.geometry import Mesh, icosphere
from avatarbench.methods.ablations import PoseMLP
from avatarbench.methods.canonical_sdf import (EXTREMITIES, CanonicalBox, _SubjectFrame, canonical_depth,
                                               epoch_batches, grouped_epoch, posing_transforms)
from avatarbench.methods.metaavatar import MetaAvatar
from avatarbench.methods.nn.hypernetwork import HyperNetwork
from avatarbench.methods.nn.mlp import MLP
from avatarbench.methods.nn.sdf_loss import sdf_loss
from avatarbench.methods.queries import AvatarQuery

TINY = {"sdf_width": 8, "sdf_hidden": 1, "hyper_hidden": 8, "hyper_layers": 1, "pose_features": 2,
        "n_surface": 64, "n_off": 32}


def _canonical() -> Mesh:
    """An ellipsoid 1.6 m tall, symmetric about every coordinate plane."""
    sphere = icosphere(1.0, 3)
    return Mesh(sphere.vertices * np.array([0.25, 0.8, 0.15]), sphere.faces, name="canonical")


def _posed(canonical: Mesh, twist: float) -> Mesh:
    """The same mesh (vertex i <-> vertex i) twisted about +Y by ``twist`` radians per metre of
    height, and moved: a non-rigid 'pose' of it."""
    v = canonical.vertices
    a = twist * v[:, 1]
    x = np.cos(a) * v[:, 0] + np.sin(a) * v[:, 2]
    z = -np.sin(a) * v[:, 0] + np.cos(a) * v[:, 2]
    return Mesh(np.stack([x, v[:, 1], z], 1) + np.array([0.1, 1.0, -0.2]), canonical.faces, name="posed")


def _distance_to(mesh: Mesh, points: np.ndarray) -> np.ndarray:
    d2, _, _ = igl.point_mesh_squared_distance(np.ascontiguousarray(points), mesh.vertices, mesh.faces)
    return np.sqrt(d2)


def _rendered(twist: float = 0.6, seed: int = 1, n_points: int = 2000):
    canonical = _canonical()
    posed = _posed(canonical, twist)
    hits = depth_frame_hits(posed, metaavatar_camera(posed, seed=seed), n_points=n_points, seed=seed)
    return canonical, posed, hits


# ----- the renderer's correspondence ---------------------------------------------------------------

def test_depth_hits_give_the_points_and_normals_of_depth_frame_with_their_faces_and_barycentrics():
    canonical, posed, hits = _rendered()
    camera = metaavatar_camera(posed, seed=1)
    points, normals = depth_frame(posed, camera, n_points=2000, seed=1)
    assert np.array_equal(points, hits.points) and np.array_equal(normals, hits.normals)  # outputs unchanged
    tri = posed.vertices[posed.faces[hits.faces]]
    assert np.allclose(np.einsum("nk,nkd->nd", hits.barycentric, tri), hits.points, atol=1e-9)
    assert np.allclose(hits.barycentric.sum(1), 1.0) and hits.barycentric.min() > -1e-6
    assert np.allclose(hits.normals, posed.face_normals()[hits.faces], atol=1e-12)


def test_barycentric_coordinates_of_known_points():
    tri = np.array([[[0.0, 0, 0], [2, 0, 0], [0, 2, 0]]] * 3)
    pts = np.array([[0.0, 0, 0], [1, 1, 0], [0.5, 0.5, 3.0]])  # a corner, an edge midpoint, above the plane
    assert np.allclose(barycentric_coordinates(pts, tri), [[1, 0, 0], [0, 0.5, 0.5], [0.5, 0.25, 0.25]])


# ----- item 2: depth points on the canonical surface -----------------------------------------------

def test_canonical_depth_carries_the_rendered_points_to_the_canonical_surface():
    canonical, posed, hits = _rendered()
    depth = canonical_depth(posed, canonical, hits.points)
    assert _distance_to(canonical, depth.points).max() < 1e-9  # on the canonical mesh
    # the rendered face and barycentrics carried to the canonical mesh give the same points
    expected = np.einsum("nk,nkd->nd", hits.barycentric, canonical.vertices[canonical.faces[hits.faces]])
    assert np.abs(depth.points - expected).max() < 1e-9
    # ... and, back on the posed mesh, the same barycentrics give the rendered depth points
    back = np.einsum("nk,nkd->nd", depth.barycentric, posed.vertices[posed.faces[depth.faces]])
    assert np.abs(back - hits.points).max() < 1e-9
    # the canonical face normals: of the hit face (a point on an edge may name its neighbour)
    same = depth.faces == hits.faces
    assert same.mean() > 0.99
    assert np.allclose(depth.normals[same], canonical.face_normals()[hits.faces[same]])
    # the twist turned the surface: canonical normals are not the posed ones
    assert np.abs(depth.normals - hits.normals).max() > 0.1


def test_canonical_depth_refuses_meshes_that_are_not_registered():
    canonical, posed, hits = _rendered()
    other = icosphere(0.5, 2)
    with pytest.raises(ValueError, match="registered"):
        canonical_depth(posed, other, hits.points)


def _depth_frames(n, task="subject/cloth", n_points=2000, first_id=0):
    frames = []
    for i in range(first_id, first_id + n):
        canonical, posed, hits = _rendered(twist=0.3 + 0.1 * i, seed=10 + i, n_points=n_points)
        box = CanonicalBox.of_body(canonical.vertices)
        joints = box.normalise(np.random.default_rng(1).uniform(-0.5, 0.5, (24, 3)))
        pose = np.random.default_rng(20 + i).normal(0.0, 0.3, (24, 3))
        pose[1, 0] = float(i)  # the frame's id, read back by Recording
        depth = canonical_depth(posed, canonical, hits.points)
        frames.append((_SubjectFrame(task, pose, joints, canonical, box, depth), posed, hits))
    return frames


class Recording(MetaAvatar):
    """MetaAvatar that keeps the frames and the points of every Alg. 2 / Alg. 1 SDF loss."""

    def __init__(self, **params):
        super().__init__(**params)
        self.calls = []

    def ground_truth_loss(self, frames, rng, field=None, samples=None):
        x, normals = samples if samples is not None else self.ground_truth_samples(frames, rng)
        self.calls.append(([int(fr.pose[1, 0]) for fr in frames], x.copy(), normals.copy(), field is None))
        return super().ground_truth_loss(frames, rng, field=field, samples=(x, normals))


def _method(cls=MetaAvatar, **changes):
    torch.manual_seed(0)
    method = cls(**{**MetaAvatar.spec.presets["smoke"], **TINY, **changes})
    method.model = method.build()
    return method


def test_alg2_batches_are_the_frames_depth_points_on_the_canonical_surface():
    data = _depth_frames(5)
    frames = [fr for fr, _, _ in data]
    method = _method(Recording, meta_points="depth", inner_steps=2, inner_unit="passes", meta_batch=2)
    assert method.params.meta_points == "depth"
    method.modified_reptile(frames, np.random.default_rng(0), epochs=2, inner_lr=1e-5, outer_lr=1e-5)
    n_on = method.params.n_surface
    seen = {}
    for ids, x, normals, _ in method.calls:
        for row, i in enumerate(ids):
            fr, posed, hits = data[i]
            on = fr.box.denormalise(x[row, :n_on])
            assert _distance_to(fr.canonical, on).max() < 1e-9  # on the canonical surface
            # each is one of the frame's depth points, whose posed counterpart is the rendered one
            dist, idx = cKDTree(fr.depth.points).query(on)
            assert dist.max() < 1e-12
            assert len(np.unique(idx)) == n_on  # drawn without replacement
            back = np.einsum("nk,nkd->nd", fr.depth.barycentric[idx], posed.vertices[posed.faces[fr.depth.faces[idx]]])
            assert np.abs(back - hits.points[idx]).max() < 1e-9
            assert np.allclose(normals[row, :n_on], fr.depth.normals[idx])
            off = x[row, n_on:]
            assert off.shape == (method.params.n_off, 3) and np.abs(off).max() <= 1.0
            assert not normals[row, n_on:].any()
            seen.setdefault(i, []).append(x[row])
    assert sorted(seen) == list(range(5))


def test_alg2_keeps_a_frames_depth_points_for_its_whole_inner_loop(monkeypatch):
    data = _depth_frames(4)
    method = _method(Recording, meta_points="depth", inner_steps=3, inner_unit="passes", meta_batch=1)
    outer_steps = []
    real_step = torch.optim.Adam.step

    def step(opt, *args, **kwargs):
        if opt.param_groups[0]["lr"] == 7e-6:  # the outer optimiser: an iteration ends
            outer_steps.append(len(method.calls))
        return real_step(opt, *args, **kwargs)

    monkeypatch.setattr(torch.optim.Adam, "step", step)
    method.modified_reptile([fr for fr, _, _ in data], np.random.default_rng(1), epochs=1, inner_lr=1e-5,
                            outer_lr=7e-6)
    monkeypatch.undo()
    start = 0
    for end in outer_steps:
        by_frame = {}
        for ids, x, _, _ in method.calls[start:end]:
            by_frame.setdefault(ids[0], []).append(x[0])
        for rows in by_frame.values():
            assert len(rows) == 3  # three passes, one frame per step
            assert all(np.array_equal(rows[0], r) for r in rows)  # the same points in every inner step
        start = end
    assert start == len(method.calls)


def test_surface_option_samples_the_whole_canonical_surface():
    data = _depth_frames(1)
    fr, _, _ = data[0]
    n = 4000
    surface = _method(meta_points="surface", n_surface=n)
    depth = _method(meta_points="depth", n_surface=n)
    rng = np.random.default_rng(0)
    for method in (surface, depth):
        x, normals = method.ground_truth_samples([fr], rng)
        on = fr.box.denormalise(x[0, :n])
        assert _distance_to(fr.canonical, on).max() < 1e-9
        if method is surface:
            # uniform by area on an ellipsoid symmetric about z = 0: half the samples on either side
            assert abs((on[:, 2] > 0).mean() - 0.5) < 0.04
            # ... and about x = 0 and y = 0
            assert abs((on[:, 0] > 0).mean() - 0.5) < 0.04 and abs((on[:, 1] > 0).mean() - 0.5) < 0.04
        else:
            # one view sees about half of the (twisted) body: whole sides of it are missing
            faces = fr.depth.faces
            seen_area = fr.canonical.face_areas()[np.unique(faces)].sum() / fr.canonical.face_areas().sum()
            assert seen_area < 0.7
    # surface: new points at every inner step; depth: fixed for the inner loop
    assert surface.fixed_samples([fr], rng) is None and depth.fixed_samples([fr], rng) is not None


def test_depth_meta_points_need_the_training_frames_depth():
    fr, _, _ = _depth_frames(1)[0]
    bare = _SubjectFrame(fr.task, fr.pose, fr.joints, fr.canonical, fr.box)
    with pytest.raises(ValueError, match="depth"):
        _method(meta_points="depth").ground_truth_samples([bare], np.random.default_rng(0))


def test_presets_meta_learn_on_depth_points():
    from avatarbench.methods.ablations import PosEncMLP, PoseSiren

    for cls in (MetaAvatar, PoseMLP, PosEncMLP, PoseSiren):
        for name in ("paper", "official"):
            assert cls(**cls.spec.presets[name]).params.meta_points == "depth"
    assert MetaAvatar(**MetaAvatar.spec.presets["smoke"]).params.meta_points == "depth"
    for cls in (PoseMLP, PosEncMLP, PoseSiren):  # from scratch, smoke's budget needs whole surfaces
        assert cls(**cls.spec.presets["smoke"]).params.meta_points == "surface"


# ----- item 6: frames drawn without replacement within an epoch ------------------------------------

def test_grouped_epoch_draws_every_member_once_in_runs_of_one_group():
    sizes = [5, 1, 9, 3]
    for seed in range(20):
        draws = grouped_epoch(sizes, np.random.default_rng(seed))
        for g, size in enumerate(sizes):
            members = np.concatenate([m for h, m in draws if h == g])
            assert sorted(members.tolist()) == list(range(size))  # each once
        assert all(len(m) >= 1 for _, m in draws)
    # M is uniform over 1..(members left): the first draw of a 9-member group takes all 9 sometimes
    firsts = [len(grouped_epoch([9], np.random.default_rng(s))[0][1]) for s in range(900)]
    assert set(firsts) == set(range(1, 10)) and abs(np.mean(firsts) - 5.0) < 0.3


def test_an_alg2_epoch_draws_each_frame_once():
    frames = [fr for fr, _, _ in _depth_frames(3, task="a/x", n_points=300)] + \
             [fr for fr, _, _ in _depth_frames(2, task="b/y", n_points=300, first_id=3)]
    method = _method(Recording, meta_points="depth", inner_steps=1, inner_unit="passes", meta_batch=50, n_surface=16)
    method.modified_reptile(frames, np.random.default_rng(4), epochs=1, inner_lr=1e-5, outer_lr=1e-5)
    drawn = [i for ids, _, _, _ in method.calls for i in ids]  # one pass, one batch: each call is one draw
    assert sorted(drawn) == list(range(5))
    for ids, _, _, _ in method.calls:  # a draw is one task's frames
        assert len({frames[i].task for i in ids}) == 1


def test_a_fractional_alg2_epoch_runs_the_first_share_of_one_more_epochs_draws():
    frames = [fr for fr, _, _ in _depth_frames(8, task="a/x", n_points=100)] + \
             [fr for fr, _, _ in _depth_frames(8, task="b/y", n_points=100, first_id=8)]

    def draws(epochs):
        method = _method(Recording, meta_points="depth", inner_steps=1, inner_unit="passes", meta_batch=50,
                         n_surface=16)
        method.modified_reptile(frames, np.random.default_rng(5), epochs=epochs, inner_lr=1e-5, outer_lr=1e-5)
        return [tuple(ids) for ids, _, _, _ in method.calls]  # one call per draw (one pass, one batch)

    two = draws(2)
    one_and_a_half = draws(1.5)
    # the same draws as two epochs up to the cut, half-way through the second epoch's draws
    first_epoch = next(k for k in range(1, len(two) + 1) if sorted(sum(two[:k], ())) == list(range(16)))
    second = len(two) - first_epoch
    assert one_and_a_half == two[:first_epoch + max(1, round(0.5 * second))]
    assert len(draws(0.01)) == 1  # a sliver of an epoch is still one outer iteration


def test_epoch_batches_cover_every_item_once_per_epoch():
    batches = epoch_batches(7, 3, np.random.default_rng(0))
    for _ in range(3):
        epoch = [next(batches) for _ in range(3)]
        assert [len(b) for b in epoch] == [3, 3, 1]
        assert sorted(np.concatenate(epoch).tolist()) == list(range(7))


def test_alg1_draws_each_frame_once_per_epoch_and_keeps_its_points_for_the_inner_loop():
    data = _depth_frames(5, n_points=300)
    method = _method(Recording, meta_points="depth", n_surface=16, static_batch=2, static_inner_steps=3,
                     static_iterations=6, meta_epochs=0)
    method.meta_learn([fr for fr, _, _ in data], np.random.default_rng(0))
    static = [(ids[0], x) for ids, x, _, is_method_field in method.calls if not is_method_field]
    assert len(static) == 2 * (2 + 2 + 1) * 3  # two epochs of 3 iterations (2 + 2 + 1 frames), 3 inner steps each
    per_frame = [static[k:k + 3] for k in range(0, len(static), 3)]
    for steps in per_frame:
        assert len({i for i, _ in steps}) == 1 and all(np.array_equal(steps[0][1], x) for _, x in steps)
    order = [steps[0][0] for steps in per_frame]
    assert sorted(order[:5]) == list(range(5)) and sorted(order[5:]) == list(range(5))  # two epochs


# ----- item 6: He-normal initialisation ------------------------------------------------------------

def _std_close(w: torch.Tensor, std: float) -> bool:
    """The sample std of ``w`` within 4 standard errors (sqrt(1 / 2n) relative) of ``std``."""
    return abs(float(w.detach().std()) / std - 1.0) < 4.0 / math.sqrt(2 * w.numel())


def _kurtosis(w: torch.Tensor) -> float:
    w = w.detach().flatten().double()
    return float(((w - w.mean()) ** 4).mean() / w.var() ** 2)


def test_he_normal_mlp_weights_have_std_sqrt_2_over_fan_in():
    torch.manual_seed(0)
    net = MLP(300, 400, 2, 200, init="he_normal")
    linears = [m for m in net if isinstance(m, torch.nn.Linear)]
    assert len(linears) == 3
    for layer in linears:
        std = math.sqrt(2.0 / layer.in_features)
        assert _std_close(layer.weight, std)
        assert abs(float(layer.weight.detach().mean())) < 0.02 * std
        assert _kurtosis(layer.weight) == pytest.approx(3.0, abs=0.1)  # normal, not uniform (1.8)
    default = MLP(300, 400, 2, 200)[0].weight  # PyTorch's U(+-1/sqrt(fan_in))
    assert _std_close(default, 1.0 / math.sqrt(3 * 300))
    assert _kurtosis(default) == pytest.approx(1.8, abs=0.1)


def test_hypernetwork_heads_are_he_normal_with_a_zero_last_layer():
    torch.manual_seed(0)
    base = [(torch.randn(16, 3), torch.randn(16)), (torch.randn(1, 16), torch.randn(1))]
    hyper = HyperNetwork(base, code_dim=144, hidden=256, n_hidden=2)
    for head in hyper.heads:
        linears = [m for m in head if isinstance(m, torch.nn.Linear)]
        for layer in linears[:-1]:
            assert _std_close(layer.weight, math.sqrt(2.0 / layer.in_features))
        assert not linears[-1].weight.any() and not linears[-1].bias.any()
    out = hyper(torch.randn(2, 144))
    assert all(torch.equal(w[0], w0) and torch.equal(b[0], b0) for (w, b), (w0, b0) in zip(out, base))


def test_ablation_mlp_layers_are_he_normal_unless_geometric_init():
    torch.manual_seed(0)
    net = PoseMLP(**{**PoseMLP.spec.presets["paper"]}).build()
    linears = [m for m in net if isinstance(m, torch.nn.Linear)]
    assert len(linears) == 7  # 5 hidden layers of 256 plus the input and output layers
    for layer in linears:  # the last one too, as the official FCBlock
        assert _std_close(layer.weight, math.sqrt(2.0 / layer.in_features))
    assert linears[0].in_features == 95


# ----- item 6: the hands and feet take their parents' transforms -----------------------------------

def test_posing_transforms_give_hands_and_feet_their_parents():
    rng = np.random.default_rng(0)
    transforms = np.tile(np.eye(4), (24, 1, 1))
    transforms[:, :3, 3] = rng.normal(size=(24, 3))
    given = transforms.copy()
    out = posing_transforms(transforms, "parent")
    parents = {10: 7, 11: 8, 22: 20, 23: 21}  # feet -> ankles, hands -> wrists (SMPL order)
    assert set(EXTREMITIES) == set(parents)
    for j in range(24):
        assert np.array_equal(out[j], transforms[parents.get(j, j)])
    assert np.array_equal(posing_transforms(transforms, "own"), transforms)
    assert np.array_equal(transforms, given) and not np.array_equal(out, given)  # a changed copy


def _sphere_avatar(mode: str):
    """The MLP ablation at IGR's sphere initialisation (the SDF of a sphere of radius 0.5 in the
    normalised cube for every pose) with untrained skinning networks, set up as after `fit`."""
    torch.manual_seed(0)
    method = PoseMLP(**{**PoseMLP.spec.presets["smoke"], "sdf_width": 128, "sdf_hidden": 1, "spacing_cm": 6.25,
                        "coarse": 1, "skinning_body_prior": False, "extremity_transforms": mode})
    method.model = method.build()
    method.skinning = method._new_skinning()
    method.box = CanonicalBox(np.zeros(3), 1.0)
    method.joints = np.zeros((24, 3))
    method.rest_prior = None
    return method


def test_prediction_poses_hands_and_feet_with_their_parents_transforms():
    identity = np.tile(np.eye(4), (24, 1, 1))
    moved = identity.copy()
    moved[[10, 11, 22, 23], :3, 3] = [0.0, 0.0, 1.0]  # only the feet and hands move, by 1 m
    pose, transl, joints = np.zeros((24, 3)), np.zeros(3), np.zeros((24, 3))
    still = _sphere_avatar("parent").predict(AvatarQuery(pose, transl, identity, joints))
    parent = _sphere_avatar("parent").predict(AvatarQuery(pose, transl, moved, joints))
    own = _sphere_avatar("own").predict(AvatarQuery(pose, transl, moved, joints))
    assert np.abs(parent.vertices - still.vertices).max() < 1e-6  # the ankles and wrists did not move
    assert np.abs(own.vertices - still.vertices).max() > 1e-3  # with their own transforms they do
    radius = np.linalg.norm(still.vertices, axis=1)
    assert 0.2 < radius.min() and radius.max() < 0.9  # a closed surface around the centre


# ----- item 6: filtered points in the off-surface and eikonal terms --------------------------------

def test_filtered_points_count_in_the_off_surface_and_eikonal_terms():
    # two surface points (the second filtered out) and two off-surface points
    f = torch.tensor([0.1, 0.0, 0.2, 0.0])
    g = torch.tensor([[1.0, 0, 0], [3.0, 0, 0], [0, 1.0, 0], [0, 0, 2.0]])  # norms 1, 3, 1, 2
    on = torch.tensor([True, True, False, False])
    valid = torch.tensor([True, False, True, True])
    official = sdf_loss(f, g, on, valid=valid, filtered="off_surface")
    assert float(official["sdf"]) == pytest.approx(3e3 * 0.1 / 3)
    # the filtered surface point (f = 0) enters the exp term: exp(0) = 1, with the two off-surface ones
    assert float(official["inter"]) == pytest.approx(1e2 * (1.0 + math.exp(-20.0) + 1.0) / 3)
    assert float(official["grad"]) == pytest.approx(5e1 * (0 + 2 + 0 + 1) / 4)  # every point
    dropped = sdf_loss(f, g, on, valid=valid, filtered="dropped")
    assert float(dropped["inter"]) == pytest.approx(1e2 * (math.exp(-20.0) + 1.0) / 3)
    assert float(dropped["grad"]) == pytest.approx(5e1 * (0 + 0 + 1) / 3)
    # without a mask the two agree
    a, b = sdf_loss(f, g, on, filtered="off_surface"), sdf_loss(f, g, on, filtered="dropped")
    assert float(a["total"]) == pytest.approx(float(b["total"]))


def test_fine_tuning_counts_filtered_points_as_the_official_code_by_default():
    for cls in (MetaAvatar, PoseMLP):
        for name in ("paper", "smoke"):
            params = cls(**cls.spec.presets[name]).params
            assert params.filtered_points == "off_surface" and params.extremity_transforms == "parent"


def test_per_visit_views_render_each_training_frame_anew_and_land_on_its_canonical_surface():
    data = _depth_frames(3)
    # frames as prepare builds them with training_views: per-visit: the posed mesh, no fixed depth
    frames = [_SubjectFrame(fr.task, fr.pose, fr.joints, fr.canonical, fr.box, None, posed) for fr, posed, _ in data]
    method = _method(Recording, meta_points="depth", inner_steps=1, inner_unit="passes", meta_batch=1)
    assert method.params.training_views == "per-visit"  # the official augmentation is the default
    method.modified_reptile(frames, np.random.default_rng(0), epochs=3, inner_lr=1e-5, outer_lr=1e-5)
    n_on = method.params.n_surface
    visits = {}
    for ids, x, _, _ in method.calls:
        fr = frames[ids[0]]
        on = fr.box.denormalise(x[0, :n_on])
        assert _distance_to(fr.canonical, on).max() < 1e-9  # carried to the canonical surface
        visits.setdefault(ids[0], []).append(on)
    assert sorted(visits) == [0, 1, 2] and all(len(v) == 3 for v in visits.values())
    for views in visits.values():  # three epochs, three views: the points' mean moves between visits
        means = np.array([v.mean(0) for v in views])
        assert np.linalg.norm(means - means.mean(0), axis=1).max() > 0.01
