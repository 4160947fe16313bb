"""Signed distance function -> mesh: grid evaluation (coarse to fine), marching cubes, the
connected components a policy keeps.

The grid has cubic cells of one spacing over a box (`grid_box` grows the box to a whole number
of cells), so a method's mesh resolution is the same on every axis whatever the box's shape.
With ``coarse`` factor c, the SDF is first evaluated on a grid c times coarser, then refined in
steps of 2 (as Occupancy Networks' MISE does): at each step the network evaluates only the
samples of cells that straddle the surface, with a one-cell margin, and on the coarsest grid
also of cells whose corner values are within half a cell diagonal of zero, so that parts
thinner than a coarse cell are not lost. The other samples take the trilinear value of the
coarser grid (whose sign is right away from the surface). Marching cubes is VTK's flying edges
(pyvista; measured fastest here) or libigl's; the outermost grid layer is clamped positive so
every surface is closed, and faces are oriented outwards (SDF negative inside). Components
mostly on the box's border are dropped (a learned SDF that is negative in a corner of the box
would otherwise add a box-shaped shell); of the others, every one or the largest is kept.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from avatarbench.geometry import Mesh

__all__ = ["extract_mesh", "evaluate_grid", "grid_box", "clothing_reach", "marching_cubes", "select_components", "lattice_spacing",
           "ExtractionError", "COMPONENT_POLICIES"]

# what `select_components` keeps of a marching-cubes surface
COMPONENT_POLICIES = ("all", "largest")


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


def clothing_reach(frames) -> np.ndarray:
    """(3,) how far the frames' clothed meshes reached past their bodies along each axis, the
    largest over frames and both sides (0 where the clothing stays inside): what an extraction
    box around a query's posed body grows by."""
    reach = [np.maximum(f.body.bounds()[0] - f.clothed.bounds()[0], f.clothed.bounds()[1] - f.body.bounds()[1])
             for f in frames]
    return np.maximum(np.max(reach, axis=0), 0.0)


def grid_box(lo, hi, spacing: float, coarse: int = 1) -> tuple[np.ndarray, np.ndarray, tuple[int, int, int]]:
    """The grid of cubic cells of side ``spacing`` that covers the box ``lo``..``hi``: the box
    grown about its centre so each axis spans a whole number of ``coarse`` x ``spacing`` (the
    coarse grid's cells), as (lo, hi, samples per axis). Every axis then steps by exactly
    ``spacing``, whatever the box's proportions."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    if not spacing > 0:
        raise ValueError(f"the grid spacing must be positive, got {spacing}")
    if lo.shape != (3,) or hi.shape != (3,) or not (hi > lo).all():
        raise ValueError(f"the grid box needs lo < hi on every axis, got lo={lo}, hi={hi}")
    coarse = max(int(coarse), 1)
    cells = np.maximum(np.ceil((hi - lo) / (spacing * coarse) - 1e-9), 1).astype(np.int64) * coarse
    centre, half = 0.5 * (lo + hi), 0.5 * cells * spacing
    return centre - half, centre + half, tuple(int(c) + 1 for c in cells)


def evaluate_grid(sdf: Callable[[torch.Tensor], torch.Tensor], *, lo=(-1.0, -1.0, -1.0), hi=(1.0, 1.0, 1.0),
                  shape: int | tuple[int, int, int] = 129, coarse: int = 4, batch: int = 65536,
                  device: str | torch.device = "cpu") -> tuple[np.ndarray, int]:
    """SDF values on a grid of ``shape`` samples (per axis, or one count for all three) from
    ``lo`` to ``hi`` (indexed [x, y, z]), and the number of network queries made. ``coarse``
    <= 1 evaluates every sample; a power of 2 refines in steps of 2 (an odd factor in one
    step). Each axis's samples - 1 must be a multiple of ``coarse`` (`grid_box` gives such a
    grid)."""
    from scipy import ndimage

    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    shape = np.broadcast_to(np.asarray(shape, dtype=np.int64), (3,))
    if (shape < 2).any():
        raise ValueError(f"a grid needs at least 2 samples per axis, got {tuple(shape)}")
    step = (hi - lo) / (shape - 1)
    if coarse <= 1:
        idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1).reshape(-1, 3)
        return _eval_points(sdf, lo + idx * step, batch, device).reshape(tuple(shape)), len(idx)
    if ((shape - 1) % coarse).any():
        raise ValueError(f"grid samples per axis - 1 ({tuple(shape - 1)}) must be multiples of coarse={coarse}")
    # refine in steps of 2 (8 -> 4 -> 2 -> 1), so each level evaluates a band a few of its own
    # cells thick around the previous level's surface, not a few of the coarsest cells
    factor = 2 if coarse % 2 == 0 else coarse
    nc = (shape - 1) // factor + 1
    coarse_values, queries = evaluate_grid(sdf, lo=lo, hi=hi, shape=tuple(nc), coarse=coarse // factor, batch=batch,
                                           device=device)
    step_c = (hi - lo) / (nc - 1)
    a, b, c = nc - 1
    corners = np.stack([coarse_values[i:a + i, j:b + j, k:c + k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    crossing = (corners.min(0) <= 0) & (corners.max(0) >= 0)
    if coarse == factor:  # the coarsest grid may miss thin parts: also refine cells near zero
        crossing |= np.abs(corners).min(0) < 0.5 * np.linalg.norm(step_c)  # within reach for a metric SDF
    active = ndimage.binary_dilation(crossing, iterations=1)
    fine = torch.nn.functional.interpolate(torch.as_tensor(coarse_values)[None, None],
                                           size=tuple(int(n) for n in shape), mode="trilinear",
                                           align_corners=True)[0, 0].numpy()
    # fine samples of active cells, including their far faces
    cells = active.repeat(factor, 0).repeat(factor, 1).repeat(factor, 2)  # fine cells of active cells
    mask = np.zeros(tuple(shape), dtype=bool)
    x, y, z = shape - 1
    for i in (0, 1):  # ... and their corner samples (whole-array shifts: fancy indexing is 10x slower)
        for j in (0, 1):
            for k in (0, 1):
                mask[i:x + i, j:y + j, k:z + k] |= cells
    idx = np.argwhere(mask)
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


def select_components(vertices: np.ndarray, faces: np.ndarray, components: str = "all", *,
                      on_border: np.ndarray | None = None, max_border_share: float = 0.05
                      ) -> tuple[np.ndarray, np.ndarray]:
    """The connected components (through shared vertices) of a marching-cubes surface that the
    ``components`` policy keeps: ``"all"`` (as the official NASA, LEAP and SCANimate
    extractions) or ``"largest"`` (the one with the most faces). With ``on_border`` (V,) flags,
    components more than ``max_border_share`` of whose vertices lie on the grid's border are
    dropped unless nothing else exists: those are surfaces closed by the border clamp (a shell
    around SDF values that are negative at the box's edge, which an open marching-cubes grid
    would not close), while a body that merely grazes the border keeps it."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if components not in COMPONENT_POLICIES:
        raise ValueError(f"unknown component policy {components!r}; choose one of {', '.join(COMPONENT_POLICIES)}")
    if len(faces) == 0:
        return vertices, faces
    n = len(vertices)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    n_labels, label = connected_components(graph, directed=False)
    size = np.bincount(label[faces[:, 0]], minlength=n_labels).astype(np.float64)
    keep_label = size > 0
    if on_border is not None:
        share = np.bincount(label, weights=on_border.astype(np.float64), minlength=n_labels) / \
            np.maximum(np.bincount(label, minlength=n_labels), 1)
        shell = share > max_border_share
        if (keep_label & ~shell).any():
            keep_label &= ~shell
    if components == "largest":
        keep_label = np.arange(n_labels) == np.where(keep_label, size, -1).argmax()
    keep = faces[keep_label[label[faces[:, 0]]]]
    used = np.unique(keep)
    remap = np.full(n, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[keep]


def extract_mesh(sdf: Callable[[torch.Tensor], torch.Tensor], *, lo=(-1.0, -1.0, -1.0), hi=(1.0, 1.0, 1.0),
                 spacing: float, coarse: int = 4, components: str = "all", level: float = 0.0,
                 batch: int = 65536, backend: str = "vtk", device: str | torch.device = "cpu",
                 name: str = "extracted") -> Mesh:
    """The closed ``level`` surface of ``sdf`` (a torch function (N, 3) -> (N,) or (N, 1),
    negative inside) in the box lo..hi, as a `Mesh` with outward normals.

    The grid has cubic cells of side ``spacing`` in the SDF's own units (`grid_box` grows the
    box to a whole number of them); ``components`` is the `select_components` policy.
    Raises `ExtractionError` when the SDF does not change sign in the box.
    """
    lo, hi, shape = grid_box(lo, hi, spacing, coarse)
    values, _ = evaluate_grid(sdf, lo=lo, hi=hi, shape=shape, coarse=coarse, batch=batch, device=device)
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
    margin = 0.5 * spacing  # vertices within half a cell of the box are on its border
    v, f = select_components(v, f, components, on_border=((v < lo + margin) | (v > hi - margin)).any(1))
    if len(f) == 0:
        raise ExtractionError(f"{name}: marching cubes found no surface")
    return Mesh(v, f, name=name)


def lattice_spacing(vertices: np.ndarray, *, line_share: float = 0.25) -> np.ndarray:
    """(3,) the grid spacing along x, y and z of a marching-cubes mesh, read off its vertices
    alone (in their units). Each marching-cubes vertex lies on a grid edge, so two of its three
    coordinates are grid-line values, shared by every vertex where the surface crosses that grid
    plane (tens to hundreds); the third is interpolated, repeated only by the mirror images of a
    vertex on a symmetric surface (at most 8 for three mirror planes). Per axis, the values
    that at least ``line_share`` times the most shared value's count of vertices share are
    taken as grid planes, and the median gap between neighbouring ones is the spacing (planes
    that graze the surface's tips, with few vertices, leave wider gaps, which the median
    ignores). A mesh posed after extraction (skinned) has no lattice: the result is then
    meaningless, which is why `Method.extracted_mesh` returns the unposed mesh."""
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 8:
        raise ValueError(f"lattice_spacing needs (V >= 8, 3) vertices, got shape {v.shape}")
    out = np.full(3, np.nan)
    for axis in range(3):
        x = v[:, axis]
        quantum = 1e-6 * max(float(np.ptp(x)), 1e-12)  # float32 marching cubes repeats a plane's value to ~1e-7
        values, counts = np.unique(np.round(x / quantum).astype(np.int64), return_counts=True)
        planes = values[counts >= max(3.0, line_share * counts.max())] * quantum
        if len(planes) >= 2:
            out[axis] = float(np.median(np.diff(planes)))
    return out
