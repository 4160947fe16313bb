"""An open pose prior: a Gaussian mixture over the body model's poses, fitted by EM.

LVD's official body fit (``test_LVD_3Dscans.py``) weighs SMPLify's pose prior, an 8-component
Gaussian mixture over SMPL's 69 non-root axis-angle values. That mixture is fitted to licence-
bound motion capture, so it cannot ship; `fit_pose_mixture` fits the same kind of mixture to the
training subjects' poses of whatever body model is in use (its own EM, seeded), and a method
stores it with its checkpoint (`PoseMixture.to_state`).

`PoseMixture.penalty` is SMPLify's "max-mixture" energy, the negative log-likelihood of the
best-scoring component (smoother to optimise than the log of the sum); `log_likelihood` is the
mixture's exact log density, for checking the fit.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PoseMixture", "fit_pose_mixture", "pose_vectors"]

# SMPLify's mixture size
DEFAULT_COMPONENTS = 8


def pose_vectors(poses) -> np.ndarray:
    """(N, 69): the 23 non-root parts' axis-angle rotations of (N, 24, 3) poses, flattened (the
    root's rotation is the body's orientation in the world, which a pose prior must not judge)."""
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (24, 3):
        raise ValueError(f"poses must be (N, 24, 3) axis-angle rotations, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("poses contain NaN or inf")
    return p[:, 1:].reshape(len(p), -1)


@dataclass(frozen=True)
class PoseMixture:
    """A Gaussian mixture over `pose_vectors`: ``weights`` (K,) summing to 1, ``means`` (K, D),
    ``covariances`` (K, D, D) symmetric positive definite (D = 69)."""

    weights: np.ndarray
    means: np.ndarray
    covariances: np.ndarray

    def __post_init__(self):
        k, d = self.means.shape
        if self.weights.shape != (k,) or self.covariances.shape != (k, d, d):
            raise ValueError(f"mixture shapes disagree: weights {self.weights.shape}, means {self.means.shape}, "
                             f"covariances {self.covariances.shape}")
        if not np.isclose(self.weights.sum(), 1.0) or (self.weights < 0).any():
            raise ValueError("mixture weights must be non-negative and sum to 1")

    def _terms(self):
        """Per component: the precision's Cholesky factor L (P = L L^T) and the constant
        log w_k - log det(Sigma_k) / 2 - D log(2 pi) / 2."""
        chol = np.linalg.cholesky(self.covariances)  # Sigma = C C^T, so P = C^-T C^-1
        prec_chol = np.linalg.inv(chol).transpose(0, 2, 1)
        log_det = 2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(1)
        d = self.means.shape[1]
        return prec_chol, np.log(self.weights) - 0.5 * log_det - 0.5 * d * np.log(2 * np.pi)

    def component_log_densities(self, x: np.ndarray) -> np.ndarray:
        """(N, K): log w_k + log N(x_n; mu_k, Sigma_k) for (N, D) pose vectors."""
        prec_chol, const = self._terms()
        z = np.einsum("nkd,kde->nke", x[:, None, :] - self.means[None], prec_chol)
        return const[None] - 0.5 * np.square(z).sum(-1)

    def log_likelihood(self, poses) -> np.ndarray:
        """(N,): the mixture's log density of each of (N, 24, 3) poses (nats)."""
        logs = self.component_log_densities(pose_vectors(poses))
        top = logs.max(1, keepdims=True)
        return (top + np.log(np.exp(logs - top).sum(1, keepdims=True)))[:, 0]

    def penalty(self, rotations):
        """SMPLify's max-mixture energy of torch rotations (B, 24, 3): per pose, the minimum
        over components of 0.5 (x - mu_k)^T P_k (x - mu_k) - log w_k + log det(Sigma_k) / 2,
        x the non-root rotations flattened; (B,) differentiable in ``rotations``. (SMPLify's
        code adds a constant, D log(2 pi) / 2 less half the smallest log-determinant, which
        changes no gradient.)"""
        import torch

        prec_chol, const = self._terms()
        dev, dt = rotations.device, rotations.dtype
        x = rotations[:, 1:].reshape(len(rotations), -1)
        mu = torch.as_tensor(self.means, dtype=dt, device=dev)
        lk = torch.as_tensor(prec_chol, dtype=dt, device=dev)
        offset = torch.as_tensor(-const - 0.5 * self.means.shape[1] * np.log(2 * np.pi), dtype=dt, device=dev)
        z = torch.einsum("bkd,kde->bke", x[:, None, :] - mu[None], lk)
        return (0.5 * z.square().sum(-1) + offset[None]).min(1).values

    def to_state(self) -> dict:
        """The mixture as tensors, for a weights-only checkpoint."""
        import torch

        return {"weights": torch.from_numpy(self.weights.copy()), "means": torch.from_numpy(self.means.copy()),
                "covariances": torch.from_numpy(self.covariances.copy())}

    @classmethod
    def from_state(cls, state: dict) -> PoseMixture:
        """The mixture `to_state` wrote."""
        import torch

        return cls(*(torch.as_tensor(state[k]).double().cpu().numpy() for k in ("weights", "means", "covariances")))


def fit_pose_mixture(poses, n_components: int = DEFAULT_COMPONENTS, *, seed: int = 0, iterations: int = 300,
                     tolerance: float = 1e-6, covariance_floor: float = 1e-4) -> PoseMixture:
    """Fit a ``n_components`` Gaussian mixture with full covariances to (N, 24, 3) poses
    (`pose_vectors`) by expectation-maximisation: means started at a seeded k-means++ draw of
    the poses, stopped when the mean log-likelihood gains less than ``tolerance`` nats (or after
    ``iterations``). ``covariance_floor`` (rad^2) is added to every covariance's diagonal: a
    joint the training motions never turn would otherwise make a covariance singular."""
    x = pose_vectors(poses)
    n, d = x.shape
    if n_components < 1:
        raise ValueError(f"n_components must be >= 1, got {n_components}")
    if n < n_components:
        raise ValueError(f"{n} poses cannot fit a mixture of {n_components} components")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    rng = np.random.default_rng(seed)
    means = _kmeans_plus_plus(x, n_components, rng)
    # hard assignment to the nearest start, then EM from those responsibilities
    nearest = np.square(x[:, None] - means[None]).sum(-1).argmin(1)
    resp = np.eye(n_components)[nearest]
    previous = -np.inf
    mixture = None
    for _ in range(iterations):
        mixture = _m_step(x, resp, covariance_floor)
        logs = mixture.component_log_densities(x)
        top = logs.max(1, keepdims=True)
        log_total = top + np.log(np.exp(logs - top).sum(1, keepdims=True))
        resp = np.exp(logs - log_total)
        mean_ll = float(log_total.mean())
        if mean_ll - previous < tolerance:
            break
        previous = mean_ll
    return mixture


def _kmeans_plus_plus(x: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k starting means drawn from ``x`` with probability proportional to the squared distance
    to the nearest mean drawn so far (Arthur and Vassilvitskii's seeding)."""
    centres = [x[rng.integers(len(x))]]
    for _ in range(1, k):
        d2 = np.min([np.square(x - c).sum(1) for c in centres], axis=0)
        total = d2.sum()
        centres.append(x[rng.choice(len(x), p=d2 / total)] if total > 0 else x[rng.integers(len(x))])
    return np.stack(centres)


def _m_step(x: np.ndarray, resp: np.ndarray, floor: float) -> PoseMixture:
    """The mixture that maximises the expected log-likelihood under responsibilities ``resp``
    (N, K); a component that lost every pose keeps a tiny weight and the data's spread."""
    n, d = x.shape
    counts = resp.sum(0) + 1e-10
    weights = counts / counts.sum()
    means = (resp.T @ x) / counts[:, None]
    covs = np.empty((len(counts), d, d))
    for k in range(len(counts)):
        diff = x - means[k]
        covs[k] = (resp[:, k, None] * diff).T @ diff / counts[k] + floor * np.eye(d)
    return PoseMixture(weights, means, covs)
