"""Forward skinning with iterative root finding (SNARF, Chen et al., ICCV 2021).

A canonical skinning field w(x_c) (24 weights) defines the forward map
``d(x_c) = sum_i w_i(x_c) T_i x_c`` from the canonical to the posed space. A posed point x_d
has canonical correspondences where ``d(x_c) = x_d``; SNARF finds them with Broyden's method
from one start per chosen bone (x_d moved by that bone's inverse transform), keeps the starts
that converge, and reads a canonical occupancy at each. Gradients reach the skinning field
through the roots by implicit differentiation: at a root, dx_c/dtheta = -J^-1 dd/dtheta with J
= dd/dx_c, which `correspondences` gives autograd by adding ``-J^-1 (d(x_c) - d(x_c).detach())``
(zero in value) to the detached root.

Parts:

* `hierarchical_softmax`: SNARF's weights along the kinematic tree: a part's mass stays with
  it or passes to its children (a sigmoid gate; split by a softmax where a part has several
  children), so a point starts near the root's weight and learns to move down the tree;
* `ImplicitNetwork`: SNARF's (IDR's) softplus MLP with skips, pose conditioning, NeRF's
  positional encoding, geometric initialisation and weight normalisation;
* `blend_skinning`, `broyden`, `ForwardSkinning` (search, Jacobian, implicit gradient).

Shapes: B batch, N points, I starts per point, J bones (24), D = 3.
"""
from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np
import torch
from torch import nn

from avatarbench.methods.nn.skinning import with_body_prior

__all__ = ["hierarchical_softmax", "hierarchical_logits", "ImplicitNetwork", "nerf_encoding", "blend_skinning",
           "broyden", "BroydenResult", "ForwardSkinning", "aggregate_occupancy", "BodyWeightsGrid"]


def hierarchical_logits(parents: Sequence[int]) -> int:
    """How many logits `hierarchical_softmax` reads for a tree: one per part, plus one gate for
    every part but the root that has more than one child (SMPL's tree: spine3, so 25)."""
    children = [sum(1 for q in parents if q == p) for p in range(len(parents))]
    return len(parents) + sum(1 for p, n in enumerate(children) if n > 1 and parents[p] >= 0)


def hierarchical_softmax(logits: torch.Tensor, parents: Sequence[int]) -> torch.Tensor:
    """(..., J) weights summing to 1 from (..., `hierarchical_logits`) logits, along the tree
    ``parents`` (-1 for the root; parents listed before children).

    Each part's mass (the root's starts at 1) is split in a top-down pass: a part with one
    child c passes sigmoid(l_c) of it to c; a part with several children passes sigmoid(g) of
    it, where g is its gate (the root's own logit l_root, another part's the next extra logit
    after the J part logits), shared among the children by a softmax over their logits; a
    part keeps what it does not pass."""
    n = len(parents)
    if logits.shape[-1] != hierarchical_logits(parents):
        raise ValueError(f"hierarchical_softmax over {n} parts needs {hierarchical_logits(parents)} logits, got "
                         f"{logits.shape[-1]}")
    children: list[list[int]] = [[] for _ in range(n)]
    for c, p in enumerate(parents):
        if p >= 0:
            if p >= c:
                raise ValueError(f"parents must come before their children; part {c} has parent {p}")
            children[p].append(c)
    mass: list[torch.Tensor | None] = [None] * n
    kept: list[torch.Tensor | None] = [None] * n
    extra = n
    for p in range(n):
        here = torch.ones_like(logits[..., 0]) if parents[p] < 0 else mass[p]
        kids = children[p]
        if not kids:
            kept[p] = here
        elif len(kids) == 1:
            gate = torch.sigmoid(logits[..., kids[0]])
            mass[kids[0]] = here * gate
            kept[p] = here * (1 - gate)
        else:
            if parents[p] < 0:
                gate_logit = logits[..., p]
            else:
                gate_logit = logits[..., extra]
                extra += 1
            gate = torch.sigmoid(gate_logit)
            share = torch.softmax(logits[..., kids], dim=-1)
            for k, c in enumerate(kids):
                mass[c] = here * gate * share[..., k]
            kept[p] = here * (1 - gate)
    return torch.stack(kept, dim=-1)


def nerf_encoding(x: torch.Tensor, n_frequencies: int) -> torch.Tensor:
    """NeRF's positional encoding as SNARF uses it: ``[x, sin(x), cos(x), sin(2x), cos(2x),
    ..., sin(2^(L-1) x), cos(2^(L-1) x)]`` (no factor pi), (..., 3) -> (..., 3 (2 L + 1))."""
    parts = [x]
    for k in range(n_frequencies):
        parts += [torch.sin(x * 2.0 ** k), torch.cos(x * 2.0 ** k)]
    return torch.cat(parts, dim=-1)


class ImplicitNetwork(nn.Module):
    """SNARF's MLP: ``depth`` hidden layers of ``width`` with softplus (beta 100), the
    (encoded) point concatenated again before each layer in ``skip_layers`` (the sum divided
    by sqrt 2), the condition (B, C) concatenated before each layer in ``cond_layers``, a linear
    output. ``geometric_init``: IDR's initialisation in SNARF's sign (the last layer's weights
    drawn around -sqrt(pi / width), its bias ``bias``), so an occupancy logit starts as
    ``bias`` minus about |x| (positive inside a sphere of radius ~``bias``); ``weight_norm`` on
    every layer. ``zero_last``: the output layer starts at zero (its weight norm and bias), so a
    network that corrects a prior starts as the prior."""

    def __init__(self, d_out: int, width: int, depth: int, *, n_frequencies: int = 0,
                 skip_layers: Sequence[int] = (), cond_layers: Sequence[int] = (), cond_dim: int = 0,
                 geometric_init: bool = False, bias: float = 1.0, weight_norm: bool = True,
                 zero_last: bool = False):
        super().__init__()
        self.n_frequencies = n_frequencies
        d_in = 3 * (2 * n_frequencies + 1)
        dims = [d_in] + [width] * depth + [d_out]
        self.skip_layers, self.cond_layers, self.cond_dim = tuple(skip_layers), tuple(cond_layers), cond_dim
        if self.cond_layers and cond_dim <= 0:
            raise ValueError("cond_layers need cond_dim > 0")
        self.layers = nn.ModuleList()
        last = len(dims) - 2
        for i in range(len(dims) - 1):
            out = dims[i + 1] - d_in if i + 1 in self.skip_layers else dims[i + 1]
            lin = nn.Linear(dims[i] + (cond_dim if i in self.cond_layers else 0), out)
            if geometric_init:
                with torch.no_grad():
                    if i == last:
                        nn.init.normal_(lin.weight, -math.sqrt(math.pi) / math.sqrt(dims[i]), 1e-4)
                        nn.init.constant_(lin.bias, bias)
                    else:
                        nn.init.normal_(lin.weight, 0.0, math.sqrt(2) / math.sqrt(out))
                        nn.init.zeros_(lin.bias)
                        if n_frequencies > 0 and i == 0:  # only xyz at first, no encoding or condition
                            lin.weight[:, 3:] = 0.0
                        elif n_frequencies > 0 and i in self.skip_layers:
                            lin.weight[:, -(d_in - 3):] = 0.0
            if weight_norm:
                lin = nn.utils.parametrizations.weight_norm(lin)
            if zero_last and i == last:
                with torch.no_grad():  # weight = g v / |v|: g = 0 zeroes it and still has a gradient
                    (lin.parametrizations.weight.original0 if weight_norm else lin.weight).zero_()
                    lin.bias.zero_()
            self.layers.append(lin)
        self.activation = nn.Softplus(beta=100)

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        """(B, N, d_out) at points (B, N, 3); ``cond`` (B, cond_dim) when the network has one."""
        embedded = nerf_encoding(x, self.n_frequencies) if self.n_frequencies else x
        if self.cond_layers:
            if cond is None or cond.shape[-1] != self.cond_dim:
                raise ValueError(f"this network needs a condition of {self.cond_dim} values")
            cond = cond[:, None, :].expand(-1, x.shape[1], -1)
        h = embedded
        for i, lin in enumerate(self.layers):
            if i in self.cond_layers:
                h = torch.cat([h, cond], dim=-1)
            if i in self.skip_layers:
                h = torch.cat([h, embedded], dim=-1) / math.sqrt(2)
            h = lin(h)
            if i < len(self.layers) - 1:
                h = self.activation(h)
        return h


def blend_skinning(x: torch.Tensor, w: torch.Tensor, tfs: torch.Tensor, inverse: bool = False) -> torch.Tensor:
    """Linear blend skinning of points (B, N, 3) by weights (B, N, J) and bone transforms
    (B, J, 4, 4): ``sum_j w_j T_j x``, or with ``inverse`` ``(sum_j w_j T_j)^-1 x``."""
    blended = torch.einsum("bnj,bjkl->bnkl", w, tfs)
    if inverse:
        blended = torch.linalg.inv(blended)
    return torch.einsum("bnkl,bnl->bnk", blended[..., :3, :3], x) + blended[..., :3, 3]


class BroydenResult:
    """Roots (M, 3), the residual norm at each (M,) and whether it converged (M,)."""

    def __init__(self, x: torch.Tensor, residual: torch.Tensor, converged: torch.Tensor):
        self.x, self.residual, self.converged = x, residual, converged


def broyden(g: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], x0: torch.Tensor, j_inv0: torch.Tensor, *,
            max_steps: int = 50, tolerance: float = 1e-5, divergence: float = 1.0, eps: float = 1e-6) -> BroydenResult:
    """Roots of g by Broyden's ("good") method, for M independent problems at once.

    ``g(x, active)``: the residuals (A, 3) of the active problems' points x (A, 3), ``active``
    a boolean mask (M,); ``x0`` (M, 3) the starts, ``j_inv0`` (M, 3, 3) the inverse Jacobians
    there. Each step moves every active problem by ``-J^-1 g`` and updates J^-1 by the
    Sherman-Morrison form of Broyden's rank-one update; ``eps`` keeps its denominator from 0
    (with the denominator's sign). A problem stops once its best residual norm is below
    ``tolerance`` or its current one above ``divergence``; the best point of each is returned,
    converged where its residual is below ``tolerance`` (SNARF's `broyden.py`: 50 steps, 1e-5,
    1, 1e-6)."""
    x = x0.detach().clone()
    j_inv = j_inv0.detach().clone()
    m = x.shape[0]
    active = torch.ones(m, dtype=torch.bool, device=x.device)
    gx = g(x, active).detach().clone()
    best_x, best_norm = x.clone(), gx.norm(dim=-1)
    update = -(j_inv @ gx[..., None])[..., 0]
    for _ in range(max_steps):
        if not active.any():
            break
        dx = update
        x[active] = x[active] + dx
        g_new = g(x[active], active)
        dg = g_new - gx[active]
        gx[active] = g_new
        norm = gx.norm(dim=-1)
        better = norm < best_norm
        best_norm = torch.where(better, norm, best_norm)
        best_x[better] = x[better]
        still = (best_norm > tolerance) & (norm < divergence)
        # the rank-one update of the problems that go on, from this step's dx and dg
        keep = still[active]
        active = still
        if not active.any():
            break
        dx, dg, j = dx[keep], dg[keep], j_inv[active]
        vt = (dx[:, None, :] @ j)  # (A, 1, 3)
        num = dx - (j @ dg[..., None])[..., 0]
        den = (vt @ dg[..., None])[..., 0, 0]
        den = torch.where(den >= 0, den + eps, den - eps)
        j = j + (num / den[:, None])[..., None] @ vt
        j_inv[active] = j
        update = -(j @ gx[active][..., None])[..., 0]
    return BroydenResult(best_x, best_norm, best_norm < tolerance)


def aggregate_occupancy(logits: torch.Tensor, valid: torch.Tensor, *, mode: str, soft_blend: float = 5.0
                        ) -> torch.Tensor:
    """One occupancy logit per point (B, N) from the logits at its I roots (B, N, I) and
    whether each root converged (B, N, I), as SNARF aggregates them: ``max`` (evaluation) the
    largest valid logit (-inf with none), ``softmax`` (training) ``sum_i softmax(k p)_i p_i``
    over the valid roots' probabilities p (k = ``soft_blend``), back to a logit."""
    if mode == "max":
        return logits.masked_fill(~valid, -math.inf).max(dim=-1).values
    if mode != "softmax":
        raise ValueError(f"mode must be 'max' or 'softmax', got {mode!r}")
    p = torch.sigmoid(logits)
    e = torch.exp(soft_blend * p) * valid
    total = e.sum(-1, keepdim=True)
    share = torch.where(total > 0, e / total.clamp_min(1e-30), torch.zeros_like(e))
    prob = (share * p).sum(-1)
    tiny = torch.finfo(prob.dtype).eps  # probs clamped as torch.distributions clamps them
    prob = prob.clamp(tiny, 1 - tiny)
    return torch.log(prob) - torch.log1p(-prob)


class ForwardSkinning(nn.Module):
    """SNARF's deformer: the canonical skinning field and the correspondence search.

    ``field``: points (B, N, 3) -> logits (B, N, K) (an `ImplicitNetwork`), turned into weights
    by `hierarchical_softmax` along ``parents`` (``softmax: hierarchical``) or a plain softmax,
    after multiplying by ``logit_scale`` (SNARF: 20). ``prior``: a module of canonical points
    (B, N, 3) -> weights (B, N, J) (`BodyWeightsGrid`) whose weights the field corrects,
    softmax(logits + log prior) (`avatarbench.methods.nn.skinning.with_body_prior`; plain
    softmax only: the prior already holds the tree's structure)."""

    def __init__(self, field: nn.Module, parents: Sequence[int], *, softmax: str = "hierarchical",
                 logit_scale: float = 20.0, max_steps: int = 50, tolerance: float = 1e-5, divergence: float = 1.0,
                 prior: nn.Module | None = None):
        super().__init__()
        if softmax not in ("hierarchical", "plain"):
            raise ValueError(f"softmax must be 'hierarchical' or 'plain', got {softmax!r}")
        if prior is not None and softmax != "plain":
            raise ValueError("a skinning prior is corrected through a plain softmax (softmax='plain')")
        self.field, self.parents, self.softmax, self.prior = field, tuple(parents), softmax, prior
        self.logit_scale, self.max_steps, self.tolerance, self.divergence = logit_scale, max_steps, tolerance, divergence

    def weights(self, xc: torch.Tensor) -> torch.Tensor:
        """(B, N, J) skinning weights at canonical points (B, N, 3)."""
        logits = self.logit_scale * self.field(xc)
        if self.prior is not None:
            return with_body_prior(logits, self.prior(xc))
        if self.softmax == "hierarchical":
            return hierarchical_softmax(logits, self.parents)
        return torch.softmax(logits, dim=-1)

    def forward_skin(self, xc: torch.Tensor, tfs: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) posed points of canonical points (B, N, 3) under transforms (B, J, 4, 4)."""
        return blend_skinning(xc, self.weights(xc), tfs)

    def jacobian(self, xc: torch.Tensor, tfs: torch.Tensor) -> torch.Tensor:
        """(B, N, 3, 3) d(forward_skin)/d(xc), by autograd (one backward pass per output
        coordinate, as SNARF's `gradient`); no graph is kept."""
        with torch.enable_grad():
            x = xc.detach().requires_grad_(True)
            xd = self.forward_skin(x, tfs)
            rows = [torch.autograd.grad(xd[..., k], x, torch.ones_like(xd[..., k]), retain_graph=k < 2)[0]
                    for k in range(3)]
        return torch.stack(rows, dim=-2)

    def starts(self, xd: torch.Tensor, tfs: torch.Tensor, bones: Sequence[int]) -> torch.Tensor:
        """(B, N, I, 3): each posed point moved by the inverse of each bone in ``bones``."""
        inv = torch.linalg.inv(tfs[:, list(bones)])  # (B, I, 4, 4)
        return torch.einsum("bikl,bnl->bnik", inv[..., :3, :3], xd) + inv[:, None, :, :3, 3]

    def correspondences(self, xd: torch.Tensor, tfs: torch.Tensor, bones: Sequence[int], *, exact_jacobian: bool,
                        differentiable: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """Canonical correspondences (B, N, I, 3) of posed points (B, N, 3), one search per
        bone in ``bones``, and whether each converged (B, N, I).

        ``exact_jacobian``: Broyden starts from the inverse of the autograd Jacobian at each
        start (SNARF in training), else from the inverse of the blended rotation there (SNARF in
        evaluation). ``differentiable``: the roots carry SNARF's implicit gradient (their
        value unchanged); else they are detached."""
        b, n, _ = xd.shape
        n_init = len(bones)
        x0 = self.starts(xd, tfs, bones).reshape(b, n * n_init, 3)
        target = xd.repeat_interleave(n_init, dim=1)
        with torch.no_grad():
            if exact_jacobian:
                j_inv0 = torch.linalg.inv(self.jacobian(x0, tfs))
            else:
                blended = torch.einsum("bmj,bjkl->bmkl", self.weights(x0), tfs)[..., :3, :3]
                j_inv0 = torch.linalg.inv(blended)
            flat_target = target.reshape(-1, 3)
            batch_of = torch.arange(b, device=xd.device).repeat_interleave(n * n_init)

            def residual(x: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
                w = self.weights(x[None])[0]  # (A, J): every active problem as one batch of points
                return _blend_by_batch(x, w, tfs, batch_of[active]) - flat_target[active]

            result = broyden(residual, x0.reshape(-1, 3), j_inv0.reshape(-1, 3, 3), max_steps=self.max_steps,
                             tolerance=self.tolerance, divergence=self.divergence)
        xc = result.x.reshape(b, n * n_init, 3)
        valid = result.converged.reshape(b, n, n_init)
        if differentiable:
            xd_at = self.forward_skin(xc, tfs)
            j_inv = torch.linalg.inv(self.jacobian(xc, tfs)).detach()
            xc = xc - torch.einsum("bmkl,bml->bmk", j_inv, xd_at - xd_at.detach())
        return xc.reshape(b, n, n_init, 3), valid


class BodyWeightsGrid(nn.Module):
    """Skinning weights read from a regular grid by trilinear interpolation: points (B, N, 3)
    -> (B, N, J), differentiable in the points, the border's values outside the box.

    ``values`` (J, Z, Y, X): the weights at the nodes ``lo + (i, j, k) * step``, x on the last
    axis, since `torch.nn.functional.grid_sample` reads (x, y, z) coordinates against (W, H, D);
    ``lo``, ``hi`` (3,) the first and last nodes. A Broyden step evaluates
    the weights at every active point, so the body prior is tabulated once here instead of
    searched for the closest body point at each step."""

    def __init__(self, values: torch.Tensor, lo: Sequence[float], hi: Sequence[float]):
        super().__init__()
        if values.ndim != 4:
            raise ValueError(f"values must be (J, Z, Y, X), got shape {tuple(values.shape)}")
        self.register_buffer("values", values.float()[None].contiguous())
        self.register_buffer("lo", torch.as_tensor(lo, dtype=torch.float32))
        self.register_buffer("hi", torch.as_tensor(hi, dtype=torch.float32))
        if not bool((self.hi > self.lo).all()):
            raise ValueError(f"the grid's box must have hi > lo, got {list(lo)} .. {list(hi)}")

    @classmethod
    def from_function(cls, weights_of: Callable, lo, hi, spacing: float) -> "BodyWeightsGrid":
        """Tabulate ``weights_of(points (M, 3) float64 ndarray) -> (M, J)`` (a
        `avatarbench.methods.nn.skinning.BodyWeightsPrior`) on nodes ``spacing`` apart from
        ``lo`` to at least ``hi``."""
        lo = np.asarray(lo, dtype=np.float64)
        counts = np.maximum(np.ceil((np.asarray(hi, dtype=np.float64) - lo) / spacing - 1e-6).astype(int) + 1, 2)
        hi = lo + (counts - 1) * spacing
        axes = [np.linspace(lo[k], hi[k], counts[k]) for k in range(3)]
        z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        nodes = np.stack([x, y, z], -1).reshape(-1, 3)
        w = np.asarray(weights_of(nodes))
        values = torch.as_tensor(w.T.reshape(w.shape[1], counts[2], counts[1], counts[0]))
        return cls(values, lo, hi)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        g = 2 * (x - self.lo) / (self.hi - self.lo) - 1
        out = nn.functional.grid_sample(self.values, g.reshape(1, 1, 1, b * n, 3).to(self.values.dtype),
                                        mode="bilinear", padding_mode="border", align_corners=True)
        return out.reshape(-1, b * n).T.reshape(b, n, -1).to(x.dtype)


def _blend_by_batch(x: torch.Tensor, w: torch.Tensor, tfs: torch.Tensor, batch_of: torch.Tensor) -> torch.Tensor:
    """(A, 3) points x (A, 3) skinned by weights (A, J) with the transforms (B, J, 4, 4) of
    each point's batch ``batch_of`` (A,), one batch at a time (no (A, J, 4, 4) copy)."""
    out = torch.empty_like(x)
    for k in range(tfs.shape[0]):
        here = batch_of == k
        if here.any():
            blended = torch.einsum("aj,jkl->akl", w[here], tfs[k])
            out[here] = torch.einsum("akl,al->ak", blended[:, :3, :3], x[here]) + blended[:, :3, 3]
    return out
