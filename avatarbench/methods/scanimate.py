"""`scanimate`: SCANimate (Saito, Yang, Ma, Black, CVPR 2021), skinned clothed avatar networks.

Trained per subject and cloth type from scratch, all in `fit` (as MetaAvatar's comparison ran
it: supplementary Sec. 3.3), on point clouds drawn anew at every step on the posed clothed
meshes, with their face normals; there is no `prepare`. Three stages, as the official
apps/train_scanimate.py:

1. pre-training of the skinning fields (``pretrain_epochs``): the inverse field (posed space,
   a per-frame latent code) and the forward field (canonical space) learn the body's weights
   on the posed and the canonical body vertices (x10), the inverse field a sparsity term
   (x0.001) and a latent-norm term (x0.01), the forward field the weights of the nearest posed
   body vertex at the inverse field's canonicalisation of the clothed points (x1);
2. cycle training (``cycle_epochs``, continuing stage 1's optimisers and learning rate): both
   fields together, with the nearest-vertex weights on the clothed points (x1), the smoothness
   of the inverse weights over the corners of sampled triangles (x0.1), the cycle distance
   |forward(inverse(x)) - x| (x0.1, x10 at half and three quarters of the stage), the
   consistency ||w_fwd(x_c) - w_inv(x)||^2 (x1), sparsity and latent terms as in stage 1;
3. the canonical IGR SDF (``sdf_epochs``): the clothed points and normals canonicalised by the
   fixed inverse field (on the triangles that survived the distorted-triangle removal, hands and
   feet replaced by the rest body's), the pose input masked per point by its forward weights
   through the pose map (`nn.scanimate_networks.pose_map`).

``predict`` extracts the SDF conditioned on the query pose (hands and feet zeroed, wrists and
ankles clipped, as the official test loader's ``filter_smpl_pose``) in the canonical box around
the subject's rest body, coarse to fine, and poses the mesh by the forward weights with the
bone transforms of that filtered pose.

Posed points are taken relative to the root (the official code removes the global rotation and
translation before its skinning fields: ``inv_rootT``), and the forward / SDF box is the
official one around the rest body (x +-0.55, y +-0.6, z +-1.5 of its extent about the centre).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from avatarbench.geometry import Mesh
from avatarbench.methods.base import Method, MethodSpec, SubjectData
from avatarbench.methods.nn.progress import progress
from avatarbench.methods.params import ExtractionParameters, PriorParameters, inference, parameters
from avatarbench.methods.presets import load_presets
from avatarbench.methods.queries import AvatarQuery

if TYPE_CHECKING:
    import torch

__all__ = ["SCANimate", "SCANimateParameters", "CITATION", "filter_pose", "extremity_planes"]

CITATION = ("Saito, Yang, Ma, Black. SCANimate: Weakly Supervised Learning of Skinned Clothed Avatar Networks. "
            "CVPR 2021")

# loss weights of configs/example.yaml (model.fwd_skin_net / inv_skin_net / igr_net)
W_SMPL, W_SCAN, W_CYCLE, W_SMOOTH, W_SPARSE, P_SPARSE, W_LATENT_SKIN = 10.0, 1.0, 0.1, 0.1, 0.001, 0.8, 0.01
W_SDF, W_NORMAL, W_EIKONAL, W_BBOX, W_NONZERO, W_LATENT_SDF = 1.0, 1.0, 1.0, 1.0, 0.1, 1.0

HANDS_FEET = (10, 11, 22, 23)  # left/right foot, left/right hand: pose zeroed at test time
WRISTS, ANKLES = (20, 21), (7, 8)


@parameters
class SCANimateParameters(ExtractionParameters, PriorParameters):
    """SCANimate's keys (``methods/presets/scanimate.yaml`` says what each is). All are read by
    `fit` / `predict` (there is no `prepare`)."""

    skin_width: int = inference(256)
    skin_frequencies: int = inference(4)
    inv_latent: int = inference(64)
    sdf_width: int = inference(512)
    sdf_frequencies: int = inference(4)
    sdf_latent: int = inference(64)
    n_surface: int = inference(8000)
    n_body: int | None = inference(None)
    n_edge: int = inference(5000)
    n_scan_igr: int = inference(5000)
    n_body_igr: int = inference(5000)
    n_bbox: int = inference(2000)
    n_bound: int = inference(500)
    sigma_body: float = inference(0.05)
    batch: int = inference(4)
    # the three stages' lengths in passes over the frames, fractional where a schedule is scaled
    pretrain_epochs: float = inference(80.0, schedule=True)
    cycle_epochs: float = inference(200.0, schedule=True)
    sdf_epochs: float = inference(1000.0, schedule=True)
    lr_skin: float = inference(0.004)
    lr_sdf: float = inference(0.004)
    triangle_removal: Literal["on", "off"] = inference("on")
    max_stretch: float = inference(2.0)
    replace_hands_feet: bool = inference(True)
    test_pose_filter: bool = inference(True)

    def __post_init__(self):
        super().__post_init__()
        for key in ("n_surface", "batch", "skin_width", "sdf_width"):
            if getattr(self, key) < 1:
                raise ValueError(f"{key} must be >= 1, got {getattr(self, key)}")
        if self.max_stretch <= 1.0:
            raise ValueError(f"max_stretch must be > 1 (an edge ratio), got {self.max_stretch}")


def filter_pose(pose: np.ndarray, clip: float = 0.1) -> np.ndarray:
    """The official test-time ``filter_smpl_pose`` (lib/data/CapeDataset.py:37-56) on a (24, 3)
    axis-angle pose: hands and feet zero, wrists clipped to +-clip, ankles to +-2 clip per
    component. Returns a copy."""
    out = np.array(pose, dtype=np.float64, copy=True)
    out[list(HANDS_FEET)] = 0.0
    out[list(WRISTS)] = np.clip(out[list(WRISTS)], -clip, clip)
    out[list(ANKLES)] = np.clip(out[list(ANKLES)], -2 * clip, 2 * clip)
    return out


def extremity_planes(rest_joints: np.ndarray) -> tuple[float, float, float]:
    """(left-hand x, right-hand x, feet y) of the official ``replace_hands_feet`` on the Anny
    rest body (+x left, +y up): the hand joints' x (SMPL: the palm-centre vertices 2005 / 5509)
    and the ankles' mean height (SMPL: ankle vertices 3392 / 6730, about 5 cm above the floor)."""
    return float(rest_joints[22, 0]), float(rest_joints[23, 0]), float(0.5 * (rest_joints[7, 1] + rest_joints[8, 1]))


@dataclass(eq=False)
class _Frame:
    """A training frame, root-relative: posed clothed vertices, faces' normals and areas, the
    posed body and its nearest-vertex tree, bone transforms and the inverse field's box, and
    (with ``skinning_body_prior``) the posed body's weights prior."""

    vertices: np.ndarray
    faces: np.ndarray
    convex: np.ndarray
    face_normals: np.ndarray
    areas: np.ndarray
    body: np.ndarray
    tree: Any
    transforms: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    pose: np.ndarray
    prior: Any = None


class SCANimate(Method):
    spec = MethodSpec(
        name="scanimate", fits_on="registered", title="SCANimate", version="1", citation=CITATION,
        description="Forward and inverse skinning fields learned with cycle consistency from posed point clouds, "
                    "and a canonical IGR SDF conditioned on the pose masked by each point's skinning weights.",
        presets=load_presets("scanimate", "scanimate"),
    )
    Parameters = SCANimateParameters
    params: SCANimateParameters

    def __init__(self, seed: int = 0, device: str = "cpu", **params: Any):
        super().__init__(seed, device, **params)
        self.fwd = self.inv = self.sdf = None
        self.rest_prior = None  # with skinning_body_prior: the rest body's weights, set by fit
        self.losses: dict[str, list[float]] = {}

    # ----- helpers ------------------------------------------------------------------------

    def _t(self, a) -> "torch.Tensor":
        import torch

        return torch.tensor(np.asarray(a), dtype=torch.float32, device=self.device)

    def _steps(self, epochs: float, n_frames: int) -> int:
        """Steps of a stage: ``epochs`` passes over the frames in batches (rounded, at least
        one). Each stage places its learning-rate milestones at fractions of its steps, so a
        schedule scaled as a whole keeps its shape."""
        return max(1, round(epochs * -(-n_frames // self.params.batch)))

    @staticmethod
    def _check_subject(subject: SubjectData) -> None:
        if not subject.frames:
            raise ValueError(f"{subject.subject_id}: no fitting frames")
        w = np.asarray(subject.skinning_weights)
        if w.ndim != 2 or w.shape[1] != 24:
            raise ValueError(f"{subject.subject_id}: skinning_weights must be (V, 24), got {w.shape}")
        for f in subject.frames:
            if f.body.n_vertices != w.shape[0]:
                raise ValueError(f"{subject.subject_id}: frame {f.action}/{f.index} has a body of {f.body.n_vertices} "
                                 f"vertices, the skinning weights {w.shape[0]}")
            if f.clothed.n_faces == 0:
                raise ValueError(f"{subject.subject_id}: frame {f.action}/{f.index} has a clothed mesh without faces")
            if np.asarray(f.bone_transforms).shape != (24, 4, 4):
                raise ValueError(f"{subject.subject_id}: bone_transforms must be (24, 4, 4), got "
                                 f"{np.asarray(f.bone_transforms).shape}")

    def _frames(self, subject: SubjectData) -> list[_Frame]:
        from avatarbench.geometry import kd_tree

        from avatarbench.methods.nn.scanimate_networks import convex_triangles
        from avatarbench.methods.nn.skinning import BodyWeightsPrior

        out = []
        for f in subject.frames:
            root_inv = np.linalg.inv(f.bone_transforms[0])
            local = lambda v: v @ root_inv[:3, :3].T + root_inv[:3, 3]  # noqa: E731
            verts, body = local(f.clothed.vertices), local(f.body.vertices)
            mesh = Mesh(verts, f.clothed.faces)
            lo, hi = body.min(0), body.max(0)  # the posed body's box, grown by 20 % of its extent
            pad = 0.2 * (hi - lo)
            faces = np.asarray(f.clothed.faces)
            convex = convex_triangles(verts, faces, mesh.vertex_normals())
            prior = BodyWeightsPrior(body, f.body.faces, self.weights) if self.params.skinning_body_prior else None
            out.append(_Frame(verts, faces, convex, mesh.face_normals(), mesh.face_areas(), body, kd_tree(body),
                              root_inv[None] @ f.bone_transforms, lo - pad, hi + pad, np.asarray(f.pose), prior))
        return out

    def _sample(self, fr: _Frame, n: int, rng: np.random.Generator, mask: np.ndarray | None = None):
        """n points uniform by area on the frame's clothed surface (restricted to the faces of
        ``mask``), with their faces' normals."""
        faces = fr.faces
        p = fr.areas if mask is None else fr.areas * mask
        face = rng.choice(len(faces), size=n, p=p / p.sum())
        r1, r2 = rng.random(n), rng.random(n)
        s = np.sqrt(r1)
        t = fr.vertices[faces[face]]
        pts = (1 - s)[:, None] * t[:, 0] + (s * (1 - r2))[:, None] * t[:, 1] + (s * r2)[:, None] * t[:, 2]
        return pts, fr.face_normals[face]

    def _inverse(self, x: "torch.Tensor", idx: np.ndarray, frames: list[_Frame]):
        """Inverse weights (B, N, 24) of root-relative posed points x (B, N, 3) of frames ``idx``."""
        import torch

        from avatarbench.methods.nn.scanimate_networks import normalise_to_box

        lo = self._t(np.stack([frames[i].lo for i in idx]))[:, None]
        hi = self._t(np.stack([frames[i].hi for i in idx]))[:, None]
        z = self.latents[torch.as_tensor(idx, device=x.device)]
        prior = (torch.stack([frames[i].prior.of_tensor(x[k]) for k, i in enumerate(idx)])
                 if self.params.skinning_body_prior else None)
        return self.inv(normalise_to_box(x, lo, hi), z, prior), z

    def _forward(self, x: "torch.Tensor") -> "torch.Tensor":
        from avatarbench.methods.nn.scanimate_networks import normalise_to_box

        prior = self.rest_prior.of_tensor(x) if self.rest_prior is not None else None
        return self.fwd(normalise_to_box(x, self.box_lo, self.box_hi), prior=prior)

    def _canonicalise(self, x, w, transforms):
        from avatarbench.methods.nn.scanimate_networks import apply_transforms, blend_transforms

        inv_t = torch_inverse(blend_transforms(w, transforms))
        return apply_transforms(inv_t, x), inv_t

    # ----- fit ----------------------------------------------------------------------------

    def fit(self, subject: SubjectData) -> None:
        """All three stages on the subject's frames (see the module docstring)."""
        import torch

        from avatarbench.methods.nn.scanimate_networks import PoseMaskedSDF, SkinningField, pose_map
        from avatarbench.methods.nn.skinning import BodyWeightsPrior

        self._check_subject(subject)
        p = self.params
        torch.manual_seed(self.seed)
        self.subject = subject
        with torch.no_grad():
            rest_v, rest_j = subject.body.rest_state(torch.as_tensor(subject.shape))
        self.rest_v, self.rest_j = rest_v[0].double().cpu().numpy(), rest_j[0].double().cpu().numpy()
        lo, hi = self.rest_v.min(0), self.rest_v.max(0)
        centre, size = 0.5 * (lo + hi), hi - lo
        half = np.array([0.55, 0.6, 1.5]) * size  # train_scanimate.py:593-596
        self.box_lo_np, self.box_hi_np = centre - half, centre + half
        self.box_lo, self.box_hi = self._t(self.box_lo_np), self._t(self.box_hi_np)
        self.weights = np.asarray(subject.skinning_weights, dtype=np.float64)
        self.faces = np.asarray(subject.faces)
        prior = p.skinning_body_prior  # the fields then correct the body's weights, starting as them
        self.rest_prior = BodyWeightsPrior(self.rest_v, self.faces, self.weights) if prior else None
        frames = self._frames(subject)
        self.fwd = SkinningField(p.skin_width, p.skin_frequencies, 0, zero_last=prior).to(self.device)
        self.inv = SkinningField(p.skin_width, p.skin_frequencies, p.inv_latent, zero_last=prior).to(self.device)
        # drawn on the CPU's generator, so a CUDA run starts from the CPU run's latents
        self.latents = torch.nn.Parameter(torch.randn(len(frames), p.inv_latent).to(self.device)
                                          / np.sqrt(max(p.inv_latent, 1)))
        self.sdf = PoseMaskedSDF(p.sdf_width, p.sdf_frequencies, p.sdf_latent).to(self.device)
        self.posemap = pose_map().to(self.device)
        self.losses = {"pretrain": [], "cycle": [], "sdf": []}
        opt_fwd = torch.optim.Adam(self.fwd.parameters(), lr=p.lr_skin)
        opt_inv = torch.optim.Adam(list(self.inv.parameters()) + [self.latents], lr=p.lr_skin)
        started = time.perf_counter()
        self._skinning_stage(frames, "pretrain", p.pretrain_epochs, opt_fwd, opt_inv,
                             np.random.default_rng([self.seed, 1]))
        self.stage_seconds = {"pretrain": time.perf_counter() - started}
        self._skinning_stage(frames, "cycle", p.cycle_epochs, opt_fwd, opt_inv, np.random.default_rng([self.seed, 2]))
        self.stage_seconds["cycle"] = time.perf_counter() - started - sum(self.stage_seconds.values())
        for net in (self.fwd, self.inv):
            net.requires_grad_(False)
        self.latents.requires_grad_(False)
        self.valid = [self.valid_triangles(frames, i) for i in range(len(frames))]
        self.kept_share = float(np.mean([v.mean() for v in self.valid]))
        self._sdf_stage(frames, np.random.default_rng([self.seed, 3]))
        self.sdf.requires_grad_(False)
        self.stage_seconds["sdf"] = time.perf_counter() - started - sum(self.stage_seconds.values())

    def valid_triangles(self, frames: list[_Frame], i: int) -> np.ndarray:
        """(F,) triangles the SDF stage samples: with ``triangle_removal: on`` the official
        ``compute_valid_tri`` (train_scanimate.py:714): drop those the inverse field's
        canonicalisation stretches more than ``max_stretch`` (convex triangles) or 3 (the
        others), or shrinks below 0.1, those not inside the posed body's box, then the ring of
        triangles on the boundary of the rest."""
        import torch

        from avatarbench.methods.nn.scanimate_networks import boundary_triangles, distorted_triangles

        fr = frames[i]
        keep = np.ones(len(fr.faces), dtype=bool)
        if self.params.triangle_removal == "off":
            return keep
        with torch.no_grad():
            x = self._t(fr.vertices)[None]
            w, _ = self._inverse(x, np.array([i]), frames)
            xc, _ = self._canonicalise(x, w, self._t(fr.transforms)[None])
        keep &= ~distorted_triangles(fr.vertices, xc[0].double().cpu().numpy(), fr.faces,
                                     max_stretch=self.params.max_stretch, convex=fr.convex)
        keep &= ((fr.vertices[fr.faces] > fr.lo) & (fr.vertices[fr.faces] < fr.hi)).all(axis=(1, 2))  # in the box
        ring = boundary_triangles(fr.faces[keep])
        idx = np.flatnonzero(keep)
        keep[idx[ring]] = False
        if not keep.any():
            raise ValueError(f"{self.spec.name}: the distorted-triangle removal dropped every triangle of a frame")
        return keep

    def _skinning_stage(self, frames: list[_Frame], stage: str, epochs: float, opt_fwd, opt_inv,
                        rng: np.random.Generator) -> None:
        """Stage 1 (``pretrain``) or 2 (``cycle``) of the skinning fields (train_scanimate.py:180-370)."""
        from avatarbench.methods.nn.scanimate_networks import apply_transforms, blend_transforms

        p = self.params
        n_steps = self._steps(epochs, len(frames))
        milestones = {n_steps // 2, 3 * (n_steps // 4)}
        w_cycle = W_CYCLE
        rest = self._t(self.rest_v)[None]
        target = self._t(self.weights)[None]
        order = []
        for step in progress(range(n_steps), f"scanimate: {stage} steps"):
            if step in milestones and step > 0:
                for opt in (opt_fwd, opt_inv):
                    for g in opt.param_groups:
                        g["lr"] *= 0.1
                if stage == "cycle":
                    w_cycle *= 10.0
            if not order:  # frames in order, as the official loader (shuffle=False)
                order = [np.arange(s, min(s + p.batch, len(frames))) for s in range(0, len(frames), p.batch)]
            idx = order.pop(0)
            body_idx = (slice(None) if p.n_body is None or p.n_body >= len(self.rest_v)
                        else rng.choice(len(self.rest_v), p.n_body, replace=False))
            pts, nearest = [], []
            for i in idx:
                x, _ = self._sample(frames[i], p.n_surface, rng)
                pts.append(x)
                nearest.append(self.weights[frames[i].tree.query(x)[1]])  # compute_knn_feat: nearest body vertex
            x = self._t(np.stack(pts))
            w_near = self._t(np.stack(nearest))
            transforms = self._t(np.stack([frames[i].transforms for i in idx]))
            body_p = self._t(np.stack([frames[i].body[body_idx] for i in idx]))
            w_body = target[:, body_idx].expand(len(idx), -1, -1)
            # inverse field
            w_body_p, z = self._inverse(body_p, idx, frames)
            w_x, _ = self._inverse(x, idx, frames)
            loss_inv = W_SMPL * ((w_body_p - w_body) ** 2).mean()
            loss_inv = loss_inv + W_SPARSE * ((w_x.abs() + 1e-12) ** P_SPARSE).sum(-1).mean()
            loss_inv = loss_inv + W_LATENT_SKIN * z.norm(dim=-1).mean()
            xc = apply_transforms(torch_inverse(blend_transforms(w_x, transforms)), x)
            # forward field
            w_body_c = self._forward(rest[:, body_idx])
            loss_fwd = W_SMPL * ((w_body_c - target[:, body_idx]) ** 2).mean()
            if stage == "pretrain":
                loss_fwd = loss_fwd + W_SCAN * ((self._forward(xc.detach()) - w_near) ** 2).mean()
                opt_inv.zero_grad(set_to_none=True)
                loss_inv.backward()
                opt_inv.step()
                opt_fwd.zero_grad(set_to_none=True)
                loss_fwd.backward()
                opt_fwd.step()
                self.losses[stage].append(float(loss_inv.detach() + loss_fwd.detach()))
                continue
            loss_inv = loss_inv + W_SCAN * ((w_x - w_near) ** 2).mean()
            n_tri = min([p.n_edge] + [len(frames[i].faces) for i in idx])
            tri = [rng.choice(len(frames[i].faces), n_tri, replace=False) for i in idx]
            # the corners (B, T, 3, 3) of T random triangles a frame
            corners = self._t(np.stack([frames[i].vertices[frames[i].faces[t]] for i, t in zip(idx, tri)]))
            w_tri, _ = self._inverse(corners.reshape(len(idx), -1, 3), idx, frames)
            w_tri = w_tri.reshape(len(idx), -1, 3, w_tri.shape[-1])
            smooth = sum((w_tri[:, :, a] - w_tri[:, :, b]).abs().sum(-1) for a, b in ((0, 1), (1, 2), (2, 0)))
            convex = self._t(np.stack([frames[i].convex[t] for i, t in zip(idx, tri)]))  # w_tri: 1 convex, 0 not
            loss_inv = loss_inv + W_SMOOTH * (convex * smooth).mean()
            w_c = self._forward(xc)
            reposed = apply_transforms(blend_transforms(w_c, transforms), xc)
            loss_fwd = loss_fwd + w_cycle * (reposed - x).abs().mean()
            loss_fwd = loss_fwd + W_SCAN * ((w_c - w_x) ** 2).sum(-1).mean()
            loss = loss_inv + loss_fwd
            opt_fwd.zero_grad(set_to_none=True)
            opt_inv.zero_grad(set_to_none=True)
            loss.backward()
            opt_fwd.step()
            opt_inv.step()
            self.losses[stage].append(float(loss.detach()))

    def _replace_hands_feet(self, xc: np.ndarray, nc: np.ndarray, rng: np.random.Generator):
        """The official ``replace_hands_feet`` (lib/mesh_util.py:29-76): canonical clothed points
        beyond the hand planes or below the feet plane give way to the rest body's vertices
        there (3 cm margin), with the body's normals; as many points in all as before."""
        n = len(xc)
        left_x, right_x, feet_y = extremity_planes(self.rest_j)
        keep = (xc[:, 0] < left_x) & (xc[:, 0] > right_x) & (xc[:, 1] > feet_y)
        body = np.flatnonzero((self.rest_v[:, 0] > left_x - 0.03) | (self.rest_v[:, 0] < right_x + 0.03)
                              | (self.rest_v[:, 1] < feet_y + 0.03))
        if len(body) > n // 2:  # at CPU point counts the body part would crowd out the clothing
            body = rng.choice(body, n // 2, replace=False)
        kept = np.flatnonzero(keep)
        if len(kept) == 0:
            return xc, nc
        pick = rng.choice(kept, n - len(body), replace=len(kept) < n - len(body))
        return (np.concatenate([self.rest_v[body], xc[pick]]),
                np.concatenate([self.rest_normals[body], nc[pick]]))

    def _sdf_stage(self, frames: list[_Frame], rng: np.random.Generator) -> None:
        """Stage 3, the canonical IGR SDF (train_scanimate.py:372-529; IGRSDFNet.py:229-322)."""
        import torch

        from avatarbench.methods.nn.scanimate_networks import pose_features

        p = self.params
        self.rest_normals = Mesh(self.rest_v, self.faces).vertex_normals()
        n_steps = self._steps(p.sdf_epochs, len(frames))
        opt = torch.optim.Adam([{"params": [q for n_, q in self.sdf.named_parameters() if n_ != "latent"],
                                 "lr": p.lr_sdf},
                                {"params": [self.sdf.latent], "lr": 0.1 * p.lr_sdf}])
        quarter, half, three = n_steps // 4, n_steps // 2, 3 * (n_steps // 4)
        poses = self._t(np.stack([fr.pose for fr in frames]))
        order = []
        for step in progress(range(n_steps), "scanimate: SDF steps"):
            for g in opt.param_groups:
                if step > 0 and step == quarter:
                    g["lr"] *= 0.5
                if step > 0 and step in (half, three):
                    g["lr"] *= 0.1
            if not order:
                order = [np.arange(s, min(s + p.batch, len(frames))) for s in range(0, len(frames), p.batch)]
            idx = order.pop(0)
            surf, normals, near_scan = [], [], []
            with torch.no_grad():
                for i in idx:
                    x, n = self._sample(frames[i], p.n_surface, rng, self.valid[i])
                    xt = self._t(x)[None]
                    w, _ = self._inverse(xt, np.array([i]), frames)
                    xc, inv_t = self._canonicalise(xt, w, self._t(frames[i].transforms)[None])
                    nc = (inv_t[..., :3, :3] @ self._t(n)[None, ..., None])[..., 0]
                    nc = torch.nn.functional.normalize(nc, dim=-1)
                    xc, nc = xc[0].double().cpu().numpy(), nc[0].double().cpu().numpy()
                    # near-surface samples from the canonical points before the hands and feet
                    # are replaced, as train_scanimate.py:468-476
                    near_scan.append(xc[rng.choice(len(xc), min(p.n_scan_igr, len(xc)), replace=False)])
                    if p.replace_hands_feet:
                        xc, nc = self._replace_hands_feet(xc, nc, rng)
                    surf.append(xc)
                    normals.append(nc)
            surf, normals = np.stack(surf), np.stack(normals)
            b = len(idx)
            near_body = np.stack([self.rest_v[rng.choice(len(self.rest_v), min(p.n_body_igr, len(self.rest_v)),
                                                         replace=False)] for _ in idx])
            near = np.concatenate([np.stack(near_scan), near_body], 1)
            near = near + rng.normal(0.0, p.sigma_body, near.shape)
            uniform = self.box_lo_np + rng.random((b, p.n_bbox, 3)) * (self.box_hi_np - self.box_lo_np)
            bound = []
            for axis in range(3):  # the first n_bound box samples, moved onto each face of the box
                for end in (self.box_lo_np, self.box_hi_np):
                    q = uniform[:, :p.n_bound].copy()
                    q[..., axis] = end[axis]
                    bound.append(q)
            bound = np.concatenate(bound, 1)
            pose_f = pose_features(poses[idx])
            x_surf = self._t(surf).requires_grad_(True)
            x_igr = self._t(np.concatenate([near, uniform], 1)).requires_grad_(True)
            f_surf = self._field(x_surf, pose_f)
            f_igr = self._field(x_igr, pose_f)
            g_surf = torch.autograd.grad(f_surf.sum(), x_surf, create_graph=True)[0]
            g_igr = torch.autograd.grad(f_igr.sum(), x_igr, create_graph=True)[0]
            f_bound = self._field(self._t(bound), pose_f)
            loss = W_SDF * f_surf.abs().mean()
            loss = loss + W_NORMAL * (g_surf - self._t(normals)).norm(dim=-1).mean()
            loss = loss + W_EIKONAL * ((torch.cat([g_surf, g_igr], 1).norm(dim=-1) - 1.0) ** 2).mean()
            loss = loss + W_BBOX * torch.nn.functional.leaky_relu(-f_bound, 1e-6).mean()
            loss = loss + W_NONZERO * torch.exp(-100.0 * f_igr[:, near.shape[1]:].abs()).mean()
            if self.sdf.latent_size:
                loss = loss + W_LATENT_SDF * self.sdf.latent.norm()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            self.losses["sdf"].append(float(loss.detach()))

    def _field(self, x: "torch.Tensor", pose_f: "torch.Tensor") -> "torch.Tensor":
        """The SDF (B, N) at metric canonical points (B, N, 3) for pose features (B, 23, 4): the
        pose masked by the (fixed) forward weights at each point."""
        from avatarbench.methods.nn.scanimate_networks import masked_pose, normalise_to_box

        w = self._forward(x).detach()
        return self.sdf(normalise_to_box(x, self.box_lo, self.box_hi), masked_pose(pose_f, w, self.posemap))

    # ----- predict ------------------------------------------------------------------------

    def canonical_mesh(self, pose: np.ndarray) -> Mesh:
        """The SDF's surface for ``pose`` (already filtered) in canonical space (metres)."""
        import torch

        from avatarbench.methods.nn.extraction import extract_mesh
        from avatarbench.methods.nn.scanimate_networks import pose_features

        pose_f = pose_features(self._t(pose)[None])
        with torch.no_grad():
            return extract_mesh(lambda x: self._field(x[None], pose_f)[0], lo=self.box_lo_np, hi=self.box_hi_np,
                                spacing=self.params.spacing_m, coarse=self.params.coarse,
                                components=self.params.components, device=self.device, name="scanimate canonical")

    def _query_pose(self, query: AvatarQuery) -> np.ndarray:
        """The (24, 3) pose the SDF is conditioned on: the query's, filtered when
        ``test_pose_filter`` is on."""
        pose = np.asarray(query.pose, dtype=np.float64)
        return filter_pose(pose) if self.params.test_pose_filter else pose

    def extracted_mesh(self, query: AvatarQuery) -> Mesh:
        """The canonical surface as the grid extracts it for the query (metres)."""
        if self.sdf is None:
            raise RuntimeError("scanimate: predict before fit")
        return self.canonical_mesh(self._query_pose(query))

    def predict(self, query: AvatarQuery) -> Mesh:
        """The canonical SDF's surface for the query pose, posed by the forward weights."""
        import torch

        from avatarbench.datasets.lbs import skin

        if self.sdf is None:
            raise RuntimeError("scanimate: predict before fit")
        pose = self._query_pose(query)
        transforms = np.asarray(query.bone_transforms, dtype=np.float64)
        if self.params.test_pose_filter:
            with torch.no_grad():  # the filtered pose's bones, placed as the query's root
                posed = self.subject.body.pose(torch.as_tensor(self.subject.shape), torch.as_tensor(pose)[None],
                                               torch.as_tensor(np.asarray(query.transl, dtype=np.float64))[None])
            fk = posed.bone_transforms[0].double().cpu().numpy()
            transforms = transforms[0] @ np.linalg.inv(fk[0]) @ fk
        canonical = self.canonical_mesh(pose)
        v = self._t(canonical.vertices)[None]
        with torch.no_grad():
            w = self._forward(v)
            out = skin(v, w, self._t(transforms)[None])[0]
        return Mesh(out.double().cpu().numpy(), canonical.faces, name=self.spec.name)


def torch_inverse(t: "torch.Tensor") -> "torch.Tensor":
    """Inverse of (..., 4, 4) affine transforms (the blended bone transforms)."""
    import torch

    return torch.linalg.inv(t)
