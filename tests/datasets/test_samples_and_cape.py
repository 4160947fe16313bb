import numpy as np
import pytest
import torch

from avatarbench.datasets.anny_body import AnnyBody
from avatarbench.datasets.body import SMPLBody
from avatarbench.datasets.cape import read_cape_sequence
from avatarbench.datasets.errors import DatasetError
from avatarbench.datasets.samples import implicit_samples, signed_distance
from avatarbench.datasets.scan import scan_points
from avatarbench.datasets.synthetic import SyntheticCape, synthesize
from avatarbench.geometry import icosphere
from avatarbench.metrics.distances import point_to_surface
from avatarbench.metrics.volume import inside


def test_signed_distance_of_a_sphere():
    s = icosphere(1.0, 5)
    pts = np.array([[0, 0, 0], [0, 0.5, 0], [0, 0, 2.0], [1.5, 0, 0]])
    d = signed_distance(pts, s)
    assert d[0] == pytest.approx(-1.0, abs=2e-3) and d[1] == pytest.approx(-0.5, abs=2e-3)
    assert d[2] == pytest.approx(1.0, abs=1e-12) and d[3] == pytest.approx(0.5, abs=1e-12)


def test_implicit_samples_signs_agree_with_winding_numbers():
    s = icosphere(0.4, 4)
    smp = implicit_samples(s, n_surface=500, n_near=2000, n_uniform=2000, sigma=0.02, seed=3)
    assert smp.points.shape == (4500, 3) and smp.kind.tolist().count(1) == 2000
    off = smp.kind > 0
    np.testing.assert_array_equal(smp.sdf[off] < 0, inside(s, smp.points[off]))
    # against the analytic sphere: sign by radius, magnitude within the tessellation's sagitta
    radius = np.linalg.norm(smp.points[off], axis=1)
    sagitta = 0.4 - np.linalg.norm(s.triangles().mean(axis=1), axis=1).min()
    clear = np.abs(radius - 0.4) > sagitta
    np.testing.assert_array_equal(smp.sdf[off][clear] < 0, radius[clear] < 0.4)
    assert np.abs(np.abs(smp.sdf[off]) - np.abs(radius - 0.4)).max() <= sagitta + 1e-12
    surf = smp.kind == 0
    assert (smp.sdf[surf] == 0).all() and smp.occupancy[surf].all()
    np.testing.assert_allclose(np.linalg.norm(smp.normals[surf], axis=1), 1.0)
    near = smp.kind == 1
    assert np.std(smp.sdf[near]) == pytest.approx(0.02, rel=0.15)  # offsets of std sigma
    again = implicit_samples(s, n_surface=500, n_near=2000, n_uniform=2000, sigma=0.02, seed=3)
    np.testing.assert_array_equal(again.points, smp.points)


def test_scan_points_with_noise_holes_and_clutter():
    s = icosphere(0.5, 4)
    clean = scan_points(s, 5000, seed=0)
    assert clean.shape == (5000, 3) and point_to_surface(clean, s).max() < 1e-12
    noisy = scan_points(s, 5000, noise=0.003, seed=0)
    assert np.std(point_to_surface(noisy, s)) > 0.001
    holey = scan_points(s, 5000, n_holes=3, hole_radius=0.1, seed=1)
    assert holey.shape == (5000, 3)
    cluttered = scan_points(s, 5000, clutter=0.2, seed=0)
    far = point_to_surface(cluttered, s) > 0.02
    assert 0.1 < far.mean() <= 0.2
    # the holes are real: some part of the surface has no scan point near it, unlike a full scan
    from scipy.spatial import cKDTree

    v = icosphere(0.5, 3).vertices
    full = scan_points(s, 5000, seed=1)
    assert cKDTree(full).query(v)[0].max() < 0.04
    assert cKDTree(holey).query(v)[0].max() > 0.07


def test_cape_reader_on_files_written_from_synthetic_data(tmp_path):
    data = SyntheticCape(synthesize("smoke", seed=0, data_dir=tmp_path / "data", progress=False,
                                    overrides={"frames_per_action": 4, "interpolation_every": 2, "interpolation_offset": 1,
                                               "garments": "layer"}))
    ref = next(data.frame_refs())
    subject = data.subject(ref.subject)
    anny = AnnyBody(data.manifest["body_model"]["topology"])
    smpl = SMPLBody(anny.export_smpl_layout(tmp_path / "model.npz", torch.tensor([subject["shape"]])))
    seq = tmp_path / "cape" / ref.subject / ref.action
    seq.mkdir(parents=True)
    originals = []
    for r in [x for x in data.frame_refs(ref.subject) if x.action == ref.action and x.cloth_type == ref.cloth_type]:
        f = data.load(r)
        originals.append(f)
        keys = {"pose": f.pose.reshape(72), "transl": f.transl}
        keys["v_posed" if r.index % 2 == 0 else "v_cano"] = (f.clothed if r.index % 2 == 0 else f.canonical).vertices
        np.savez(seq / f"{ref.action}.{r.index:06d}.npz", **keys)
    frames = read_cape_sequence(seq, smpl)
    assert [f.index for f in frames] == [f.index for f in originals]
    for got, want in zip(frames, originals):
        # float32 storage: agreement to a few micrometres
        np.testing.assert_allclose(got.body.vertices, want.body.vertices, atol=2e-5)
        np.testing.assert_allclose(got.clothed.vertices, want.clothed.vertices, atol=2e-5)
        np.testing.assert_allclose(got.canonical.vertices, want.canonical.vertices, atol=2e-5)
    with pytest.raises(DatasetError, match="no CAPE frame files"):
        read_cape_sequence(tmp_path, smpl)
    np.savez(seq / f"{ref.action}.000999.npz", pose=np.zeros(69), transl=np.zeros(3), v_posed=np.zeros((1229, 3)))
    with pytest.raises(DatasetError, match="pose must have 72 values"):
        read_cape_sequence(seq, smpl)
