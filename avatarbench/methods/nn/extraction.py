"""Signed distance function -> mesh: grid evaluation (coarse to fine), marching cubes, the
largest connected component.

The grid spans a box (the normalised canonical cube [-1, 1]^3 by default). With ``coarse``
factor c, the SDF is first evaluated on a grid c times coarser, then refined in steps of 2 (as
Occupancy Networks' MISE does): at each step the network evaluates only the samples of cells
that straddle the surface, with a one-cell margin, and on the coarsest grid also of cells whose
corner values are within half a cell diagonal of zero, so that parts thinner than a coarse cell
are not lost. The other samples take the trilinear value of the coarser grid (whose sign is
right away from the surface). Marching cubes is VTK's flying edges
(pyvista; measured fastest here) or libigl's; the outermost grid layer is clamped positive so
every surface is closed, and faces are oriented outwards (SDF negative inside). Of the closed
components, the largest that is not mostly on the box's border is kept (a learned SDF that is
negative in a corner of the box would otherwise win as a box-shaped shell).
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from avatarbench.geometry import Mesh

__all__ = ["extract_mesh", "evaluate_grid", "marching_cubes", "largest_component", "ExtractionError"]


class ExtractionError(ValueError):
    """The SDF has no surface in the box (or marching cubes found none)."""


def _eval_points(sdf: Callable[[torch.Tensor], torch.Tensor], points: np.ndarray, batch: int,
                 device: str | torch.device) -> np.ndarray:
    out = np.empty(len(points))
    with torch.no_grad():
        for s in range(0, len(points), batch):
            x = torch.as_tensor(points[s:s + batch], dtype=torch.float32, device=device)
            out[s:s + batch] = sdf(x).reshape(-1).double().cpu().numpy()
    return out


def evaluate_grid(sdf: Callable[[torch.Tensor], torch.Tensor], *, lo=(-1.0, -1.0, -1.0), hi=(1.0, 1.0, 1.0),
                  resolution: int = 128, coarse: int = 4, batch: int = 65536,
                  device: str | torch.device = "cpu") -> tuple[np.ndarray, int]:
    """SDF values on a ``resolution``^3 grid of samples from ``lo`` to ``hi`` (indexed
    [x, y, z]), and the number of network queries made. ``coarse`` <= 1 evaluates every
    sample; a power of 2 refines in steps of 2 (an odd factor in one step). ``resolution`` - 1
    is rounded up to a multiple of ``coarse``."""
    from scipy import ndimage

    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    if coarse <= 1:
        idx = np.stack(np.meshgrid(*[np.arange(resolution)] * 3, indexing="ij"), -1).reshape(-1, 3)
        step = (hi - lo) / (resolution - 1)
        return _eval_points(sdf, lo + idx * step, batch, device).reshape([resolution] * 3), len(idx)
    # refine in steps of 2 (8 -> 4 -> 2 -> 1), so each level evaluates a band a few of its own
    # cells thick around the previous level's surface, not a few of the coarsest cells
    factor = 2 if coarse % 2 == 0 else coarse
    resolution = -(-(resolution - 1) // coarse) * coarse + 1
    nc = (resolution - 1) // factor + 1
    coarse_values, queries = evaluate_grid(sdf, lo=lo, hi=hi, resolution=nc, coarse=coarse // factor, batch=batch,
                                           device=device)
    step_c = (hi - lo) / (nc - 1)
    corners = np.stack([coarse_values[i:nc - 1 + i, j:nc - 1 + j, k:nc - 1 + k]
                        for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    crossing = (corners.min(0) <= 0) & (corners.max(0) >= 0)
    if coarse == factor:  # the coarsest grid may miss thin parts: also refine cells near zero
        crossing |= np.abs(corners).min(0) < 0.5 * np.linalg.norm(step_c)  # within reach for a metric SDF
    active = ndimage.binary_dilation(crossing, iterations=1)
    fine = torch.nn.functional.interpolate(torch.as_tensor(coarse_values)[None, None], size=(resolution,) * 3,
                                           mode="trilinear", align_corners=True)[0, 0].numpy()
    # fine samples of active cells, including their far faces
    cells = active.repeat(factor, 0).repeat(factor, 1).repeat(factor, 2)  # fine cells of active cells
    mask = np.zeros((resolution,) * 3, dtype=bool)
    for i in (0, 1):  # ... and their corner samples (whole-array shifts: fancy indexing is 10x slower)
        for j in (0, 1):
            for k in (0, 1):
                mask[i:resolution - 1 + i, j:resolution - 1 + j, k:resolution - 1 + k] |= cells
    idx = np.argwhere(mask)
    step = (hi - lo) / (resolution - 1)
    fine[mask] = _eval_points(sdf, lo + idx * step, batch, device)
    return fine, queries + len(idx)


def marching_cubes(values: np.ndarray, lo, hi, *, level: float = 0.0,
                   backend: str = "vtk") -> tuple[np.ndarray, np.ndarray]:
    """The ``level`` iso-surface of a grid of values (indexed [x, y, z]) spanning lo..hi;
    returns vertices (V, 3) and faces (F, 3), oriented to enclose a positive volume (outward
    normals for a closed surface around the low values)."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    shape = np.array(values.shape)
    step = (hi - lo) / (shape - 1)
    if backend == "vtk":
        import pyvista as pv

        grid = pv.ImageData(dimensions=tuple(int(s) for s in shape), spacing=tuple(step), origin=tuple(lo))
        grid.point_data["sdf"] = values.ravel(order="F")
        surf = grid.contour([level], scalars="sdf", method="flying_edges", compute_normals=False,
                            compute_scalars=False)
        v = np.asarray(surf.points, dtype=np.float64)
        f = np.asarray(surf.faces).reshape(-1, 4)[:, 1:].astype(np.int64) if surf.n_cells else \
            np.zeros((0, 3), np.int64)
    elif backend == "igl":
        import igl

        idx = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), -1)
        gv = (lo + idx * step).transpose(2, 1, 0, 3).reshape(-1, 3)  # x fastest, as libigl expects
        v, f, _ = igl.marching_cubes(values.transpose(2, 1, 0).ravel().astype(np.float64), gv,
                                     int(shape[0]), int(shape[1]), int(shape[2]), level)
    else:
        raise ValueError(f"unknown marching cubes backend {backend!r}; choose 'vtk' or 'igl'")
    if len(f):
        tri = v[f]
        volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
        if volume < 0:  # a closed surface with outward normals encloses a positive volume
            f = f[:, ::-1]
    return v, np.ascontiguousarray(f)


def largest_component(vertices: np.ndarray, faces: np.ndarray, *, on_border: np.ndarray | None = None,
                      max_border_share: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Keep the connected component (through shared vertices) with the most faces. With
    ``on_border`` (V,) flags, components more than ``max_border_share`` of whose vertices lie
    on the grid's border are taken only if nothing else exists: those are surfaces closed by
    the border clamp (a shell around SDF values that are negative at the box's edge), while a
    body that merely grazes the border keeps it."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if len(faces) == 0:
        return vertices, faces
    n = len(vertices)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    n_labels, label = connected_components(graph, directed=False)
    size = np.bincount(label[faces[:, 0]], minlength=n_labels).astype(np.float64)
    if on_border is not None:
        share = np.bincount(label, weights=on_border.astype(np.float64), minlength=n_labels) / \
            np.maximum(np.bincount(label, minlength=n_labels), 1)
        shell = share > max_border_share
        if (size[~shell] > 0).any():
            size[shell] = -1
    keep = faces[label[faces[:, 0]] == size.argmax()]
    used = np.unique(keep)
    remap = np.full(n, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[keep]


def extract_mesh(sdf: Callable[[torch.Tensor], torch.Tensor], *, lo=(-1.0, -1.0, -1.0), hi=(1.0, 1.0, 1.0),
                 resolution: int = 128, coarse: int = 4, level: float = 0.0, batch: int = 65536,
                 backend: str = "vtk", keep_largest: bool = True, device: str | torch.device = "cpu",
                 name: str = "extracted") -> Mesh:
    """The closed ``level`` surface of ``sdf`` (a torch function (N, 3) -> (N,) or (N, 1),
    negative inside) in the box lo..hi, as a `Mesh` with outward normals.

    Raises `ExtractionError` when the SDF does not change sign in the box.
    """
    values, _ = evaluate_grid(sdf, lo=lo, hi=hi, resolution=resolution, coarse=coarse, batch=batch, device=device)
    if not np.isfinite(values).all():
        raise ExtractionError(f"{name}: the SDF is not finite on {int((~np.isfinite(values)).sum())} grid samples")
    for axis in range(3):  # close surfaces that reach the box
        for end in (0, -1):
            sl = [slice(None)] * 3
            sl[axis] = end
            values[tuple(sl)] = np.maximum(values[tuple(sl)], level + 1e-6)
    if values.min() >= level:
        raise ExtractionError(f"{name}: the SDF has no zero crossing in the box (min {values.min():.3g} > {level})")
    v, f = marching_cubes(values, lo, hi, level=level, backend=backend)
    if keep_largest:  # ... preferring surfaces that do not reach the box (the object, not a shell)
        lo_, hi_ = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        margin = 0.5 * (hi_ - lo_) / (np.array(values.shape) - 1)
        v, f = largest_component(v, f, on_border=((v < lo_ + margin) | (v > hi_ - margin)).any(1))
    if len(f) == 0:
        raise ExtractionError(f"{name}: marching cubes found no surface")
    return Mesh(v, f, name=name)
