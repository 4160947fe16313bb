"""`snarf`: SNARF (Chen, Zheng, Black, Hilliges, Geiger, ICCV 2021), forward skinning with
iterative root finding, trained per subject and cloth type from scratch.

An avatar is a canonical skinning field (an MLP from a canonical point to the weights of the
24 parts, through SNARF's hierarchical softmax) and a canonical occupancy network conditioned
on the pose; a posed point's occupancy is the canonical occupancy at its canonical
correspondence, found by Broyden's method from one start per bone
(`avatarbench.methods.nn.forward_skinning`). The canonical space is SNARF's: the subject's
body with the hips spread 30 degrees (``canonical_hip_deg``), so the legs do not touch.

* ``fit``: from the subject's posed clothed meshes (as NASA here: registered meshes turned
  into occupancy), once per frame, when a step first draws it: ``pool_surface`` mesh
  vertices (drawn with replacement, as the official loader draws them) moved by N(0,
  ``near_sigma_m``) and ``pool_uniform`` points uniform in a cube of half size
  ``uniform_half_m`` about the mesh's centre, labelled by `avatarbench.metrics.volume.inside`.
  Then ``steps`` Adam steps on ``batch`` frames of ``n_surface`` + ``n_uniform`` points each:
  BCE of the aggregated occupancy (SNARF's soft blend of the converged roots' probabilities,
  gradients through the roots by implicit differentiation), plus during the first
  ``regulariser_epochs`` passes over the frames the bone occupancy (points on the canonical
  bones are inside) and the joint weights (a joint takes its part's weight, a child's joint its
  parent's) terms; gradient norm clipped at ``grad_clip``.
* ``predict``: the query pose's mesh. ``extraction_space: posed`` extracts the 0.5 level set
  in the posed space on the suite's grid (the correspondence search at every grid point, from
  every bone, the largest valid occupancy); ``canonical`` (SNARF's ``fast_mode``) extracts the
  canonical occupancy conditioned on the query pose on the same grid spacing in the canonical
  box and forward-skins the mesh's vertices with the learned weights.

With the suite's ``skinning_body_prior`` (the fairness rule of every method that learns
skinning) the field's 24 outputs correct the canonical body's closest-point weights through a
plain softmax, starting exactly at them (`BodyWeightsGrid`); without it the field is SNARF's,
from scratch through the hierarchical softmax.
"""
from __future__ import annotations

import math
from typing import Literal

import numpy as np

from avatarbench.geometry import Mesh
from avatarbench.methods.base import Method, MethodSpec, SubjectData
from avatarbench.methods.nn.progress import progress
from avatarbench.methods.params import ExtractionParameters, PriorParameters, inference, parameters
from avatarbench.methods.presets import load_presets
from avatarbench.methods.queries import AvatarQuery

__all__ = ["SNARF", "SNARFParameters", "CITATION", "canonical_pose"]

CITATION = ("Chen, Zheng, Black, Hilliges, Geiger. SNARF: Differentiable Forward Skinning for Animating "
            "Non-Rigid Neural Implicit Shapes. ICCV 2021")
N_PARTS = 24
LEFT_HIP, RIGHT_HIP = 1, 2
OUTSIDE_LOGIT = 16.0  # |logit| of a posed point with no canonical correspondence: probability ~1e-7
ALL_BONES = tuple(range(N_PARTS))


def canonical_pose(hip_deg: float) -> np.ndarray:
    """(24, 3) axis-angle pose of SNARF's canonical space: the hips turned by +-``hip_deg``
    about the forward axis (the official `param_canonical`: +-pi / 6 on the hips' z)."""
    pose = np.zeros((N_PARTS, 3))
    pose[LEFT_HIP, 2], pose[RIGHT_HIP, 2] = math.radians(hip_deg), -math.radians(hip_deg)
    return pose


@parameters
class SNARFParameters(ExtractionParameters, PriorParameters):
    """SNARF's keys (``methods/presets/snarf.yaml`` says what each is and where it comes from).
    SNARF has no `prepare`, so no checkpoint depends on them; the extraction grid and the
    skinning body prior are the suite's (`ExtractionParameters`, `PriorParameters`)."""

    skin_width: int = inference(128)
    skin_depth: int = inference(4)
    softmax: Literal["hierarchical", "plain"] = inference("hierarchical")
    logit_scale: float = inference(20.0)
    occ_width: int = inference(256)
    occ_depth: int = inference(8)
    occ_skip: tuple[int, ...] = inference((4,))
    occ_frequencies: int = inference(4)
    occ_cond_layer: int = inference(0)
    occ_init_bias: float = inference(1.0)
    train_bones: tuple[int, ...] = inference((0, 1, 2, 4, 5, 16, 17, 18, 19))
    test_bones: tuple[int, ...] = inference(ALL_BONES)
    max_steps: int = inference(50)
    tolerance: float = inference(1e-5)
    divergence: float = inference(1.0)
    soft_blend: float = inference(5.0)
    steps: int = inference(schedule=True)
    batch: int = inference(8)
    lr: float = inference(1e-3)
    grad_clip: float = inference(0.1)
    n_surface: int = inference(2000)
    n_uniform: int = inference(250)
    pool_surface: int = inference(20000)
    pool_uniform: int = inference(5000)
    near_sigma_m: float = inference(0.01)
    uniform_half_m: float = inference(1.8)
    bone_points: int = inference(5)
    bone_occ_weight: float = inference(1.0)
    bone_weight_weight: float = inference(10.0)
    regulariser_epochs: float = inference(1.0)
    canonical_hip_deg: float = inference(30.0)
    extraction_space: Literal["posed", "canonical"] = inference("posed")
    box_margin_m: float = inference(0.03)
    prior_spacing_m: float = inference(0.02)
    prior_margin_m: float = inference(0.25)

    def __post_init__(self):
        super().__post_init__()
        for key in ("skin_width", "skin_depth", "occ_width", "occ_depth", "max_steps", "steps", "batch", "n_surface",
                    "n_uniform", "pool_surface", "pool_uniform", "bone_points"):
            if getattr(self, key) <= 0:
                raise ValueError(f"{key} must be positive, got {getattr(self, key)}")
        for key in ("train_bones", "test_bones"):
            bones = getattr(self, key)
            if not bones or any(not 0 <= b < N_PARTS for b in bones) or len(set(bones)) != len(bones):
                raise ValueError(f"{key} must be distinct part indices in 0..23, got {bones}")
        if not (self.tolerance > 0 and self.divergence > self.tolerance and self.lr > 0 and self.grad_clip >= 0
                and self.near_sigma_m >= 0 and self.uniform_half_m > 0 and self.regulariser_epochs >= 0
                and self.box_margin_m >= 0 and self.soft_blend >= 0 and self.prior_spacing_m > 0
                and self.prior_margin_m >= 0):
            raise ValueError("tolerance, lr, uniform_half_m, prior_spacing_m must be positive, divergence above the "
                             "tolerance; grad_clip, near_sigma_m, regulariser_epochs, box_margin_m, soft_blend, "
                             "prior_margin_m >= 0")
        if not 0 <= self.occ_cond_layer < self.occ_depth + 1:
            raise ValueError(f"occ_cond_layer must be a layer of the occupancy network (0..{self.occ_depth}), got "
                             f"{self.occ_cond_layer}")


class SNARF(Method):
    spec = MethodSpec(
        name="snarf", fits_on="registered", title="SNARF", version="1", citation=CITATION,
        description="A canonical occupancy network and forward skinning field; posed points reach canonical "
                    "space by Broyden root finding; trained per subject on its posed clothed meshes.",
        presets=load_presets("snarf", "snarf"),
    )
    Parameters = SNARFParameters
    params: SNARFParameters

    # ----- networks ---------------------------------------------------------------------------

    def _build(self, prior=None):
        """The skinning field and the occupancy network at their initialisation; ``prior`` (a
        `BodyWeightsGrid`) makes the field a zero-initialised correction of it."""
        import torch

        from avatarbench.datasets.skeleton import SMPL_PARENTS
        from avatarbench.methods.nn.forward_skinning import ForwardSkinning, ImplicitNetwork, hierarchical_logits

        p = self.params
        torch.manual_seed(self.seed)
        softmax = "plain" if prior is not None else p.softmax
        n_out = hierarchical_logits(SMPL_PARENTS) if softmax == "hierarchical" else N_PARTS
        field = ImplicitNetwork(n_out, p.skin_width, p.skin_depth, zero_last=prior is not None)
        self.skinning = ForwardSkinning(field, SMPL_PARENTS, softmax=softmax, logit_scale=p.logit_scale,
                                        max_steps=p.max_steps, tolerance=p.tolerance, divergence=p.divergence,
                                        prior=prior).to(self.device)
        self.occupancy_net = ImplicitNetwork(1, p.occ_width, p.occ_depth, n_frequencies=p.occ_frequencies,
                                             skip_layers=p.occ_skip, cond_layers=(p.occ_cond_layer,),
                                             cond_dim=3 * (N_PARTS - 1), geometric_init=True, bias=p.occ_init_bias
                                             ).to(self.device)

    def _posed_logits(self, x, tfs, cond, *, training: bool):
        """Occupancy logits (B, N) of posed points x (B, N, 3) under transforms (B, 24, 4, 4)
        from the canonical space, with the pose condition (B, 69)."""
        from avatarbench.methods.nn.forward_skinning import aggregate_occupancy

        p = self.params
        bones = p.train_bones if training else p.test_bones
        xc, valid = self.skinning.correspondences(x, tfs, bones, exact_jacobian=training, differentiable=training)
        b, n, i, _ = xc.shape
        logits = self.occupancy_net(xc.reshape(b, n * i, 3), cond).reshape(b, n, i)
        return aggregate_occupancy(logits, valid, mode="softmax" if training else "max", soft_blend=p.soft_blend)

    # ----- fitting ----------------------------------------------------------------------------

    def _canonical(self, subject: SubjectData):
        """The subject's body in the canonical pose: bone transforms (24, 4, 4) from the rest
        pose, joints (24, 3) and vertices (V, 3)."""
        import torch

        posed = subject.body.pose(subject.shape, torch.as_tensor(canonical_pose(self.params.canonical_hip_deg))[None])
        return tuple(a[0].detach().cpu().double().numpy() for a in (posed.bone_transforms, posed.joints, posed.vertices))

    def _frame_pools(self, frame, rng: np.random.Generator):
        """One frame's labelled points: ``pool_surface`` mesh vertices (drawn with replacement,
        as the official loader draws them) moved by N(0, ``near_sigma_m``) and ``pool_uniform``
        points uniform in the cube about the mesh's centre, labelled inside / outside."""
        from avatarbench.metrics.volume import inside

        p = self.params
        mesh = frame.clothed
        near = mesh.vertices[rng.integers(mesh.n_vertices, size=p.pool_surface)]
        near = near + rng.normal(scale=p.near_sigma_m, size=near.shape)
        centre = mesh.bounds().mean(axis=0)
        uniform = centre + rng.uniform(-p.uniform_half_m, p.uniform_half_m, (p.pool_uniform, 3))
        points = np.concatenate([near, uniform])
        return points, inside(mesh, points).astype(np.float32)

    def fit(self, subject: SubjectData) -> None:
        """Train the skinning field and the occupancy network from scratch on the subject's
        posed clothed meshes."""
        import torch

        from avatarbench.datasets.skeleton import SMPL_PARENTS

        p = self.params
        frames = subject.frames
        if not frames:
            raise ValueError(f"snarf: subject {subject.subject_id!r} has no fitting frames")
        for f in frames:
            if np.shape(f.bone_transforms) != (N_PARTS, 4, 4) or np.shape(f.pose) != (N_PARTS, 3):
                raise ValueError(f"snarf: frame {f.action}/{f.index} needs bone_transforms ({N_PARTS}, 4, 4) and a pose "
                                 f"({N_PARTS}, 3), got {np.shape(f.bone_transforms)}, {np.shape(f.pose)}")
        dev = self.device
        tfs_c, joints_c, canonical_body = self._canonical(subject)
        prior = None
        if p.skinning_body_prior:  # the canonical body's closest-point weights, tabulated once
            from avatarbench.methods.nn.forward_skinning import BodyWeightsGrid
            from avatarbench.methods.nn.skinning import BodyWeightsPrior

            lo, hi = canonical_body.min(0) - p.prior_margin_m, canonical_body.max(0) + p.prior_margin_m
            weights = np.asarray(subject.skinning_weights, dtype=np.float64)
            if weights.shape != (len(canonical_body), N_PARTS):
                raise ValueError(f"snarf: skinning weights must be ({len(canonical_body)}, {N_PARTS}) (one row per body "
                                 f"vertex), got {weights.shape}")
            prior = BodyWeightsGrid.from_function(BodyWeightsPrior(canonical_body, subject.faces, weights), lo, hi,
                                                  p.prior_spacing_m)
        self._build(prior)
        self._tfs_c_inv = np.linalg.inv(tfs_c)
        as_t = lambda a, dt=torch.float32: torch.as_tensor(np.stack(a), dtype=dt, device=dev)  # noqa: E731
        n_frames, n_pool = len(frames), p.pool_surface + p.pool_uniform
        # A frame's pool is labelled when a step first draws it, from its own generator: the
        # same labels as labelling every frame first, at the cost of the frames the schedule
        # reaches (a short schedule draws few of them).
        points = torch.empty(n_frames, n_pool, 3, device=dev)
        labels = torch.empty(n_frames, n_pool, device=dev)
        labelled = np.zeros(n_frames, dtype=bool)
        tfs = as_t([f.bone_transforms @ self._tfs_c_inv for f in frames])  # canonical -> posed
        cond = as_t([self._condition(f.pose) for f in frames])
        joints = torch.as_tensor(joints_c, dtype=torch.float32, device=dev)
        bones = [(q, c) for c, q in enumerate(SMPL_PARENTS) if q >= 0]
        joint_targets = torch.eye(N_PARTS, device=dev)
        child_targets = joint_targets[[q for q, _ in bones]]
        params = list(self.skinning.parameters()) + list(self.occupancy_net.parameters())
        optimiser = torch.optim.Adam(params, lr=p.lr)
        gen = torch.Generator().manual_seed(self.seed)
        regularised_steps = math.ceil(p.regulariser_epochs * n_frames / p.batch)
        self.losses = []
        for step in progress(range(p.steps), "snarf fit"):
            fi = torch.randint(n_frames, (p.batch,), generator=gen)
            for i in fi.unique().tolist():
                if not labelled[i]:
                    x_i, y_i = self._frame_pools(frames[i], np.random.default_rng([self.seed, 0, i]))
                    points[i], labels[i], labelled[i] = torch.as_tensor(x_i), torch.as_tensor(y_i), True
            fi = fi.to(dev)
            si = torch.randint(p.pool_surface, (p.batch, p.n_surface), generator=gen)
            ui = p.pool_surface + torch.randint(p.pool_uniform, (p.batch, p.n_uniform), generator=gen)
            idx = torch.cat([si, ui], 1).to(dev)
            x = torch.gather(points[fi], 1, idx[..., None].expand(-1, -1, 3))
            y = torch.gather(labels[fi], 1, idx)
            logits = self._posed_logits(x, tfs[fi], cond[fi], training=True)
            loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, y)
            if step < regularised_steps:
                if p.bone_occ_weight > 0:  # points along the canonical bones are inside
                    t = torch.linspace(0, 1, p.bone_points, device=dev)[None, :] \
                        + 0.1 * torch.randn(len(bones), p.bone_points, generator=gen).to(dev)
                    t = t.clamp(0, 1)
                    start, end = joints[[q for q, _ in bones]], joints[[c for _, c in bones]]
                    on_bones = (start[:, None] + t[..., None] * (end - start)[:, None]).reshape(1, -1, 3)
                    occ = self.occupancy_net(on_bones.expand(p.batch, -1, -1), cond[fi])[..., 0]
                    loss = loss + p.bone_occ_weight * torch.nn.functional.binary_cross_entropy_with_logits(
                        occ, torch.ones_like(occ))
                if p.bone_weight_weight > 0:  # a joint takes its part's weight, a child's joint its parent's
                    at = torch.cat([joints, joints[[c for _, c in bones]]])[None]
                    want = torch.cat([joint_targets, child_targets])[None]
                    w = self.skinning.weights(at)
                    loss = loss + p.bone_weight_weight * torch.nn.functional.mse_loss(w, want)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            if p.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, p.grad_clip)
            optimiser.step()
            self.losses.append(float(loss.detach()))
        self.labelled_frames = int(labelled.sum())
        self.skinning.eval()
        self.occupancy_net.eval()
        from avatarbench.methods.nn.extraction import clothing_reach

        self._reach = clothing_reach(frames)  # the extraction box grows by it
        self._subject = subject
        self._canonical_body = canonical_body

    @staticmethod
    def _condition(pose: np.ndarray) -> np.ndarray:
        """SNARF's pose condition: the 23 non-root axis-angle rotations / pi (69,)."""
        return np.asarray(pose, dtype=np.float64)[1:].reshape(-1) / np.pi

    # ----- prediction -------------------------------------------------------------------------

    def _query_tensors(self, query: AvatarQuery):
        """The query's canonical -> posed transforms (1, 24, 4, 4) and pose condition (1, 69)."""
        import torch

        if not hasattr(self, "_subject"):
            raise RuntimeError("snarf: predict before fit")
        if np.shape(query.bone_transforms) != (N_PARTS, 4, 4) or np.shape(query.pose) != (N_PARTS, 3):
            raise ValueError(f"snarf: the query needs bone_transforms ({N_PARTS}, 4, 4) and a pose ({N_PARTS}, 3), got "
                             f"{np.shape(query.bone_transforms)}, {np.shape(query.pose)}")
        dev = self.device
        tfs = torch.as_tensor(query.bone_transforms @ self._tfs_c_inv, dtype=torch.float32, device=dev)[None]
        cond = torch.as_tensor(self._condition(query.pose), dtype=torch.float32, device=dev)[None]
        return tfs, cond

    def _canonical_surface(self, cond) -> Mesh:
        """The canonical occupancy's 0.5 level set under the pose condition (1, 69), on the
        suite's grid over the canonical body's box grown by the clothing's reach."""
        import torch

        from avatarbench.methods.nn.extraction import extract_mesh

        p = self.params
        grow = self._reach + p.box_margin_m
        lo, hi = self._canonical_body.min(0), self._canonical_body.max(0)
        with torch.no_grad():
            return extract_mesh(lambda x: -self.occupancy_net(x[None].float(), cond)[0, :, 0], lo=lo - grow,
                                hi=hi + grow, spacing=p.spacing_m, coarse=p.coarse, components=p.components,
                                device=self.device, name="snarf canonical")

    def extracted_mesh(self, query: AvatarQuery) -> Mesh:
        """The mesh as the grid extracts it: posed with ``extraction_space: posed``, else the
        canonical one (before forward skinning)."""
        if self.params.extraction_space == "posed":
            return self.predict(query)
        return self._canonical_surface(self._query_tensors(query)[1])

    def predict(self, query: AvatarQuery) -> Mesh:
        """The query pose's 0.5 level set (see the module docstring for the two spaces)."""
        import torch

        from avatarbench.methods.nn.extraction import extract_mesh

        tfs, cond = self._query_tensors(query)
        p = self.params
        if p.extraction_space == "posed":
            lo, hi = self._subject.posed_body(query).bounds()
            grow = self._reach + p.box_margin_m
            with torch.no_grad():  # a grid point without a converged root is outside: a finite logit for the grid
                return extract_mesh(lambda x: -self._posed_logits(x[None].float(), tfs, cond, training=False)[0]
                                    .clamp_min(-OUTSIDE_LOGIT), lo=lo - grow, hi=hi + grow, spacing=p.spacing_m,
                                    coarse=p.coarse, components=p.components, batch=4096, device=self.device,
                                    name="snarf")
        canonical = self._canonical_surface(cond)
        with torch.no_grad():
            xc = torch.tensor(canonical.vertices, dtype=torch.float32, device=self.device)[None]
            posed = self.skinning.forward_skin(xc, tfs)[0].cpu().numpy().astype(np.float64)
        return Mesh(posed, canonical.faces, name="snarf")
