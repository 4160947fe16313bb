"""`nasa`: NASA (Deng et al., ECCV 2020), neural articulated shape approximation.

An avatar is 24 part occupancy networks (`avatarbench.methods.nn.part_occupancy`), each
reading the query point in its bone's rest frame, blended into one occupancy. NASA is trained
per subject and cloth type from scratch, as MetaAvatar's comparison trains it (supplementary
Sec. 3.1), so there is no `prepare`: everything happens in `fit`.

* ``fit``: from the subject's posed clothed meshes (the input MetaAvatar's comparison gave
  NASA: meshes, turned into occupancy), once per frame: ``pool_uniform`` points uniform in the
  mesh's bounding box (scaled by ``box_scale`` about its centre) and ``pool_near`` surface
  samples moved by Gaussian noise of ``near_sigma_m``, labelled inside / outside by
  `avatarbench.metrics.volume.inside` (its default ``auto`` test: embree rays on a clean
  closed mesh, the generalised winding number on one that is open or intersects itself, so a
  registration that is not perfectly watertight still gets sensible labels); and the points of
  the part term, each labelled with the part of largest skinning weight (the mesh's vertices,
  as the official loader, or, with ``label_points: surface``, surface samples labelled by
  their nearest triangle corner). Then ``steps`` Adam steps, each on ``batch`` frames with
  ``n_uniform`` + ``n_near`` labelled points and ``n_label`` part-term points per frame drawn
  from those pools, on the official loss (lib/models.py:59-111)::

      L = mean (O(x) - label)^2                          indicator, uniform + near points
        + label_weight   * mean_p (o_p(v) - 0.5 [p = part(v)])^2     part term
        + minimal_weight * mean_p o_p(x_uniform)^2                   small parts off the body

* ``predict``: the blended occupancy on a grid over the query's posed body (bounding box of
  `SubjectData.posed_body`, grown by how far the fitting frames' clothing reached past their
  bodies plus ``box_margin_m``), coarse to fine, and the whole 0.5 level set, every component
  as the official extraction (``largest_component: true`` keeps the largest only;
  `avatarbench.methods.nn.extraction.extract_mesh` on 0.5 - O). Pure and deterministic.

Anny's body has the SMPL kinematic tree's 24 parts, so NASA's 24 part networks map one to one
to Anny's parts, each with its bone transform; the part labels come from Anny's own skinning
weights (largest weight per vertex), as NASA's come from SMPL's.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Literal

import numpy as np

from avatarbench.geometry import Mesh
from avatarbench.methods.base import Method, MethodSpec, SubjectData
from avatarbench.methods.nn.progress import progress
from avatarbench.methods.params import ExtractionParameters, inference, parameters
from avatarbench.methods.presets import load_presets
from avatarbench.methods.queries import AvatarQuery

if TYPE_CHECKING:
    import torch

__all__ = ["NASA", "NASAParameters", "CITATION", "N_PARTS"]

CITATION = ("Deng, Lewis, Jeruzalski, Pons-Moll, Hinton, Norouzi, Tagliasacchi. NASA: Neural Articulated Shape "
            "Approximation. ECCV 2020")
N_PARTS = 24


@parameters
class NASAParameters(ExtractionParameters):
    """NASA's keys (``methods/presets/nasa.yaml`` says what each is and where it comes from).
    All are inference keys: NASA has no `prepare`, so no checkpoint depends on them."""

    variant: Literal["rigid", "deformable"] = inference("deformable")
    blend: Literal["softmax", "max"] = inference("softmax")
    soft_blend: float = inference(5.0)
    width: int = inference(40)
    steps: int = inference(schedule=True)
    batch: int = inference()
    lr: float = inference()
    n_uniform: int = inference()
    n_near: int = inference()
    n_label: int = inference()
    pool_uniform: int = inference()
    pool_near: int = inference()
    near_sigma_m: float = inference()
    box_scale: float = inference(1.1)
    label_points: Literal["vertices", "surface"] = inference("vertices")
    pool_label: int = inference(8192)  # surface samples per frame with label_points: surface
    label_weight: float = inference(0.5)
    minimal_weight: float = inference(0.05)
    box_margin_m: float = inference(0.03)

    def __post_init__(self):
        super().__post_init__()
        for key in ("steps", "batch", "n_uniform", "n_near", "n_label", "pool_uniform", "pool_near", "pool_label",
                    "width"):
            if getattr(self, key) <= 0:
                raise ValueError(f"{key} must be positive, got {getattr(self, key)}")
        if self.soft_blend < 0:
            raise ValueError(f"soft_blend must be >= 0 (choose max blending with blend: max), got {self.soft_blend}")
        if self.box_scale < 1 or self.near_sigma_m < 0 or self.box_margin_m < 0:
            raise ValueError("box_scale must be >= 1, near_sigma_m and box_margin_m >= 0")


class NASA(Method):
    spec = MethodSpec(
        name="nasa", fits_on="registered", title="NASA", version="1", citation=CITATION,
        description="One occupancy network per body part on the point in its bone's rest frame, blended by a "
                    "soft-max; trained per subject on its posed clothed meshes.",
        presets=load_presets("nasa", "nasa"),
    )
    Parameters = NASAParameters
    params: NASAParameters

    # ----- fitting ---------------------------------------------------------------------------

    def _constant(self) -> float:
        """The blend constant of `blend_parts` (negative: max)."""
        return -1.0 if self.params.blend == "max" else self.params.soft_blend

    def _frame_pools(self, frame, part_of_vertex: np.ndarray, rng: np.random.Generator):
        """One frame's labelled pools: occupancy points and labels, part-term points and parts."""
        from avatarbench.geometry import sample_surface
        from avatarbench.metrics.volume import inside

        p = self.params
        mesh = frame.clothed
        lo, hi = mesh.bounds()
        centre, half = (lo + hi) / 2, (hi - lo) / 2 * p.box_scale
        uniform = centre + (rng.random((p.pool_uniform, 3)) * 2 - 1) * half
        surface, _ = sample_surface(mesh, p.pool_near, seed=rng)
        near = surface + rng.normal(scale=p.near_sigma_m, size=surface.shape)
        points = np.concatenate([uniform, near])
        labels = inside(mesh, points).astype(np.float32)
        if p.label_points == "vertices":
            label_pts, parts = mesh.vertices, part_of_vertex
        else:  # surface samples, each with the part of its nearest triangle corner
            label_pts, face = sample_surface(mesh, p.pool_label, seed=rng)
            corners = mesh.faces[face]
            nearest = np.linalg.norm(mesh.vertices[corners] - label_pts[:, None], axis=-1).argmin(1)
            parts = part_of_vertex[corners[np.arange(len(face)), nearest]]
        return points, labels, label_pts, parts

    def fit(self, subject: SubjectData) -> None:
        """Train the part networks from scratch on the subject's posed clothed meshes."""
        import torch

        from avatarbench.methods.nn.part_occupancy import PartOccupancy, blend_parts

        p = self.params
        frames = subject.frames
        if not frames:
            raise ValueError(f"nasa: subject {subject.subject_id!r} has no fitting frames")
        weights = np.asarray(subject.skinning_weights)
        n_vertices = frames[0].clothed.n_vertices
        if weights.ndim != 2 or weights.shape != (n_vertices, N_PARTS):
            raise ValueError(f"nasa: skinning weights must be ({n_vertices}, {N_PARTS}) (one row per clothed-mesh "
                             f"vertex, one column per part), got {weights.shape}")
        for f in frames:
            if f.clothed.n_vertices != n_vertices:
                raise ValueError(f"nasa: frame {f.action}/{f.index} has {f.clothed.n_vertices} clothed vertices, the "
                                 f"skinning weights {n_vertices}")
            if np.shape(f.bone_transforms) != (N_PARTS, 4, 4) or np.shape(f.joints) != (N_PARTS, 3):
                raise ValueError(f"nasa: frame {f.action}/{f.index} needs bone_transforms ({N_PARTS}, 4, 4) and "
                                 f"joints ({N_PARTS}, 3), got {np.shape(f.bone_transforms)}, {np.shape(f.joints)}")
        part_of_vertex = weights.argmax(1)
        rng = np.random.default_rng([self.seed, 0])
        pools = [self._frame_pools(f, part_of_vertex, rng) for f in frames]
        dev = self.device
        as_t = lambda a, dt=torch.float32: torch.as_tensor(np.stack(a), dtype=dt, device=dev)  # noqa: E731
        points, labels = as_t([q[0] for q in pools]), as_t([q[1] for q in pools])
        label_pts, parts = as_t([q[2] for q in pools]), as_t([q[3] for q in pools], torch.long)
        inverse = as_t([np.linalg.inv(f.bone_transforms) for f in frames])
        roots = as_t([f.joints[0] for f in frames])

        model = PartOccupancy(N_PARTS, p.width, p.variant, seed=self.seed).to(dev)
        optimiser = torch.optim.Adam(model.parameters(), lr=p.lr)
        gen = torch.Generator().manual_seed(self.seed)
        n_frames, constant = len(frames), self._constant()
        for _ in progress(range(p.steps), "nasa fit"):
            # points drawn with replacement, as the official loader's tf.random.uniform indices; frames
            # uniformly (the official loader shuffles its frame files through a small buffer)
            fi = torch.randint(n_frames, (p.batch,), generator=gen).to(dev)
            ui = torch.randint(p.pool_uniform, (p.batch, p.n_uniform), generator=gen).to(dev)
            ni = p.pool_uniform + torch.randint(p.pool_near, (p.batch, p.n_near), generator=gen).to(dev)
            vi = torch.randint(label_pts.shape[1], (p.batch, p.n_label), generator=gen).to(dev)
            idx = torch.cat([ui, ni], 1)
            x = torch.gather(points[fi], 1, idx[..., None].expand(-1, -1, 3))
            y = torch.gather(labels[fi], 1, idx)
            v = torch.gather(label_pts[fi], 1, vi[..., None].expand(-1, -1, 3))
            part = torch.gather(parts[fi], 1, vi)
            # one pass over both point sets: each frame's transforms are shared
            occ_parts = model(torch.cat([x, v], 1), inverse[fi], roots[fi])  # (B, N, P)
            x_parts, v_parts = occ_parts[:, :x.shape[1]], occ_parts[:, x.shape[1]:]
            loss = ((blend_parts(x_parts, constant) - y) ** 2).mean()
            if p.label_weight > 0:
                target = 0.5 * torch.nn.functional.one_hot(part, N_PARTS).float()  # level_set x one-hot
                loss = loss + p.label_weight * ((v_parts - target) ** 2).mean()
            if p.minimal_weight > 0:
                loss = loss + p.minimal_weight * (x_parts[:, :p.n_uniform] ** 2).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        self.model = model.eval()
        self.final_loss = float(loss.detach())
        from avatarbench.methods.nn.extraction import clothing_reach

        self._reach = clothing_reach(frames)  # the extraction box grows by it
        self._subject = subject

    # ----- prediction ------------------------------------------------------------------------

    def occupancy(self, points: "torch.Tensor", query: AvatarQuery) -> "torch.Tensor":
        """Blended occupancy (N,) of posed ``points`` (N, 3) in the query's pose."""
        import torch

        from avatarbench.methods.nn.part_occupancy import blend_parts

        dev = points.device
        inverse = torch.as_tensor(np.linalg.inv(query.bone_transforms), dtype=torch.float32, device=dev)[None]
        root = torch.as_tensor(np.asarray(query.joints)[0], dtype=torch.float32, device=dev)[None]
        return blend_parts(self.model(points[None], inverse, root), self._constant())[0]

    def predict(self, query: AvatarQuery) -> Mesh:
        """The 0.5 level set of the blended occupancy in the query's pose."""
        from avatarbench.methods.nn.extraction import extract_mesh

        if not hasattr(self, "model"):
            raise RuntimeError("nasa: predict before fit")
        if np.shape(query.bone_transforms) != (N_PARTS, 4, 4) or np.shape(query.joints) != (N_PARTS, 3):
            raise ValueError(f"nasa: the query needs bone_transforms ({N_PARTS}, 4, 4) and joints ({N_PARTS}, 3), got "
                             f"{np.shape(query.bone_transforms)}, {np.shape(query.joints)}")
        p = self.params
        lo, hi = self._subject.posed_body(query).bounds()
        grow = self._reach + p.box_margin_m
        return extract_mesh(lambda x: 0.5 - self.occupancy(x, query), lo=lo - grow, hi=hi + grow,
                            spacing=p.spacing_m, coarse=p.coarse, components=p.components, device=self.device,
                            name="nasa")
