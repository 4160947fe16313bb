"""`leap`: LEAP (Mihajlovic, Zhang, Black, Tang, CVPR 2021), articulated occupancy of people,
with MetaAvatar's one-hot cloth type (supplementary Sec. 3.2).

A posed query point is carried to the canonical space by an inverse skinning network
(weights over the 24 parts, then inverse LBS with the frame's bone transforms); a forward
skinning network gives the canonical point's weights, and their l1 difference (the cycle
distance) flags points that no canonical point explains. The occupancy decoder reads the
canonical point under a local feature: the global feature (a PointNet shape code of the
canonical body, a structure code propagated down the kinematic tree, the cloth one-hot)
mapped to one feature per bone and blended by the point's inverse weights, with the cycle
distance beside it. Networks: `avatarbench.methods.nn.leap_networks`.

Input: posed clothed meshes (occupancy labels by `avatarbench.metrics.volume.inside`), the
registered body (its posed and rest vertices feed the encoders; its nearest vertex's
skinning weights supervise the skinning networks) and the bone transforms. Protocol mapping:
the paper trains LEAP once on all training and fine-tuning data; here `prepare` trains the
skinning networks and then the occupancy network on the training subjects, and `fit`
continues training the occupancy network on the subject's given frames only (the skinning
networks frozen, as the official occupancy training keeps them).

Space: the root translation is taken out of every posed quantity (points, posed body, bone
transforms) before the networks see it, as the official data have none (AMASS frames are
posed without translation); predictions are put back at the query's translation.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from avatarbench.geometry import Mesh
from avatarbench.methods.base import Method, MethodSpec, SubjectData, TrainData
from avatarbench.methods.nn.progress import progress
from avatarbench.methods.params import ExtractionParameters, PriorParameters, inference, parameters, training
from avatarbench.methods.presets import load_presets
from avatarbench.methods.queries import AvatarQuery

if TYPE_CHECKING:
    import torch

__all__ = ["LEAP", "LEAPParameters", "CITATION", "cloth_one_hot", "rel_joints"]

CITATION = ("Mihajlovic, Zhang, Black, Tang. LEAP: Learning Articulated Occupancy of People. CVPR 2021 "
            "(with MetaAvatar's cloth-type extension, Wang et al., NeurIPS 2021, supplementary Sec. 3.2)")


@parameters
class LEAPParameters(ExtractionParameters, PriorParameters):
    """LEAP's networks, sampling and schedules (presets/leap.yaml says what each key is)."""

    # skinning networks (official configurations/{fwd,inv}_lbs.yml)
    lbs_hidden: int = training(200)
    lbs_pn_dim: int = training(100)
    lbs_trans_dim: int = training(80)
    lbs_steps: int = training(schedule=True)
    lbs_batch: int = training(30)
    lbs_lr: float = training(1e-4)
    # occupancy network (configurations/leap_model.yml)
    shape_dim: int = training(100)
    shape_hidden: int = training(128)
    structure_dim: int = training(6)
    feature_len: int = training(120)
    onet_hidden: int = training(256)
    occ_steps: int = training(schedule=True)
    occ_batch: int = training(30)
    occ_lr: float = training(1e-4)
    # training points per frame and step (half uniform in the padded box, half near the surface)
    n_posed: int = training(2048)
    n_canonical: int = training(2048)
    uniform_share: float = training(0.5)
    points_padding: float = training(0.1)
    surface_sigma: float = training(0.01)
    pool_factor: int = training(2)  # points sampled and labelled once per frame: pool_factor x a step's
    encoder_points: int | None = training(None)  # body vertices the PointNets read (None: all)
    max_frames: int | None = training(None)  # training frames prepare samples (None: all)
    bn_recalibration: int = training(0)  # batches re-estimating batch-norm statistics after training
    # per-subject fine-tuning of the occupancy network
    fit_steps: int = inference(schedule=True)
    fit_batch: int = inference(30)
    fit_lr: float = inference(1e-4)
    # the extraction box (the grid is the suite's: `ExtractionParameters`)
    box_padding_m: float = inference(0.08)
    threshold: float = inference(0.5)

    def __post_init__(self):
        super().__post_init__()
        for key in ("lbs_steps", "occ_steps", "fit_steps", "bn_recalibration"):
            if getattr(self, key) < 0:
                raise ValueError(f"{key} must be >= 0, got {getattr(self, key)}")
        for key in ("lbs_batch", "occ_batch", "fit_batch", "pool_factor", "n_posed", "n_canonical"):
            if getattr(self, key) < 1:
                raise ValueError(f"{key} must be >= 1, got {getattr(self, key)}")
        if not 0.0 <= self.uniform_share <= 1.0:
            raise ValueError(f"uniform_share must be in [0, 1], got {self.uniform_share}")
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"threshold must be in (0, 1), got {self.threshold}")


def cloth_one_hot(cloth_type: str) -> np.ndarray:
    """The one-hot (len(CLOTH_TYPES),) float32 of a cloth type of the dataset's catalogue
    (`avatarbench.datasets.cloth.CLOTH_TYPES`, 7 types; the paper's CAPE has 9)."""
    from avatarbench.datasets.cloth import CLOTH_TYPES

    names = list(CLOTH_TYPES)
    if cloth_type not in names:
        raise ValueError(f"unknown cloth type {cloth_type!r}; LEAP's one-hot knows {', '.join(names)}")
    out = np.zeros(len(names), dtype=np.float32)
    out[names.index(cloth_type)] = 1.0
    return out


def rel_joints(rest_joints: np.ndarray, parents) -> np.ndarray:
    """Rest joints (J, 3) as offsets from their parents (the root's own position), the
    structure code's bone offsets (official leap_body_model.py:286-287)."""
    out = np.array(rest_joints, dtype=np.float64, copy=True)
    out[1:] -= rest_joints[list(parents[1:])]
    return out


def _without_translation(transforms: np.ndarray, transl: np.ndarray) -> np.ndarray:
    out = np.array(transforms, dtype=np.float64, copy=True)
    out[:, :3, 3] -= transl
    return out


def _box_samples(mesh: Mesh, n: int, uniform_share: float, padding: float, sigma: float,
                 rng: np.random.Generator) -> np.ndarray:
    """The official sampling (training_code/datasets/amass.py:94-120): a share uniform in the
    cube of side (1 + padding) x the mesh's largest extent about its box centre, the rest on
    the surface plus N(0, sigma^2) noise per coordinate."""
    from avatarbench.geometry import sample_surface

    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    n_uniform = int(n * uniform_share)
    uniform = (rng.random((n_uniform, 3)) - 0.5) * (1 + padding) * (hi - lo).max() + 0.5 * (lo + hi)
    surface = sample_surface(mesh, n - n_uniform, seed=rng)[0] + rng.normal(scale=sigma, size=(n - n_uniform, 3))
    return np.concatenate([uniform, surface]).astype(np.float32)


@dataclass(frozen=True, eq=False)
class _BodyData:
    """What LEAP knows of a subject: rest body vertices (for the weights of canonical points),
    the encoder's subset of them, rest offsets of the joints, the cloth one-hot, the body's
    faces and (with ``skinning_body_prior``) the rest body's weights prior."""

    rest_vertices: np.ndarray
    encoder_vertices: np.ndarray
    rel_joints: np.ndarray
    cloth: np.ndarray
    weights: np.ndarray
    tree: Any
    faces: np.ndarray | None = None
    rest_prior: Any = None


@dataclass(eq=False)
class _FrameData:
    """A frame's precomputed training data (translation-free, float32): the posed and
    canonical point pools around the clothed mesh with occupancy labels and nearest-body-vertex
    weights; the pools around the posed and the rest body (the official skinning networks'
    training points) with their weights; the encoder's posed body vertices, bone transforms and
    local rotations. After the skinning networks are trained, `_canonicalise` adds the posed
    pool's inverse weights, canonical points and cycle distances."""

    body: _BodyData
    posed_points: np.ndarray
    posed_occupancy: np.ndarray
    posed_weights: np.ndarray
    canonical_points: np.ndarray
    canonical_occupancy: np.ndarray
    canonical_weights: np.ndarray
    posed_body: np.ndarray
    transforms: np.ndarray
    rotations: np.ndarray
    body_points: np.ndarray
    body_weights: np.ndarray
    rest_points: np.ndarray
    rest_weights: np.ndarray
    inverse_weights: np.ndarray | None = None
    unskinned: np.ndarray | None = None
    cycle: np.ndarray | None = None
    # with skinning_body_prior: the body prior's weights at the posed, body, canonical and rest pools
    posed_pool_prior: np.ndarray | None = None
    body_pool_prior: np.ndarray | None = None
    canonical_pool_prior: np.ndarray | None = None
    rest_pool_prior: np.ndarray | None = None


class LEAP(Method):
    spec = MethodSpec(
        name="leap", fits_on="registered", title="LEAP", version="1", citation=CITATION,
        description="Articulated occupancy: learned inverse / forward skinning to a canonical space where an "
                    "occupancy network conditioned on shape, kinematic-tree structure and cloth type decides "
                    "inside / outside.",
        presets=load_presets("leap", "leap"),
    )
    Parameters = LEAPParameters
    params: LEAPParameters

    def __init__(self, seed: int = 0, device: str = "cpu", **params: Any):
        super().__init__(seed, device, **params)
        self._inverse = self._forward = self._occupancy = None
        self._prepared_occupancy: dict | None = None
        self._encoder_index: np.ndarray | None = None
        self._subject: SubjectData | None = None
        self._body: _BodyData | None = None

    # ----- networks ---------------------------------------------------------------------------

    def _build(self) -> None:
        import torch

        from avatarbench.datasets.cloth import CLOTH_TYPES
        from avatarbench.datasets.skeleton import N_PARTS, SMPL_PARENTS
        from avatarbench.methods.nn.leap_networks import ForwardLBS, InverseLBS, LEAPOccupancy

        p = self.params
        torch.manual_seed(self.seed)
        prior = p.skinning_body_prior  # the networks start as the prior they correct
        self._inverse = InverseLBS(N_PARTS, p.lbs_hidden, p.lbs_pn_dim, p.lbs_trans_dim,
                                   zero_last=prior).to(self.device)
        self._forward = ForwardLBS(N_PARTS, p.lbs_hidden, p.lbs_pn_dim, zero_last=prior).to(self.device)
        self._occupancy = LEAPOccupancy(SMPL_PARENTS, len(CLOTH_TYPES), shape_dim=p.shape_dim,
                                        shape_hidden=p.shape_hidden, structure_dim=p.structure_dim,
                                        feature_len=p.feature_len, hidden=p.onet_hidden).to(self.device)

    def _require_prepared(self, what: str) -> None:
        if self._occupancy is None:
            raise RuntimeError(f"leap.{what}: the networks are not trained; run prepare (or load_prepared_state) "
                               "first")

    def _tensor(self, array: np.ndarray) -> "torch.Tensor":
        import torch

        return torch.as_tensor(np.array(array), dtype=torch.float32, device=self.device)

    # ----- data -------------------------------------------------------------------------------

    def _subject_body(self, subject: SubjectData) -> _BodyData:
        import torch
        from avatarbench.geometry import kd_tree

        from avatarbench.datasets.skeleton import SMPL_PARENTS

        w = np.asarray(subject.skinning_weights)
        if w.ndim != 2 or w.shape[1] != len(SMPL_PARENTS):
            raise ValueError(f"subject {subject.subject_id}: skinning_weights must be (V, {len(SMPL_PARENTS)}), "
                             f"got {w.shape}")
        with torch.no_grad():
            rest_v, rest_j = subject.body.rest_state(torch.as_tensor(subject.shape))
        rest_v = rest_v[0].double().cpu().numpy()
        rest_j = rest_j[0].double().cpu().numpy()
        if len(rest_v) != len(w):
            raise ValueError(f"subject {subject.subject_id}: {len(w)} skinning weights for a body of {len(rest_v)} "
                             "vertices")
        if self._encoder_index is not None and len(self._encoder_index) and self._encoder_index.max() >= len(w):
            raise ValueError(f"subject {subject.subject_id}: a body of {len(w)} vertices, but the networks were "
                             f"prepared on a topology of at least {self._encoder_index.max() + 1}")
        from avatarbench.methods.nn.skinning import BodyWeightsPrior

        faces = np.asarray(subject.faces)
        rest_prior = BodyWeightsPrior(rest_v, faces, w) if self.params.skinning_body_prior else None
        return _BodyData(rest_v, rest_v[self._encoder_index].astype(np.float32),
                         rel_joints(rest_j, SMPL_PARENTS).astype(np.float32), cloth_one_hot(subject.cloth_type),
                         w.astype(np.float32), kd_tree(rest_v), faces, rest_prior)

    def _choose_encoder_vertices(self, n_vertices: int) -> None:
        n = self.params.encoder_points
        rng = np.random.default_rng([self.seed, 1])
        self._encoder_index = (np.arange(n_vertices) if n is None or n >= n_vertices
                               else np.sort(rng.choice(n_vertices, n, replace=False)))

    def _frame_data(self, body: _BodyData, frame, rng: np.random.Generator) -> _FrameData:
        """Sample and label a frame's point pools (the expensive part, done once per frame)."""
        import torch
        from avatarbench.geometry import kd_tree

        from avatarbench.datasets.lbs import axis_angle_to_matrix
        from avatarbench.metrics.volume import inside

        p = self.params
        transl = np.asarray(frame.transl, dtype=np.float64)
        posed = Mesh(frame.clothed.vertices - transl, frame.clothed.faces)
        posed_body = frame.body.vertices - transl
        pp = _box_samples(posed, p.pool_factor * p.n_posed, p.uniform_share, p.points_padding, p.surface_sigma, rng)
        cp = _box_samples(frame.canonical, p.pool_factor * p.n_canonical, p.uniform_share, p.points_padding,
                          p.surface_sigma, rng)
        posed_tree = kd_tree(posed_body)
        posed_w = body.weights[posed_tree.query(pp)[1]]
        canonical_w = body.weights[body.tree.query(cp)[1]]
        bp = _box_samples(Mesh(posed_body, frame.body.faces), p.pool_factor * p.n_posed, p.uniform_share,
                          p.points_padding, p.surface_sigma, rng)
        rp = _box_samples(Mesh(body.rest_vertices, frame.body.faces), p.pool_factor * p.n_canonical,
                          p.uniform_share, p.points_padding, p.surface_sigma, rng)
        with torch.no_grad():
            rotations = axis_angle_to_matrix(torch.as_tensor(frame.pose, dtype=torch.float64)).numpy()
        priors = {}
        if body.rest_prior is not None:  # the prior's weights at every pool point, computed once like the labels
            from avatarbench.methods.nn.skinning import BodyWeightsPrior

            posed_prior = BodyWeightsPrior(posed_body, frame.body.faces, body.weights)
            priors = {"posed_pool_prior": posed_prior(pp), "body_pool_prior": posed_prior(bp),
                      "canonical_pool_prior": body.rest_prior(cp), "rest_pool_prior": body.rest_prior(rp)}
            priors = {k: v.astype(np.float32) for k, v in priors.items()}
        return _FrameData(body, pp, inside(posed, pp).astype(np.float32), posed_w, cp,
                          inside(frame.canonical, cp).astype(np.float32), canonical_w,
                          posed_body[self._encoder_index].astype(np.float32),
                          _without_translation(frame.bone_transforms, transl).astype(np.float32),
                          rotations.astype(np.float32), bp, body.weights[posed_tree.query(bp)[1]], rp,
                          body.weights[body.tree.query(rp)[1]], **priors)

    def _subject_frames(self, subject: SubjectData, frames, rng: np.random.Generator) -> list[_FrameData]:
        if not frames:
            raise ValueError(f"subject {subject.subject_id}: no frames to train on")
        body = self._subject_body(subject)
        return [self._frame_data(body, f, rng) for f in progress(frames, f"leap: sampling {subject.subject_id}")]

    def _stack(self, frames: list[_FrameData], rng: np.random.Generator, n_posed: int, n_canonical: int,
               skinning: bool = False) -> dict:
        """A training batch: for each frame, ``n_posed`` / ``n_canonical`` points of its pools
        (with ``skinning``, half of them from the body pools instead)."""
        out: dict[str, list] = {k: [] for k in ("pp", "po", "pw", "cp", "co", "cw", "inv", "unsk", "cyc", "can_body",
                                                "posed_body", "transforms", "rotations", "rel", "cloth", "bp", "bw",
                                                "rp", "rw", "bprior", "rprior")}
        for fd in frames:
            i = rng.choice(len(fd.posed_points), n_posed, replace=False)
            j = rng.choice(len(fd.canonical_points), n_canonical, replace=False)
            out["pp"].append(fd.posed_points[i])
            out["po"].append(fd.posed_occupancy[i])
            out["pw"].append(fd.posed_weights[i])
            out["cp"].append(fd.canonical_points[j])
            out["co"].append(fd.canonical_occupancy[j])
            out["cw"].append(fd.canonical_weights[j])
            if skinning:  # half of the skinning networks' points around the body, half around the clothing
                ic, jc = i[: n_posed // 2], j[: n_canonical // 2]
                k = rng.choice(len(fd.body_points), n_posed - len(ic), replace=False)
                r = rng.choice(len(fd.rest_points), n_canonical - len(jc), replace=False)
                out["bp"].append(np.concatenate([fd.posed_points[ic], fd.body_points[k]]))
                out["bw"].append(np.concatenate([fd.posed_weights[ic], fd.body_weights[k]]))
                out["rp"].append(np.concatenate([fd.canonical_points[jc], fd.rest_points[r]]))
                out["rw"].append(np.concatenate([fd.canonical_weights[jc], fd.rest_weights[r]]))
                if fd.posed_pool_prior is not None:
                    out["bprior"].append(np.concatenate([fd.posed_pool_prior[ic], fd.body_pool_prior[k]]))
                    out["rprior"].append(np.concatenate([fd.canonical_pool_prior[jc], fd.rest_pool_prior[r]]))
            if fd.inverse_weights is not None:
                out["inv"].append(fd.inverse_weights[i])
                out["unsk"].append(fd.unskinned[i])
                out["cyc"].append(fd.cycle[i])
            out["can_body"].append(fd.body.encoder_vertices)
            out["posed_body"].append(fd.posed_body)
            out["transforms"].append(fd.transforms)
            out["rotations"].append(fd.rotations)
            out["rel"].append(fd.body.rel_joints)
            out["cloth"].append(fd.body.cloth)
        return {k: self._tensor(np.stack(v)) for k, v in out.items() if v}

    # ----- training ---------------------------------------------------------------------------

    def _train_skinning(self, frames: list[_FrameData], rng: np.random.Generator) -> None:
        """Both skinning networks, l1 to the nearest body vertex's weights (official
        leap_trainer.py:80-115): the inverse one on posed points, the forward one on canonical
        points, each half around the body (the official training points) and half around the
        clothing (where the occupancy network's points lie)."""
        import torch

        from avatarbench.methods.canonical_sdf import epoch_batches
        from avatarbench.methods.nn.leap_networks import weights_l1

        p = self.params
        nets = [self._inverse, self._forward]
        opt = torch.optim.Adam([q for n in nets for q in n.parameters()], lr=p.lbs_lr)
        for n in nets:
            n.train()
        batches = epoch_batches(len(frames), min(p.lbs_batch, len(frames)), rng)
        for _ in progress(range(p.lbs_steps), "leap: skinning networks"):
            b = self._stack([frames[i] for i in next(batches)], rng, p.n_posed, p.n_canonical, skinning=True)
            w_inv = self._inverse.weights(b["bp"], self._inverse.condition(b["can_body"], b["posed_body"],
                                                                          b["transforms"]), b.get("bprior"))
            w_fwd = self._forward(b["rp"], b["can_body"], b.get("rprior"))
            loss = weights_l1(w_inv, b["bw"]) + weights_l1(w_fwd, b["rw"])
            opt.zero_grad()
            loss.backward()
            opt.step()

        def forward_pass(b):
            self._inverse.weights(b["bp"], self._inverse.condition(b["can_body"], b["posed_body"], b["transforms"]),
                                  b.get("bprior"))
            self._forward(b["rp"], b["can_body"], b.get("rprior"))

        self._recalibrate(nets, frames, rng, forward_pass, skinning=True)

    def _canonicalise(self, frames: list[_FrameData]) -> None:
        """The frozen skinning networks' view of each frame's posed pool: inverse weights,
        canonical points and cycle distances (computed once: the occupancy training does not
        change them)."""
        import torch

        with torch.no_grad():
            for fd in frames:
                pts = self._tensor(fd.posed_points)[None]
                can_body = self._tensor(fd.body.encoder_vertices)[None]
                t = self._tensor(fd.transforms)[None]
                prior = None if fd.posed_pool_prior is None else self._tensor(fd.posed_pool_prior)[None]
                w, c = self._inverse(pts, can_body, self._tensor(fd.posed_body)[None], t, prior)
                w_fwd = self._forward(c, can_body, None if prior is None else fd.body.rest_prior.of_tensor(c))
                fd.inverse_weights = w[0].cpu().numpy()
                fd.unskinned = c[0].cpu().numpy()
                fd.cycle = (w - w_fwd).abs().sum(-1, keepdim=True)[0].cpu().numpy()

    def _train_occupancy(self, frames: list[_FrameData], steps: int, batch: int, lr: float,
                         rng: np.random.Generator, desc: str) -> None:
        """The occupancy network on posed points (carried to the canonical space by the frozen
        inverse network, with their cycle distances) and canonical points (their nearest
        rest-body vertex's weights, cycle distance 0), as the official
        leap_trainer.py:159-202."""
        import torch

        from avatarbench.methods.canonical_sdf import epoch_batches
        from avatarbench.methods.nn.leap_networks import occupancy_loss

        p = self.params
        opt = torch.optim.Adam(self._occupancy.parameters(), lr=lr)
        self._occupancy.train()
        batches = epoch_batches(len(frames), min(batch, len(frames)), rng)
        for _ in progress(range(steps), desc):
            b = self._stack([frames[i] for i in next(batches)], rng, p.n_posed, p.n_canonical)
            loss = occupancy_loss(self._occupancy_logits(b), torch.cat([b["po"], b["co"]], dim=1))
            opt.zero_grad()
            loss.backward()
            opt.step()
        if steps:
            self._recalibrate([self._occupancy], frames, rng, lambda b: self._occupancy_logits(b))
        self._occupancy.eval()

    def _occupancy_logits(self, b: dict) -> "torch.Tensor":
        import torch

        points = torch.cat([b["unsk"], b["cp"]], dim=1)
        weights = torch.cat([b["inv"], b["cw"]], dim=1)
        cycle = torch.cat([b["cyc"], torch.zeros_like(b["cp"][..., :1])], dim=1)
        features = self._occupancy.bone_features(b["can_body"], b["rotations"], b["rel"], b["cloth"])
        return self._occupancy.decode(features, points, weights, cycle)

    def _recalibrate(self, nets: list, frames: list[_FrameData], rng: np.random.Generator, forward_pass,
                     skinning: bool = False) -> None:
        """Re-estimate the batch-norm statistics of the trained ``nets`` (their equal-weight
        average over ``bn_recalibration`` training batches, the weights fixed): with few
        steps at a high rate the running averages lag the weights, and predict, in eval mode,
        would normalise with statistics of earlier networks. Leaves the nets in eval mode."""
        import torch

        from avatarbench.methods.canonical_sdf import epoch_batches

        p = self.params
        layers = [m for n in nets for m in n.modules() if isinstance(m, torch.nn.BatchNorm1d)]
        if p.bn_recalibration and layers:
            saved = [m.momentum for m in layers]
            for m in layers:
                m.reset_running_stats()
                m.momentum = None  # a cumulative average
            for n in nets:
                n.train()
            batches = epoch_batches(len(frames), min(p.occ_batch, len(frames)), rng)
            with torch.no_grad():
                for _ in range(p.bn_recalibration):
                    forward_pass(self._stack([frames[i] for i in next(batches)], rng, p.n_posed, p.n_canonical,
                                             skinning=skinning))
            for m, momentum in zip(layers, saved):
                m.momentum = momentum
        for n in nets:
            n.eval()

    def prepare(self, train: TrainData) -> None:
        """The skinning networks, then the occupancy network, on the training subjects' frames
        (up to ``max_frames`` of them, drawn with the seed)."""
        if not train.subjects:
            raise ValueError("leap.prepare: no training subjects")
        p = self.params
        rng = np.random.default_rng([self.seed, 0])
        pairs = [(s, f) for s in train.subjects for f in s.frames]
        if not pairs:
            raise ValueError("leap.prepare: the training subjects have no frames")
        if p.max_frames is not None and len(pairs) > p.max_frames:
            pairs = [pairs[i] for i in np.sort(rng.choice(len(pairs), p.max_frames, replace=False))]
        self._choose_encoder_vertices(len(train.subjects[0].skinning_weights))
        self._build()
        frames: list[_FrameData] = []
        for s in train.subjects:
            chosen = [f for subject, f in pairs if subject is s]
            if chosen:
                frames += self._subject_frames(s, chosen, rng)
        self._train_skinning(frames, rng)
        self._canonicalise(frames)
        self._train_occupancy(frames, p.occ_steps, p.occ_batch, p.occ_lr, rng, "leap: occupancy network")
        self._prepared_occupancy = self._occupancy_state()

    def _occupancy_state(self) -> dict:
        return {k: v.detach().clone() for k, v in self._occupancy.state_dict().items()}

    def prepared_state(self) -> dict:
        import torch

        self._require_prepared("prepared_state")
        return {"inverse": self._inverse.state_dict(), "forward": self._forward.state_dict(),
                "occupancy": self._prepared_occupancy,
                "encoder_index": torch.from_numpy(np.asarray(self._encoder_index))}

    def load_prepared_state(self, state: dict) -> None:
        import torch

        missing = {"inverse", "forward", "occupancy", "encoder_index"} - set(state)
        if missing:
            raise ValueError(f"leap: the prepared state lacks {sorted(missing)}")
        self._build()
        self._inverse.load_state_dict(state["inverse"])
        self._forward.load_state_dict(state["forward"])
        self._occupancy.load_state_dict(state["occupancy"])
        self._encoder_index = torch.as_tensor(state["encoder_index"]).cpu().numpy()
        self._prepared_occupancy = self._occupancy_state()
        for net in (self._inverse, self._forward, self._occupancy):
            net.eval()

    def fit(self, subject: SubjectData) -> None:
        """Continue training the occupancy network (from the prepared state) on the subject's
        frames with its cloth one-hot; the skinning networks stay frozen."""
        self._require_prepared("fit")
        if not subject.frames:
            raise ValueError(f"leap.fit: subject {subject.subject_id} has no frames")
        p = self.params
        self._occupancy.load_state_dict(self._prepared_occupancy)  # each subject starts from prepare's networks
        rng = np.random.default_rng([self.seed, 2])
        frames = self._subject_frames(subject, subject.frames, rng)
        self._canonicalise(frames)
        import torch

        torch.manual_seed(self.seed)
        self._train_occupancy(frames, p.fit_steps, p.fit_batch, p.fit_lr, rng, f"leap: fit {subject.subject_id}")
        self._subject, self._body = subject, frames[0].body

    # ----- inference --------------------------------------------------------------------------

    def _conditioning(self, body: _BodyData, query: AvatarQuery, body_vertices: np.ndarray) -> dict:
        """What every point of a query shares: translation-free bone transforms, the skinning
        networks' body codes and the occupancy network's per-bone features."""
        import torch

        from avatarbench.datasets.lbs import axis_angle_to_matrix

        transl = np.asarray(query.transl, dtype=np.float64)
        t = self._tensor(_without_translation(query.bone_transforms, transl))[None]
        can_body = self._tensor(body.encoder_vertices)[None]
        posed_body = self._tensor((np.asarray(body_vertices) - transl)[self._encoder_index])[None]
        rotations = axis_angle_to_matrix(torch.as_tensor(query.pose, dtype=torch.float64)).float().to(self.device)
        for net in (self._inverse, self._forward, self._occupancy):
            net.eval()  # batch norm with its running statistics
        from avatarbench.methods.nn.skinning import BodyWeightsPrior

        # the body prior in the query's pose, on the translation-free body the networks see
        posed_prior = (BodyWeightsPrior(np.asarray(body_vertices) - transl, body.faces, body.weights)
                       if body.rest_prior is not None else None)
        with torch.no_grad():
            return {"shift": self._tensor(transl), "transforms": t, "posed_prior": posed_prior,
                    "rest_prior": body.rest_prior,
                    "inverse": self._inverse.condition(can_body, posed_body, t),
                    "forward": self._forward.condition(can_body),
                    "features": self._occupancy.bone_features(can_body, rotations[None],
                                                              self._tensor(body.rel_joints)[None],
                                                              self._tensor(body.cloth)[None])}

    def _skin_points(self, cond: dict, points: "torch.Tensor"):
        from avatarbench.methods.nn.skinning import unskin

        x = (points.to(self.device, cond["shift"].dtype) - cond["shift"])[None]
        prior_on = cond["posed_prior"] is not None
        w = self._inverse.weights(x, cond["inverse"], cond["posed_prior"].of_tensor(x) if prior_on else None)
        c = unskin(x, w, cond["transforms"])
        return w, c, self._forward.weights(c, cond["forward"], cond["rest_prior"].of_tensor(c) if prior_on else None)

    def skinning(self, subject: SubjectData, query: AvatarQuery, points: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The learned skinning networks on posed world ``points`` (N, 3) of ``subject`` in the
        query's pose: inverse weights (N, J), the canonical (rest-frame) points they unskin to
        (N, 3), and the forward weights of those (N, J)."""
        import torch

        self._require_prepared("skinning")
        cond = self._conditioning(self._subject_body(subject), query, subject.posed_body(query).vertices)
        with torch.no_grad():
            w, c, w_fwd = self._skin_points(cond, self._tensor(points))
        return w[0].cpu().numpy(), c[0].cpu().numpy(), w_fwd[0].cpu().numpy()

    def occupancy_function(self, query: AvatarQuery):
        """The fitted subject's posed-space occupancy in the query's pose: a torch function of
        world points (N, 3) -> occupancy in [0, 1] (N,)."""
        import torch

        if self._subject is None:
            raise RuntimeError("leap: call fit first")
        cond = self._conditioning(self._body, query, self._subject.posed_body(query).vertices)

        def occupancy(points: "torch.Tensor") -> "torch.Tensor":
            w, c, w_fwd = self._skin_points(cond, points)
            cycle = (w - w_fwd).abs().sum(-1, keepdim=True)
            return torch.sigmoid(self._occupancy.decode(cond["features"], c, w, cycle))[0]

        return occupancy

    def predict(self, query: AvatarQuery) -> Mesh:
        """The level-``threshold`` surface of the posed occupancy on a grid around the query's
        posed body (padded by ``box_padding_m``), coarse to fine."""
        from avatarbench.methods.nn.extraction import extract_mesh

        p = self.params
        occupancy = self.occupancy_function(query)
        body = self._subject.posed_body(query).vertices
        return extract_mesh(lambda x: p.threshold - occupancy(x), lo=body.min(0) - p.box_padding_m,
                            hi=body.max(0) + p.box_padding_m, spacing=p.spacing_m, coarse=p.coarse,
                            components=p.components, device=self.device, name=self.spec.name)
