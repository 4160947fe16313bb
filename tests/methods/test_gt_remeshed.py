"""`gt-remeshed` on a sphere: the grid's spacing, the surface kept, and the Chamfer floor that
halves with the spacing."""
import numpy as np
import pytest

from avatarbench.geometry import icosphere
from avatarbench.methods.gt_remeshed import GroundTruthRemeshed
from avatarbench.methods.params import ParameterError
from avatarbench.methods.queries import AvatarQuery
from avatarbench.metrics.distances import nearest_neighbor, point_to_surface
from avatarbench.metrics.volume import mesh_volume
from tests.reference import sphere_volume

RADIUS = 0.3  # metres, a torso-sized ball
CENTRE = np.array([0.013, -0.021, 0.9])  # off the origin, so the grid is not symmetric about it


def _query(mesh) -> AvatarQuery:
    eye = np.tile(np.eye(4), (24, 1, 1))
    return AvatarQuery(np.zeros((24, 3)), np.zeros(3), eye, np.zeros((24, 3)), oracle_mesh=mesh)


def _remeshed(spacing_cm: float):
    gt = icosphere(RADIUS, subdivisions=6, center=CENTRE)
    method = GroundTruthRemeshed(spacing_cm=spacing_cm)
    method.fit(None)
    return gt, method.predict(_query(gt))


@pytest.mark.parametrize("spacing_cm", [2.0, 1.0])
def test_vertices_lie_on_grid_edges_of_the_spacing_and_on_the_surface(spacing_cm):
    gt, mesh = _remeshed(spacing_cm)
    v = np.asarray(mesh.vertices)
    # marching-cubes vertices sit on grid edges: two of their three coordinates on grid lines, which
    # lie a whole number of steps from the sphere's box centre (CENTRE)
    steps = (v - CENTRE) / (spacing_cm / 100.0)
    on_line = np.abs(steps - np.round(steps)) < 1e-4  # VTK returns float32 points
    assert (on_line.sum(1) >= 2).all()
    # an exact SDF: marching cubes puts each vertex within a small share of a step of the surface
    gap_cm = point_to_surface(v, gt) * 100.0
    assert gap_cm.max() < 0.1 * spacing_cm
    assert mesh_volume(mesh) == pytest.approx(sphere_volume(RADIUS), rel=0.01)


def test_the_chamfer_floor_is_a_share_of_the_spacing_and_halves_with_it():
    floors = []
    for spacing_cm in (2.0, 1.0):
        gt, mesh = _remeshed(spacing_cm)
        d = nearest_neighbor(np.asarray(gt.vertices), np.asarray(mesh.vertices))[0] * 100.0
        # a point on the surface is at most half a cell diagonal from the nearest cell-edge vertex
        assert d.max() < np.sqrt(3) / 2 * spacing_cm
        assert 0.15 * spacing_cm < d.mean() < 0.5 * spacing_cm
        floors.append(d.mean())
    assert floors[1] / floors[0] == pytest.approx(0.5, abs=0.1)


def test_without_the_ground_truth_or_with_a_bad_spacing_it_says_so():
    method = GroundTruthRemeshed()
    with pytest.raises(ValueError, match="needs the harness to pass the ground truth"):
        method.predict(_query(None))
    with pytest.raises((ValueError, ParameterError), match="spacing_cm must be positive"):
        GroundTruthRemeshed(spacing_cm=0.0)
    with pytest.raises((ValueError, ParameterError), match="margin_cm must be >= 0"):
        GroundTruthRemeshed(margin_cm=-1.0)
    # a margin under two cells grows to two: the border clamp does not cut the sphere
    gt = icosphere(RADIUS, subdivisions=4, center=CENTRE)
    tight = GroundTruthRemeshed(spacing_cm=4.0, margin_cm=0.0).predict(_query(gt))
    assert tight.validate().is_watertight
    assert mesh_volume(tight) == pytest.approx(mesh_volume(gt), rel=0.05)
    assert not GroundTruthRemeshed.spec.ranked  # it reads the ground truth
