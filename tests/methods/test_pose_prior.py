"""The open pose prior (`methods.pose_prior`) and LVD's official body fit
(`body_fitting.fit_to_vertices_official`), on known answers."""
import numpy as np
import pytest
import torch

from avatarbench.methods.pose_prior import PoseMixture, fit_pose_mixture, pose_vectors


def _poses(vectors: np.ndarray) -> np.ndarray:
    """(N, 24, 3) poses with a zero root and the given (N, 69) non-root rotations."""
    return np.concatenate([np.zeros((len(vectors), 1, 3)), vectors.reshape(len(vectors), 23, 3)], axis=1)


@pytest.fixture(scope="module")
def two_clusters():
    """400 poses from two well-separated Gaussians in 69 dimensions, 3 to 1."""
    rng = np.random.default_rng(0)
    mu_a, mu_b = np.full(69, 0.3), np.full(69, -0.3)
    x = np.concatenate([mu_a + 0.05 * rng.standard_normal((300, 69)), mu_b + 0.02 * rng.standard_normal((100, 69))])
    return _poses(x), mu_a, mu_b


def test_em_recovers_two_separated_clusters(two_clusters):
    poses, mu_a, mu_b = two_clusters
    mixture = fit_pose_mixture(poses, 2, seed=3, covariance_floor=1e-6)
    big, small = np.argsort(-mixture.weights)
    assert mixture.weights[big] == pytest.approx(0.75, abs=1e-6)
    assert np.abs(mixture.means[big] - mu_a).max() < 0.03 and np.abs(mixture.means[small] - mu_b).max() < 0.02
    # the per-axis variances are the clusters' (0.05^2 and 0.02^2) to within sampling noise
    assert np.median(np.diagonal(mixture.covariances[big])) == pytest.approx(0.05 ** 2, rel=0.2)
    assert np.median(np.diagonal(mixture.covariances[small])) == pytest.approx(0.02 ** 2, rel=0.2)
    same = fit_pose_mixture(poses, 2, seed=3, covariance_floor=1e-6)
    np.testing.assert_array_equal(same.means, mixture.means)  # seeded: the same fit again


def test_the_mixture_likes_its_own_training_poses_more_than_uniform_ones(two_clusters):
    poses, *_ = two_clusters
    mixture = fit_pose_mixture(poses, 8, seed=0)
    uniform = _poses(np.random.default_rng(1).uniform(-np.pi, np.pi, (400, 69)))
    own, other = mixture.log_likelihood(poses), mixture.log_likelihood(uniform)
    assert own.min() > other.max()
    # the energy the fit minimises ranks them the same way, and is differentiable
    rot = torch.tensor(np.concatenate([poses[:5], uniform[:5]]), requires_grad=True)
    energy = mixture.penalty(rot)
    assert energy[:5].max() < energy[5:].min()
    energy.sum().backward()
    assert torch.isfinite(rot.grad).all() and rot.grad[:, 0].abs().max() == 0  # the root is not judged


def test_the_mixture_is_exact_for_one_gaussian_and_round_trips_through_a_checkpoint():
    from scipy.stats import multivariate_normal

    from avatarbench.methods.checkpoint import state_from_bytes, state_to_bytes

    rng = np.random.default_rng(2)
    cov = np.diag(rng.uniform(0.01, 0.1, 69))
    mixture = PoseMixture(np.ones(1), np.zeros((1, 69)), cov[None])
    poses = _poses(rng.standard_normal((3, 69)) * 0.1)
    expected = multivariate_normal(np.zeros(69), cov).logpdf(pose_vectors(poses))
    np.testing.assert_allclose(mixture.log_likelihood(poses), expected, rtol=1e-10)
    # SMPLify's energy is the negative log density without its 2 pi term
    energy = mixture.penalty(torch.as_tensor(poses)).numpy()
    np.testing.assert_allclose(energy, -expected - 0.5 * 69 * np.log(2 * np.pi), rtol=1e-10)
    back = PoseMixture.from_state(state_from_bytes(state_to_bytes(mixture.to_state())))
    np.testing.assert_array_equal(back.covariances, mixture.covariances)


def test_bad_poses_and_sizes_are_named():
    with pytest.raises(ValueError, match=r"\(N, 24, 3\)"):
        pose_vectors(np.zeros((4, 23, 3)))
    with pytest.raises(ValueError, match="NaN"):
        pose_vectors(np.full((4, 24, 3), np.nan))
    with pytest.raises(ValueError, match="3 poses cannot fit a mixture of 8"):
        fit_pose_mixture(np.zeros((3, 24, 3)), 8)


@pytest.fixture(scope="module")
def truth(body):
    """A posed, shaped, moved Anny body: its parameters and vertices."""
    from avatarbench.datasets.actions import action_poses
    from avatarbench.methods.body_fitting import BodyParams

    shape = torch.tensor([[0.4, 0.7, 0.5, 0.6, 0.5, 0.4]], dtype=torch.float64)
    rot, _ = action_poses("random_pose", 1, body.rest_joints(shape)[0].numpy(), phase=0.21)
    transl = torch.tensor([[0.0, 0.9, 0.1]], dtype=torch.float64)
    posed = body.pose(shape, torch.as_tensor(rot), transl)
    v = posed.vertices[0].numpy()
    return BodyParams(shape[0].numpy(), np.asarray(rot)[0], transl[0].numpy(), v, posed.joints[0].numpy())


def test_the_official_fit_from_the_true_parameters_stays_there(body, truth):
    from avatarbench.methods.body_fitting import fit_to_vertices_official

    prior = PoseMixture(np.ones(1), np.zeros((1, 69)), 0.1 * np.eye(69)[None])
    fit = fit_to_vertices_official(body, truth.vertices, init=truth, pose_prior=prior, steps=60, lr=1e-3,
                                   shape_weight=0.0)
    error = np.linalg.norm(fit.vertices - truth.vertices, axis=1)
    assert error.mean() < 2e-3  # Adam's first steps move every parameter by about lr, then back


def test_the_official_fit_finds_a_scaled_and_moved_body_from_rest(body, truth):
    from avatarbench.methods.body_fitting import fit_to_vertices_official, initial_params

    centre = truth.vertices.mean(0)
    target = centre + 1.05 * (truth.vertices - centre)  # 5% larger: the official fit's scale absorbs it
    start = np.linalg.norm(initial_params(body, centre).vertices - target, axis=1).mean()
    fit = fit_to_vertices_official(body, target, steps=300, shape_weight=0.0)
    error = np.linalg.norm(fit.vertices - target, axis=1).mean()
    assert error < 0.2 * start and error < 0.02  # metres: from the rest pose to within 2 cm
