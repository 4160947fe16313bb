"""Fitting a body model to vertices or to a scan by gradient descent through `BodyModel.pose`.

The stages LVD's registration uses (its Table 2), shared with the no-correspondence baseline:

* `fit_to_vertices`: shape, pose and translation so that the model's vertices match target
  vertices of the same topology (LVD's converged vertices): mean squared vertex distance;
* `fit_to_vertices_official`: the same fit as LVD's official code does it: Adam on the mean
  absolute vertex error with a scale, a pose prior (`avatarbench.methods.pose_prior`) and a
  shape term;
* `fit_to_scan`: the same parameters refined (or, without correspondences, found from the rest
  pose) by minimising the symmetric squared Chamfer distance to the scan points, with an
  optional pull towards target vertices and a small pose-magnitude prior;
* `fit_displacements` ("+D"): free per-vertex offsets on top of the fitted body, minimising the
  Chamfer distance to the scan with a Laplacian smoothness and an offset-magnitude penalty.

Shapes are the model's shape vectors; Anny's phenotypes live in [0, 1] and are optimised
through a logit. Optimisation is L-BFGS (the official fit: Adam), in float64, on CPU or the
given device.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

__all__ = ["BodyParams", "fit_to_vertices", "fit_to_vertices_official", "fit_to_scan", "fit_displacements",
           "chamfer_squared", "shape_codec",
           "initial_params", "uniform_laplacian", "BODY_FIT_DEVICE"]

# Where methods run their body fits, whatever their own device: the body models keep their
# tensors on the CPU (Anny's model is built once per topology and shared by the process), so a
# fit's parameters live there too. A CUDA method hands its converged vertices over as numpy.
BODY_FIT_DEVICE = "cpu"


@dataclass(frozen=True)
class BodyParams:
    """A body fit: shape (S,), axis-angle rotations (24, 3), translation (3,), the posed
    vertices (V, 3) and joints (24, 3) they give, metres; ``displacements`` (V, 3) for +D."""

    shape: np.ndarray
    rotations: np.ndarray
    transl: np.ndarray
    vertices: np.ndarray
    joints: np.ndarray
    displacements: np.ndarray | None = None
    final_loss: float = float("nan")


def shape_codec(body):
    """(to unconstrained, from unconstrained) maps of shape vectors: Anny's phenotypes live in
    [0, 1] and are optimised through a logit; other models' shapes are unbounded."""
    from avatarbench.datasets.anny_body import AnnyBody

    if isinstance(body, AnnyBody):
        return (lambda s: torch.logit(s.clamp(1e-4, 1 - 1e-4))), torch.sigmoid
    return (lambda s: s), (lambda z: z)


def initial_params(body, centre: np.ndarray | None = None) -> BodyParams:
    """The model's default shape in its rest pose, translated so its vertex centroid is at
    ``centre`` (metres; default: where the model puts it)."""
    shape = body.default_shape()[0]
    posed = body.pose(shape[None], torch.zeros(1, 24, 3, dtype=torch.float64))
    v = posed.vertices[0].detach().cpu().numpy()
    transl = np.zeros(3) if centre is None else np.asarray(centre, dtype=np.float64) - v.mean(0)
    return BodyParams(shape.detach().cpu().numpy(), np.zeros((24, 3)), transl, v + transl,
                      posed.joints[0].detach().cpu().numpy() + transl)


def chamfer_squared(a: torch.Tensor, b: torch.Tensor, chunk: int = 4096) -> tuple[torch.Tensor, torch.Tensor]:
    """Squared distances from each point of ``a`` (N, 3) to its nearest in ``b`` (M, 3) and back:
    ((N,), (M,)), differentiable in both (nearest neighbours found without gradient)."""
    with torch.no_grad():  # the search in float32: 2x faster, and ties do not matter
        a32, b32 = a.float(), b.float()
        ab = torch.cat([torch.cdist(a32[i:i + chunk], b32).argmin(1) for i in range(0, len(a), chunk)])
        ba = torch.cat([torch.cdist(b32[i:i + chunk], a32).argmin(1) for i in range(0, len(b), chunk)])
    return (a - b[ab]).square().sum(-1), (b - a[ba]).square().sum(-1)


def _optimise(body, init: BodyParams, loss_fn, steps: int, device, pose_prior: float) -> BodyParams:
    """L-BFGS (strong Wolfe line search) over shape, pose and translation: the losses here are
    smooth least squares, where it converges in far fewer model evaluations than Adam (fitting
    a body to its own vertices: 1.2 mm after 300 evaluations vs 7.9 mm with Adam)."""
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    dev = torch.device(device)
    encode, decode = shape_codec(body)
    z = encode(torch.tensor(init.shape[None], dtype=torch.float64, device=dev)).detach().requires_grad_(True)
    rot = torch.tensor(init.rotations[None], dtype=torch.float64, device=dev, requires_grad=True)
    transl = torch.tensor(init.transl[None], dtype=torch.float64, device=dev, requires_grad=True)

    def total():
        posed = body.pose(decode(z), rot, transl)
        return loss_fn(posed.vertices[0]) + pose_prior * rot[:, 1:].square().sum(-1).mean()

    if steps:
        opt = torch.optim.LBFGS([z, rot, transl], lr=1.0, max_iter=steps, history_size=50,
                                line_search_fn="strong_wolfe", tolerance_grad=1e-10, tolerance_change=1e-14)

        def closure():
            opt.zero_grad(set_to_none=True)
            loss = total()
            loss.backward()
            return loss

        opt.step(closure)
    with torch.no_grad():
        posed = body.pose(decode(z), rot, transl)
        final = float(loss_fn(posed.vertices[0]))
    return BodyParams(decode(z)[0].detach().cpu().numpy(), rot[0].detach().cpu().numpy(),
                      transl[0].detach().cpu().numpy(), posed.vertices[0].cpu().numpy(),
                      posed.joints[0].cpu().numpy(), final_loss=final)


def fit_to_vertices(body, target: np.ndarray, *, init: BodyParams | None = None, steps: int = 500,
                    pose_prior: float = 0.0, device: str = "cpu") -> BodyParams:
    """Shape, pose and translation whose vertices best match ``target`` (V, 3) metres, vertex by
    vertex (mean squared distance). Starts from ``init`` or the default shape at rest centred
    on the target."""
    target = _points(target, "target vertices")
    if len(target) != body.n_vertices:
        raise ValueError(f"target has {len(target)} vertices, the body model {body.n_vertices}")
    init = init or initial_params(body, target.mean(0))
    t = torch.as_tensor(target, dtype=torch.float64, device=torch.device(device))
    return _optimise(body, init, lambda v: (v - t).square().sum(-1).mean(), steps, device, pose_prior)


def fit_to_vertices_official(body, target: np.ndarray, *, init: BodyParams | None = None, pose_prior=None,
                             steps: int = 500, lr: float = 0.1, shape_weight: float = 0.01, prior_weight: float = 1e-8,
                             unit_m: float | None = None, scale_init: float = 1.0,
                             device: str = "cpu") -> BodyParams:
    """LVD's official fit of the body model to its converged vertices (``test_LVD_3Dscans.py``
    of enriccorona/LVD): Adam over shape, pose, translation and a scale s, the learning rate
    ``lr`` decaying linearly to 0 over ``steps``, minimising

        mean |target - (c + s (V(shape, pose) + t - c))|   (L1 over every coordinate)
        + prior_weight x E_prior(pose) + shape_weight x mean (shape - default shape)^2

    from the default shape at rest, centred on the target (or from ``init``), with s = 1. The
    scale is optimised as q = ``scale_init`` x s, as the official parameter starting at
    ``scale_init`` (1 for scans, 90 for images, which map metres to render units): Adam's
    step is a fixed size in the parameter, so this sets how fast s may move (lr / scale_init).
    Distances are in the official code's units, so the two weights mean what they mean there:
    ``unit_m`` metres (the image variant's render units), or by default the scan script's
    normalised units (the target's height / 1.5); the scale acts about the target's centroid c (the
    official normalised frame's origin). E_prior is ``pose_prior``'s max-mixture energy
    (`avatarbench.methods.pose_prior.PoseMixture.penalty`; None: no pose prior). The body's
    shape vector stands for SMPL's betas (the default shape for beta = 0). The returned
    vertices include the scale."""
    target = _points(target, "target vertices")
    if len(target) != body.n_vertices:
        raise ValueError(f"target has {len(target)} vertices, the body model {body.n_vertices}")
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    dev = torch.device(device)
    rest = initial_params(body, target.mean(0))
    init = init or rest
    encode, decode = shape_codec(body)
    default = torch.tensor(rest.shape[None], dtype=torch.float64, device=dev)
    z = encode(torch.tensor(init.shape[None], dtype=torch.float64, device=dev)).detach().requires_grad_(True)
    rot = torch.tensor(init.rotations[None], dtype=torch.float64, device=dev, requires_grad=True)
    transl = torch.tensor(init.transl[None], dtype=torch.float64, device=dev, requires_grad=True)
    if not scale_init > 0:
        raise ValueError(f"scale_init must be positive, got {scale_init}")
    q = torch.full((1,), float(scale_init), dtype=torch.float64, device=dev, requires_grad=True)
    t = torch.as_tensor(target, dtype=torch.float64, device=dev)
    centre = t.mean(0)
    if unit_m is not None and not unit_m > 0:
        raise ValueError(f"unit_m must be positive, got {unit_m}")
    # the scan script's normalisation: height -> 1.5
    unit = float(unit_m) if unit_m is not None else float(np.ptp(target[:, 1])) / 1.5 or 1.0

    def vertices():
        posed = body.pose(decode(z), rot, transl)
        return centre + q / scale_init * (posed.vertices[0] - centre), posed

    opt = torch.optim.Adam([z, rot, transl, q], lr=lr)
    for i in range(steps):
        v, _ = vertices()
        loss = (v - t).abs().mean() / unit + shape_weight * (decode(z) - default).square().mean()
        if pose_prior is not None:
            loss = loss + prior_weight * pose_prior.penalty(rot).sum()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        for group in opt.param_groups:  # the official schedule: lr (steps - i) / steps after step i
            group["lr"] = lr * (steps - i) / steps
    with torch.no_grad():
        v, posed = vertices()
        joints = centre + q / scale_init * (posed.joints[0] - centre)
        final = float((v - t).abs().mean())
    return BodyParams(decode(z)[0].detach().cpu().numpy(), rot[0].detach().cpu().numpy(),
                      transl[0].detach().cpu().numpy(), v.cpu().numpy(), joints.cpu().numpy(), final_loss=final)


def fit_to_scan(body, scan: np.ndarray, *, init: BodyParams | None = None, target: np.ndarray | None = None,
                target_weight: float = 1.0, steps: int = 100, pose_prior: float = 1e-4,
                device: str = "cpu") -> BodyParams:
    """Shape, pose and translation minimising the symmetric squared Chamfer distance between
    the body's vertices and ``scan`` (N, 3), plus ``target_weight`` x mean squared distance to
    ``target`` vertices when given (correspondences from LVD). Without ``init`` it starts from
    the default shape at rest centred on the scan (the no-correspondence baseline)."""
    scan = _points(scan, "scan")
    init = init or initial_params(body, scan.mean(0))
    dev = torch.device(device)
    s = torch.as_tensor(scan, dtype=torch.float64, device=dev)
    t = None if target is None else torch.as_tensor(_points(target, "target vertices"), dtype=torch.float64, device=dev)

    def loss(v):
        ab, ba = chamfer_squared(v, s)
        out = ab.mean() + ba.mean()
        return out if t is None else out + target_weight * (v - t).square().sum(-1).mean()

    return _optimise(body, init, loss, steps, device, pose_prior)


def uniform_laplacian(faces: np.ndarray, n_vertices: int) -> torch.Tensor:
    """Sparse (V, V) uniform graph Laplacian L = I - D^-1 A of a triangle mesh."""
    f = np.asarray(faces, dtype=np.int64)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    i = np.concatenate([edges[:, 0], edges[:, 1]])
    j = np.concatenate([edges[:, 1], edges[:, 0]])
    degree = np.bincount(i, minlength=n_vertices).astype(np.float64)
    values = -1.0 / degree[i]
    rows = np.concatenate([np.arange(n_vertices), i])
    cols = np.concatenate([np.arange(n_vertices), j])
    vals = np.concatenate([np.ones(n_vertices), values])
    return torch.sparse_coo_tensor(np.stack([rows, cols]), vals, (n_vertices, n_vertices),
                                   check_invariants=False).coalesce()


def fit_displacements(body_fit: BodyParams, faces: np.ndarray, scan: np.ndarray, *, steps: int = 150, lr: float = 2e-3,
                      smoothness: float = 10.0, magnitude: float = 0.1, device: str = "cpu") -> BodyParams:
    """+D: per-vertex offsets D (V, 3) added to ``body_fit``'s vertices, minimising the
    symmetric squared Chamfer distance to ``scan`` + ``smoothness`` x mean ||L D||^2 (uniform
    Laplacian: offsets vary smoothly over the mesh) + ``magnitude`` x mean ||D||^2."""
    scan = _points(scan, "scan")
    dev = torch.device(device)
    base = torch.as_tensor(body_fit.vertices, dtype=torch.float64, device=dev)
    s = torch.as_tensor(scan, dtype=torch.float64, device=dev)
    lap = uniform_laplacian(faces, len(base)).to(dev)
    d = torch.zeros_like(base, requires_grad=True)
    opt = torch.optim.Adam([d], lr=lr)
    for _ in range(steps):
        ab, ba = chamfer_squared(base + d, s)
        loss = ab.mean() + ba.mean() + smoothness * torch.sparse.mm(lap, d).square().sum(-1).mean() \
            + magnitude * d.square().sum(-1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    d = d.detach()
    with torch.no_grad():
        ab, ba = chamfer_squared(base + d, s)
    return replace(body_fit, vertices=(base + d).cpu().numpy(), displacements=d.cpu().numpy(),
                   final_loss=float(ab.mean() + ba.mean()))


def _points(a, what: str) -> np.ndarray:
    a = np.array(a, dtype=np.float64)  # a copy: callers' read-only arrays stay untouched
    if a.ndim != 2 or a.shape[1] != 3 or len(a) == 0:
        raise ValueError(f"{what} must be a non-empty (N, 3) array, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{what} contain NaN or inf")
    return a
