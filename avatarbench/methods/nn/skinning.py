"""Inverse and forward skinning networks (MetaAvatar supplementary Sec. 1; LEAP, SCANimate).

The inverse network maps a posed point to weights over the 24 parts; the point is
canonicalised by inverse LBS with the frame's bone transforms, x_hat = (sum_b w_b B_b)^-1 x.
The forward network maps a canonical point to weights that pose it back. Both are trained on
posed clothed points of the training subjects with

    L = L_r + L_s + 10 L_skin

L_r: mean l2 distance between x and its re-projection (forward LBS of x_hat with the forward
weights); L_s: mean l1 distance between forward and inverse weights; L_skin: mean l1 distance of
both to the weights of the nearest point on the posed minimally-clothed body (barycentric).

Deviation from the official networks, which condition both on the point cloud through a
convolutional point encoder with tri-plane features: the inverse network here reads the point
in each bone's frame (the frame's bone transforms are known, as in CAPE's registrations) and
the forward network the canonical point's positional encoding, which is cheaper to evaluate.
Trained from scratch for 300 CPU steps, both this and a PointNet-conditioned variant still
left about 7 cm mean canonicalisation error on held-out poses; learning corrections of the
nearest body point's weights (``body_prior``) gives about 0.02 cm in the same steps.

Layers keep PyTorch's default initialisation, as the official skinning decoders do (He-normal
appears in the official code only outside them). `train_skinning` can select the state of
lowest validation loss on held-out frames, as the official training keeps its best checkpoint.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from avatarbench.datasets.lbs import skin
from avatarbench.methods.nn.encoding import encoded_size, positional_encoding
from avatarbench.methods.nn.mlp import MLP
from avatarbench.methods.nn.progress import progress as progress_bar

__all__ = ["InverseSkinningNet", "ForwardSkinningNet", "SkinningModel", "SkinningSample", "BodyWeightsPrior", "unskin",
           "with_body_prior",
           "train_skinning", "SkinningRun", "validation_batches", "validation_loss", "SKINNING_LOSS_WEIGHTS"]

SKINNING_LOSS_WEIGHTS = {"r": 1.0, "s": 1.0, "skin": 10.0}


def unskin(points: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Inverse LBS: canonical points x_hat with (sum_b w_b B_b) x_hat = x.

    ``points`` (B, N, 3), ``weights`` (B, N, J), ``transforms`` (B, J, 4, 4) -> (B, N, 3)."""
    blended = torch.einsum("bnj,bjrc->bnrc", weights, transforms)
    return torch.linalg.solve(blended[..., :3, :3], (points - blended[..., :3, 3])[..., None])[..., 0]


def with_body_prior(logits: torch.Tensor, prior: torch.Tensor | None) -> torch.Tensor:
    """softmax(logits + log(prior)): the network's output is a correction of the prior's
    weights (exactly the prior while the last layer is zero)."""
    if prior is not None:
        logits = logits + torch.log(prior.clamp(min=0) + 1e-4)
    return torch.softmax(logits, dim=-1)


class InverseSkinningNet(nn.Module):
    """(posed points (B, N, 3), bone transforms (B, J, 4, 4)[, prior (B, N, J)]) -> weights (B, N, J).

    The network reads the point in each bone's rest frame, B_b^-1 x (J x 3 features): where
    bone b moves the point, that is its canonical position, so the input is locally
    pose-invariant (NASA's and LEAP's per-bone coordinates). With ``prior`` weights it learns
    a correction of them (`with_body_prior`)."""

    def __init__(self, n_parts: int = 24, width: int = 128, n_hidden: int = 3, zero_last: bool = False):
        super().__init__()
        self.mlp = MLP(3 * n_parts, width, n_hidden, n_parts, zero_last=zero_last)

    def forward(self, points: torch.Tensor, transforms: torch.Tensor,
                prior: torch.Tensor | None = None) -> torch.Tensor:
        inv = torch.linalg.inv(transforms)
        local = torch.einsum("bjrc,bnc->bnjr", inv[..., :3, :3], points) + inv[:, None, :, :3, 3]
        return with_body_prior(self.mlp(local.flatten(-2)), prior)


class ForwardSkinningNet(nn.Module):
    """(canonical points (B, N, 3)[, prior (B, N, J)]) -> weights (B, N, J): an MLP on a
    positional encoding of the point."""

    def __init__(self, n_parts: int = 24, width: int = 128, n_hidden: int = 3, n_frequencies: int = 4,
                 zero_last: bool = False):
        super().__init__()
        self.n_frequencies = n_frequencies
        self.mlp = MLP(encoded_size(3, n_frequencies), width, n_hidden, n_parts, zero_last=zero_last)

    def forward(self, points: torch.Tensor, prior: torch.Tensor | None = None) -> torch.Tensor:
        return with_body_prior(self.mlp(positional_encoding(points, self.n_frequencies)), prior)


class SkinningModel(nn.Module):
    """The inverse and forward networks together.

    ``body_prior=True``: both learn corrections of the weights of the nearest point on the
    subject's minimally-clothed body (posed for the inverse network, canonical for the forward
    one), which the body-model registration every frame comes with provides; the callers then
    pass ``prior`` weights (`BodyWeightsPrior`). ``False``: from scratch, as the paper.
    """

    def __init__(self, n_parts: int = 24, width: int = 128, n_hidden: int = 3, body_prior: bool = False):
        super().__init__()
        self.body_prior = body_prior
        self.inverse = InverseSkinningNet(n_parts, width, n_hidden, zero_last=body_prior)
        self.forward_net = ForwardSkinningNet(n_parts, width, n_hidden, zero_last=body_prior)

    def _check_prior(self, prior: torch.Tensor | None) -> None:
        if self.body_prior and prior is None:
            raise ValueError("this skinning model learns corrections of body-prior weights: pass prior=")

    def canonicalize(self, posed: torch.Tensor, transforms: torch.Tensor, prior: torch.Tensor | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """Posed points (B, N, 3) -> canonical points (B, N, 3) and the inverse weights."""
        self._check_prior(prior)
        w = self.inverse(posed, transforms, prior)
        return unskin(posed, w, transforms), w

    def forward_weights(self, canonical: torch.Tensor, prior: torch.Tensor | None = None) -> torch.Tensor:
        """Forward skinning weights (B, N, J) of canonical points (B, N, 3)."""
        self._check_prior(prior)
        return self.forward_net(canonical, prior)

    def repose(self, canonical: torch.Tensor, transforms: torch.Tensor, prior: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Forward LBS of canonical points with the forward weights; returns points and weights."""
        w = self.forward_weights(canonical, prior)
        return skin(canonical, w, transforms), w

    def cycle(self, posed: torch.Tensor, transforms: torch.Tensor, prior: torch.Tensor | None = None,
              canonical_prior=None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Canonicalise then re-pose: canonical points, inverse weights, re-posed points and
        forward weights. ``canonical_prior``: a function of the canonical points giving the
        forward prior (for ``body_prior`` models)."""
        canonical, w_inv = self.canonicalize(posed, transforms, prior)
        fwd_prior = canonical_prior(canonical.detach()) if canonical_prior is not None else None
        reposed, w_fwd = self.repose(canonical, transforms, fwd_prior)
        return canonical, w_inv, reposed, w_fwd

    def reprojection_distance(self, posed: torch.Tensor, transforms: torch.Tensor, *, prior: torch.Tensor | None = None,
                              canonical_prior=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Canonical points (B, N, 3) and each point's re-projection distance ||x - x_bar||
        (B, N), in the input's units (see `cycle`)."""
        canonical, _, reposed, _ = self.cycle(posed, transforms, prior, canonical_prior)
        return canonical, (reposed - posed).norm(dim=-1)

    def losses(self, posed: torch.Tensor, transforms: torch.Tensor, target_weights: torch.Tensor, *,
               prior: torch.Tensor | None = None, canonical_prior=None,
               weights: dict[str, float] = SKINNING_LOSS_WEIGHTS) -> dict[str, torch.Tensor]:
        """L_r, L_s, L_skin (module docstring) and their weighted ``total``."""
        _, w_inv, reposed, w_fwd = self.cycle(posed, transforms, prior, canonical_prior)
        terms = {
            "r": (reposed - posed).norm(dim=-1).mean(),
            "s": (w_fwd - w_inv).abs().sum(-1).mean(),
            "skin": ((w_inv - target_weights).abs().sum(-1) + (w_fwd - target_weights).abs().sum(-1)).mean(),
        }
        terms["total"] = sum(weights[k] * terms[k] for k in ("r", "s", "skin"))
        return terms


class BodyWeightsPrior:
    """Skinning weights of the closest point on a body surface, interpolated barycentrically
    from the body's per-vertex ``weights`` (V, J): ``prior(points (N, 3)) -> (N, J)``."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, weights: np.ndarray):
        from avatarbench.geometry import Mesh
        from avatarbench.metrics.distances import SurfaceIndex

        self.vertices, self.faces, self.weights = np.asarray(vertices, np.float64), faces, weights
        self.index = SurfaceIndex(Mesh(self.vertices, faces))

    def __call__(self, points: np.ndarray) -> np.ndarray:
        _, face, closest = self.index.closest(np.asarray(points, dtype=np.float64))
        tri = self.vertices[self.faces[face]]
        a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
        v0, v1, v2 = b - a, c - a, closest - a
        d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
        d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
        det = d00 * d11 - d01 * d01
        det = np.where(np.abs(det) > 1e-30, det, 1.0)
        l1 = (d11 * d20 - d01 * d21) / det
        l2 = (d00 * d21 - d01 * d20) / det
        bary = np.clip(np.stack([1 - l1 - l2, l1, l2], 1), 0.0, 1.0)
        bary /= bary.sum(1, keepdims=True)
        return np.einsum("nk,nkj->nj", bary, self.weights[self.faces[face]])

    def of_tensor(self, points: torch.Tensor) -> torch.Tensor:
        """The prior of (N, 3) or (1, N, 3) torch points, as a tensor of the same layout."""
        flat = points.detach().reshape(-1, 3).double().cpu().numpy()
        w = torch.as_tensor(self(flat), dtype=points.dtype, device=points.device)
        return w.reshape(*points.shape[:-1], -1)


@dataclass(frozen=True, eq=False)
class SkinningSample:
    """Training data of one posed frame: points (P, 3) on or near the posed clothed surface,
    their target weights (P, J) (the nearest posed-body point's), the frame's bone transforms
    (J, 4, 4), and the subject's canonical body prior (for models with ``body_prior``)."""

    points: np.ndarray
    target_weights: np.ndarray
    transforms: np.ndarray
    canonical_prior: BodyWeightsPrior | None = None


def _batch_prior(priors: list[BodyWeightsPrior]):
    def prior(canonical: torch.Tensor) -> torch.Tensor:
        return torch.stack([p.of_tensor(c) for p, c in zip(priors, canonical)])
    return prior


@dataclass
class SkinningRun:
    """What `train_skinning` did: the training loss per step; with validation, the validation
    curve as (steps taken, loss) pairs and the step count of the state it returned (the one of
    lowest validation loss), else ``best_step`` None (the last state)."""

    losses: list[float]
    validation: list[tuple[int, float]]
    best_step: int | None = None


def _batch(samples: list[SkinningSample], pick, rng: np.random.Generator, n_points: int, body_prior: bool,
           device: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict]:
    pts, tw, tr = [], [], []
    for i in pick:
        s = samples[i]
        idx = rng.choice(len(s.points), size=n_points, replace=len(s.points) < n_points)
        pts.append(s.points[idx]), tw.append(s.target_weights[idx]), tr.append(s.transforms)
    as_t = lambda a: torch.as_tensor(np.stack(a), dtype=torch.float32, device=device)  # noqa: E731
    target = as_t(tw)
    extra = {"prior": target, "canonical_prior": _batch_prior([samples[i].canonical_prior for i in pick])} \
        if body_prior else {}
    return as_t(pts), as_t(tr), target, extra


def train_skinning(model: SkinningModel, samples: list[SkinningSample], *, steps: int, lr: float = 1e-4,
                   batch_frames: int = 12, n_points: int = 2048, seed: int = 0, device: str = "cpu",
                   progress: bool | None = None, validation: list[SkinningSample] | None = None,
                   eval_every: int = 0) -> SkinningRun:
    """Adam on L = L_r + L_s + 10 L_skin over random mini-batches of frames and points
    (the supplementary: lr 1e-4, 12 frames per batch). With a ``body_prior`` model the inverse
    prior of a training point is its target (the nearest posed-body weights) and the forward
    prior comes from each sample's ``canonical_prior``. ``progress``: show a bar (default: on
    an interactive terminal).

    ``validation`` (samples of held-out subjects) with ``eval_every`` > 0: model selection as
    the official code's (it keeps the checkpoint of best validation metric): after every
    ``eval_every`` steps and after the last, L on a fixed batch (``n_points`` points of every
    validation sample, drawn once from a stream of its own, so the training batches are those
    of a run without validation) and the model ends at the state of lowest validation loss
    (the earliest on a tie). Returns a `SkinningRun`."""
    if not samples:
        raise ValueError("train_skinning: no training frames")
    if model.body_prior and any(s.canonical_prior is None for s in samples + list(validation or ())):
        raise ValueError("train_skinning: a body-prior model needs every sample's canonical_prior")
    if validation is not None:
        if not validation:
            raise ValueError("train_skinning: validation is empty (no held-out frames)")
        if eval_every < 1:
            raise ValueError(f"train_skinning: eval_every must be >= 1 with validation, got {eval_every}")
    rng = np.random.default_rng(seed)
    model.to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    run = SkinningRun([], [])
    fixed = None if validation is None else \
        validation_batches(validation, n_points=n_points, batch_frames=batch_frames, seed=seed,
                           body_prior=model.body_prior, device=device)
    best_state = None
    for step in progress_bar(range(steps), "skinning networks", enabled=progress):
        pick = rng.choice(len(samples), size=min(batch_frames, len(samples)), replace=False)
        pts, tr, target, extra = _batch(samples, pick, rng, n_points, model.body_prior, device)
        loss = model.losses(pts, tr, target, **extra)["total"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        run.losses.append(float(loss.detach()))
        done = step + 1
        if fixed is not None and (done % eval_every == 0 or done == steps):
            value = validation_loss(model, fixed)
            model.train()
            run.validation.append((done, value))
            if best_state is None or value < min(v for _, v in run.validation[:-1]):
                run.best_step = done
                best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    if best_state is not None:
        model.load_state_dict(best_state)
    model.eval()
    return run


def validation_batches(validation: list[SkinningSample], *, n_points: int, batch_frames: int, seed: int,
                       body_prior: bool, device: str = "cpu") -> list[tuple]:
    """The fixed validation batch of `train_skinning`: ``n_points`` points of every sample, in
    chunks of ``batch_frames`` samples, drawn from a stream seeded by (``seed``, 1), apart from
    the training stream, so that the training batches are those of a run without validation."""
    rng = np.random.default_rng([seed, 1])
    order = range(len(validation))
    return [_batch(validation, order[s:s + batch_frames], rng, n_points, body_prior, device)
            for s in range(0, len(validation), batch_frames)]


def validation_loss(model: SkinningModel, batches: list[tuple]) -> float:
    """L = L_r + L_s + 10 L_skin over ``batches`` (as `train_skinning` builds them: points,
    transforms, target weights, prior arguments), weighted by their frame counts."""
    model.eval()
    total, count = 0.0, 0
    with torch.no_grad():
        for pts, tr, target, extra in batches:
            total += float(model.losses(pts, tr, target, **extra)["total"]) * len(pts)
            count += len(pts)
    return total / count
