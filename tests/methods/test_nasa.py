"""NASA: part blending, part frames, the articulation invariance, bad input, the contract, and
that it learns a surface on one synthetic subject."""
import numpy as np
import pytest
import torch

from avatarbench.methods.base import AvatarQuery, SubjectData
from avatarbench.methods.nasa import NASA
from avatarbench.methods.nn.part_occupancy import PartOccupancy, blend_parts, to_part_frames
from avatarbench.methods.params import ParameterError


def _rotation(axis, angle):
    """Rodrigues' formula, independent of the code under test."""
    k = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def _rigid(axis, angle, t):
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = _rotation(axis, angle), t
    return m


def test_softmax_blend_tends_to_max_and_lies_between_the_parts():
    gen = torch.Generator().manual_seed(0)
    # each row the values 0, 1/23, ..., 1 in a random order: every gap to the max is >= 1/23
    levels = torch.linspace(0, 1, 24, dtype=torch.float64)
    parts = torch.stack([levels[torch.randperm(24, generator=gen)] for _ in range(64)])
    hi, lo = parts.max(-1).values, parts.min(-1).values
    # a negative constant is the official flag's max blending, exactly
    assert torch.equal(blend_parts(parts, -1.0), hi)
    # softmax weights of the non-maximal parts fall as exp(-k gap): at k = 1e4 and gaps >= 1/23
    # their share is below 23 exp(-434), zero in float64
    assert torch.allclose(blend_parts(parts, 1e4), hi, atol=1e-12, rtol=0)
    for k in (0.5, 5.0, 50.0):  # a proper blend: a weighted mean of the parts
        b = blend_parts(parts, k)
        assert (b >= lo - 1e-12).all() and (b <= hi + 1e-12).all()
    # k = 0: equal weights, the mean of the parts
    assert torch.allclose(blend_parts(parts, 0.0), parts.mean(-1))
    # the blend grows with the constant towards the max (softmax puts weight on larger values)
    assert (blend_parts(parts, 50.0) >= blend_parts(parts, 5.0) - 1e-12).all()


def test_points_reach_each_part_frame_by_the_inverse_bone_transform():
    rng = np.random.default_rng(1)
    bones = np.stack([_rigid(rng.normal(size=3), rng.uniform(0, np.pi), rng.normal(size=3)) for _ in range(24)])
    rest = rng.normal(size=(24, 5, 3))  # a rest-frame point per part ...
    posed = np.einsum("prc,pnc->pnr", bones[:, :3, :3], rest) + bones[:, None, :3, 3]  # ... posed by its bone
    inverse = torch.tensor(np.linalg.inv(bones))[None]
    for p in (0, 7, 23):
        back = to_part_frames(torch.tensor(posed[p])[None], inverse)[0, p].numpy()
        np.testing.assert_allclose(back, rest[p], atol=1e-10)
    # identity bones leave points where they are
    x = torch.tensor(rng.normal(size=(1, 4, 3)))
    assert torch.allclose(to_part_frames(x, torch.eye(4, dtype=torch.float64).expand(1, 24, 4, 4)), x[:, None])


@pytest.mark.parametrize("variant", ["rigid", "deformable"])
def test_part_occupancies_do_not_change_when_the_whole_body_moves_rigidly(variant):
    # every input is a point (or the root) in a bone's frame, so moving the world (points, bones
    # and root together) by one rigid motion G leaves every part occupancy as it was
    rng = np.random.default_rng(2)
    net = PartOccupancy(variant=variant, seed=3).double()
    bones = np.stack([_rigid(rng.normal(size=3), rng.uniform(0, 1), 0.3 * rng.normal(size=3)) for _ in range(24)])
    g = _rigid([0.2, 1.0, -0.4], 2.1, [0.5, -0.2, 1.3])
    x, root = rng.normal(size=(50, 3)), rng.normal(size=3)
    occ = net(torch.tensor(x)[None], torch.tensor(np.linalg.inv(bones))[None], torch.tensor(root)[None])
    moved = net(torch.tensor(x @ g[:3, :3].T + g[:3, 3])[None], torch.tensor(np.linalg.inv(g @ bones))[None],
                torch.tensor(g[:3, :3] @ root + g[:3, 3])[None])
    assert occ.shape == (1, 50, 24) and ((occ > 0) & (occ < 1)).all()
    assert torch.allclose(occ, moved, atol=1e-10)
    if variant == "deformable":  # ... while a different root (another pose) changes them
        other = net(torch.tensor(x)[None], torch.tensor(np.linalg.inv(bones))[None], torch.tensor(root + 0.5)[None])
        assert not torch.allclose(occ, other, atol=1e-6)


def test_presets_and_bad_parameters():
    assert set(NASA.spec.presets) == {"smoke", "cpu", "paper"}
    paper = NASA.spec.presets["paper"]  # MetaAvatar's supplementary Sec. 3.1 and the official flags
    assert (paper["lr"], paper["batch"], paper["steps"], paper["n_uniform"], paper["n_near"], paper["n_label"]) == \
        (1e-4, 12, 200_000, 1024, 1024, 2048)
    assert (paper["variant"], paper["blend"], paper["soft_blend"], paper["width"], paper["label_weight"],
            paper["minimal_weight"]) == ("deformable", "softmax", 5.0, 40, 0.5, 0.05)
    for preset in NASA.spec.presets.values():  # every component kept by default, as the official extraction
        assert NASA(**preset).params.components == "all"
    with pytest.raises(ParameterError, match="blend must be one of"):
        NASA(**{**paper, "blend": "mean"})
    with pytest.raises(ParameterError, match="steps must be positive"):
        NASA(**{**paper, "steps": 0})


def test_bad_subjects_are_named():
    m = NASA(**NASA.spec.presets["smoke"])
    with pytest.raises(ValueError, match="has no fitting frames"):
        m.fit(SubjectData("s", "coat", None, None, np.zeros((10, 24)), np.zeros((0, 3), int), ()))
    with pytest.raises(RuntimeError, match="predict before fit"):
        m.predict(AvatarQuery(np.zeros((24, 3)), np.zeros(3), np.tile(np.eye(4), (24, 1, 1)), np.zeros((24, 3))))


# ----- end to end (slow) -------------------------------------------------------------------------

@pytest.mark.slow
def test_nasa_passes_the_contract_check(data_dir, tiny):
    from avatarbench.testing import check_method

    # fewer steps and a coarser grid: the check is about the contract, not the quality
    check_method(NASA, data_dir=data_dir, overrides={"steps": 250, "spacing_cm": 6.0})


def _ellipsoid_of_box(mesh):
    """A blob: the ellipsoid inscribed in ``mesh``'s bounding box."""
    from avatarbench.geometry import Mesh, icosphere

    lo, hi = mesh.bounds()
    sphere = icosphere(1.0, 3)
    return Mesh(sphere.vertices * (hi - lo) / 2 + (lo + hi) / 2, sphere.faces)


@pytest.mark.slow
def test_nasa_learns_the_clothed_surface_of_a_subject(tiny):
    from avatarbench.methods.body_lbs import BodyLBS
    from avatarbench.metrics.volume import iou

    subject = tiny.test_subjects[0]
    cloth = tiny.cloth_types(subject)[0]
    body, shape = tiny.subject_body(subject)
    fit_frames = tuple(tiny.load(r) for r in tiny.split_frames(subject, "finetune"))
    data = SubjectData(subject, cloth, body, shape, tiny.skinning_weights, tiny.faces, fit_frames)
    nasa, lbs = NASA(seed=0, **NASA.spec.presets["smoke"]), BodyLBS()
    nasa.fit(data)
    lbs.fit(data)
    scores = {"nasa": [], "body-lbs": [], "blob": []}
    for ref in tiny.split_frames(subject, "extrapolation"):  # poses never seen in fitting
        frame = tiny.load(ref)
        query = AvatarQuery.of_frame(frame)
        body_mesh = lbs.predict(query)
        scores["nasa"].append(iou(nasa.predict(query), frame.clothed).iou)
        scores["body-lbs"].append(iou(body_mesh, frame.clothed).iou)
        scores["blob"].append(iou(_ellipsoid_of_box(body_mesh), frame.clothed).iou)
    mean = {k: float(np.mean(v)) for k, v in scores.items()}
    # The unclothed body has the exact articulation and misses only the coat; NASA learns both
    # from 5 frames in the smoke preset's 400 CPU steps and is extracted on a ~4.5 cm grid, which
    # thins the limbs: measured 0.81-0.82 of the body's IoU here (0.62-0.87 over the soft-max
    # schedules tried, docs/methods/nasa.md). Requiring 0.6 of it, and more than a blob (the ellipsoid of
    # the posed body's box, which knows where the body is but not its shape: about 0.1), says
    # NASA learned an articulated surface without tying the test to one run's numbers.
    assert mean["nasa"] >= 0.6 * mean["body-lbs"], mean
    assert mean["nasa"] > mean["blob"], mean


def test_frame_labels_match_an_analytic_sphere():
    # a sphere of radius 0.5 as the "clothed mesh": inside labels are |x| < 0.5, up to the
    # polygonal approximation (an icosphere of 4 subdivisions lies within 0.3 mm of the sphere)
    from avatarbench.datasets.frame import Frame
    from avatarbench.geometry import icosphere

    sphere = icosphere(0.5, 4)
    frame = Frame("s", "coat", "walk", 0, sphere, sphere, sphere, np.zeros((24, 3)), np.zeros(3),
                  np.tile(np.eye(4), (24, 1, 1)), np.zeros((24, 3)))
    parts = np.arange(sphere.n_vertices) % 24
    for label_points in ("vertices", "surface"):
        m = NASA(**{**NASA.spec.presets["smoke"], "label_points": label_points, "pool_label": 500})
        points, labels, label_pts, label_parts = m._frame_pools(frame, parts, np.random.default_rng(0))
        radius = np.linalg.norm(points, axis=1)
        clear = np.abs(radius - 0.5) > 1e-3
        np.testing.assert_array_equal(labels[clear], (radius[clear] < 0.5).astype(np.float32))
        assert len(points) == m.params.pool_uniform + m.params.pool_near
        # the uniform points fill the box 1.1 x the sphere's; the near ones hug its surface
        assert np.abs(points[:m.params.pool_uniform]).max() <= 0.55 + 1e-9
        assert np.abs(radius[m.params.pool_uniform:] - 0.5).mean() < 3 * m.params.near_sigma_m
        # part-term labels: a vertex's own part, or the part of the nearest vertex of its triangle
        nearest = np.linalg.norm(label_pts[:, None] - sphere.vertices[None], axis=-1).argmin(1)
        agree = np.mean(label_parts == parts[nearest])
        assert agree == 1.0 if label_points == "vertices" else agree > 0.99
