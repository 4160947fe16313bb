"""LVD (Corona et al., ECCV 2022): learned vertex descent for registering a body to a scan.

* ``prepare``: for every training frame, the scan's distance grid (`datasets.scan`) and the
  ground-truth body vertices in the scan's normalised cube; an IF-Net-style encoder and a
  weight-normalised 3-layer MLP learn, at query points uniform in the cube and near the
  surface, the clipped displacement from the point to every body vertex (L1, Adam, constant
  then linearly decaying learning rate, as the supplementary).
* ``predict``: every vertex starts at one point (``init``: the cube's centre, a random point,
  or the default body at rest) and moves by its own predicted displacement until the mean
  update falls below ``tolerance_m`` (`nn.vertex_descent`). Then, by ``fit``, the body model's
  shape and pose are fitted to the converged vertices and refined on the scan by Chamfer
  (``body``), and free per-vertex displacements are added (``body+d``): LVD's Table 2
  stages, all returned for scoring. As in the paper (Sec. 5.3), the converged vertices only
  initialise the Chamfer stage; ``fit_target_weight`` > 0 adds, as an option, a pull towards
  them there (that weight x their mean squared distance). The per-vertex uncertainty of Eq. 3
  (spread of restarts from perturbed results) and the spread over random initialisations come
  with it.

The image variant, with the training loop and the descent shared from here, is
`avatarbench.methods.lvd_image`.
"""
from __future__ import annotations

import time
from typing import Any, Literal, get_args

import numpy as np

from avatarbench.datasets.scan import check_scan, subsample_points
from avatarbench.geometry import Mesh
from avatarbench.methods.base import Method, MethodSpec, Registration, TrainData
from avatarbench.methods.nn.progress import progress
from avatarbench.methods.params import inference, parameters, training
from avatarbench.methods.presets import load_presets
from avatarbench.methods.queries import ScanQuery

__all__ = ["LVD", "LVDParameters", "VertexDescentMethod", "VertexDescentParameters", "ScanExample",
           "training_points", "CITATION"]

CITATION = ("Corona, Pons-Moll, Alenyà, Moreno-Noguer. Learned Vertex Descent: A New Direction for 3D Human "
            "Model Fitting. ECCV 2022")
Init = Literal["origin", "random", "rest"]
Fit = Literal["none", "body", "body+d"]
INITS, FITS = get_args(Init), get_args(Fit)


@parameters
class VertexDescentParameters:
    """The keys LVD's voxel and image variants share (``methods/presets/lvd.yaml`` says what
    each is): the displacement field and its training loop (training keys), the descent, its
    restarts and the body fit (inference keys: changing them reuses the checkpoint)."""

    width: int = training()
    epochs: int = training()
    decay_epochs: int = training()
    batch: int = training()
    lr: float = training()
    points_per_scan: int = training()
    near_surface_share: float = training()
    near_surface_sigma: float = training()
    clip_share: float = training()
    init: Init = inference()
    tolerance_m: float = inference()
    max_iterations: int = inference()
    fit: Fit = inference()
    fit_vertices_steps: int = inference()
    uncertainty_samples: int = inference()
    uncertainty_sigma_m: float = inference()
    spread_inits: int = inference()


@parameters
class LVDParameters(VertexDescentParameters):
    """`VertexDescentParameters` plus the scan's distance grid and the IF-Net encoder
    (training keys) and the fit to the scan (inference keys). ``fit_target_weight``: weight of
    the mean squared distance to the converged vertices in the Chamfer stage; 0 (the default,
    as the paper): none, the converged vertices only initialise it."""

    grid_resolution: int = training()
    truncation: float = training()
    scan_half_size_m: float = training()
    encoder_channels: tuple[int, ...] = training()
    displacement: float = training()
    fit_scan_steps: int = inference()
    fit_scan_points: int = inference()
    displacement_steps: int = inference()
    fit_target_weight: float = inference(0.0)

    def __post_init__(self):
        if not self.fit_target_weight >= 0.0:  # also rejects NaN
            raise ValueError(f"fit_target_weight must be >= 0, got {self.fit_target_weight}")


class ScanExample:
    """One training scan as the network sees it: grid (R, R, R), normalised surface points
    (N, 3), normalised ground-truth body vertices (V, 3) and the clipping threshold."""

    def __init__(self, scan: np.ndarray, body_vertices: np.ndarray, p: LVDParameters):
        from avatarbench.datasets.scan import ScanBox, distance_grid

        box = ScanBox.of_points(scan, p.scan_half_size_m)
        self.grid = distance_grid(scan, box, p.grid_resolution, p.truncation)
        self.surface = box.normalise(scan).astype(np.float32)
        self.vertices = box.normalise(body_vertices).astype(np.float32)
        lo, hi = np.percentile(self.surface[:, 1], [1, 99])
        self.clip = float(p.clip_share * (hi - lo))  # 18% of the scan's vertical size


def training_points(surface: np.ndarray, n: int, near_share: float, sigma: float, rng: np.random.Generator
                    ) -> np.ndarray:
    """(n, 3) training query points in the normalised cube: ``near_share`` of them scan points
    displaced by N(0, sigma), the rest uniform in [-1, 1]^3."""
    n_near = int(round(near_share * n))
    near = surface[rng.integers(len(surface), size=n_near)] + rng.normal(0.0, sigma, (n_near, 3))
    return np.concatenate([near, rng.uniform(-1.0, 1.0, (n - n_near, 3))]).astype(np.float32)


class VertexDescentMethod(Method):
    """What LVD's voxel and image variants share: the training loop of the displacement field
    and the descent with its uncertainty and initialisation spread.

    A subclass builds ``self.encoder`` and ``self.field`` (`_build`), turns training frames
    into examples with ``vertices``, ``surface`` (normalised) and ``clip``, and gives
    `_train_field` the features of a batch of examples at query points."""

    Parameters = VertexDescentParameters
    params: VertexDescentParameters

    def __init__(self, seed: int = 0, device: str = "cpu", **params: Any):
        import torch

        super().__init__(seed=seed, device=device, **params)
        self.torch_device = torch.device(device)
        self.encoder = self.field = None
        self.faces: np.ndarray | None = None
        self.losses: list[float] = []

    def _train_field(self, examples: list, features) -> None:
        """Adam with a constant then linearly decaying learning rate, L1 on clipped
        displacement targets at ``points_per_scan`` points per example; ``features(chosen,
        points)`` gives the (B, M, F) features of a batch of examples at points (B, M, 3)."""
        import torch

        from avatarbench.methods.nn.schedule import constant_then_linear_decay
        from avatarbench.methods.nn.vertex_descent import displacement_targets

        rng = np.random.default_rng(self.seed)
        params = list(self.encoder.parameters()) + list(self.field.parameters())
        opt = torch.optim.Adam(params, lr=self.params.lr, betas=(0.9, 0.999))
        const, decay = self.params.epochs, self.params.decay_epochs
        sched = constant_then_linear_decay(opt, const, decay)
        batch, dev = self.params.batch, self.torch_device
        self.losses = []
        for _ in progress(range(const + decay), f"{self.spec.name}: epochs"):
            order = rng.permutation(len(examples))
            for s in range(0, len(order), batch):
                chosen = [examples[i] for i in order[s:s + batch]]
                pts = torch.as_tensor(np.stack([
                    training_points(e.surface, self.params.points_per_scan, self.params.near_surface_share,
                                    self.params.near_surface_sigma, rng) for e in chosen]), device=dev)
                verts = torch.as_tensor(np.stack([e.vertices for e in chosen]), device=dev)
                target = torch.cat([displacement_targets(pts[i:i + 1], verts[i:i + 1], float(np.float32(e.clip)))
                                    for i, e in enumerate(chosen)])
                pred = self.field(features(chosen, pts), pts)
                loss = (pred - target).abs().mean()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                self.losses.append(float(loss.detach()))
            sched.step()
        self.encoder.eval()
        self.field.eval()

    def prepared_state(self) -> dict:
        return {"encoder": self.encoder.state_dict(), "field": self.field.state_dict(), "faces": self.faces,
                "n_vertices": self.field.n_vertices, "losses": self.losses}

    def load_prepared_state(self, state: dict) -> None:
        self.faces = np.asarray(state["faces"])
        self.losses = list(state.get("losses", []))
        self._build(int(state.get("n_vertices", self.faces.max() + 1)))  # older checkpoints: from the faces
        self.encoder.load_state_dict(state["encoder"])
        self.field.load_state_dict(state["field"])
        self.encoder.eval()
        self.field.eval()

    @property
    def registration_stages(self) -> tuple[str, ...]:
        return ("forward", "body", "body+d")[:FITS.index(self.params.fit) + 1]

    def fit(self, subject) -> None:
        """Registration learns everything in `prepare`; nothing is fitted per subject."""

    def _start(self, body, n: int, rng: np.random.Generator, half_size: float) -> np.ndarray:
        """(V, 3) normalised start of the descent: every vertex at one point, or the rest body."""
        if self.params.init == "origin":
            return np.zeros((n, 3))
        if self.params.init == "random":
            return np.repeat(rng.uniform(-0.5, 0.5, (1, 3)), n, axis=0)
        if body is None:
            raise ValueError(f"{self.spec.name}: init 'rest' needs the query's body model")
        rest = body.rest_vertices(body.default_shape())[0].detach().cpu().numpy()
        return (rest - rest.mean(0)) / half_size

    def _descend(self, step, body, rng: np.random.Generator, half_size: float, started: float):
        """Vertex descent from the configured start, then the restarts of Eq. 3 around the
        result and from random per-vertex positions. Returns (vertices (V, 3) normalised,
        trace in normalised units, uncertainty (V,) and mean init spread, in metres)."""
        import torch

        from avatarbench.methods.nn.vertex_descent import vertex_descent

        n = self.field.n_vertices
        tol = self.params.tolerance_m / half_size
        with torch.no_grad():
            start = torch.as_tensor(self._start(body, n, rng, half_size)[None], dtype=torch.float32,
                                    device=self.torch_device)
            v, trace = vertex_descent(step, start, tolerance=tol, max_iterations=self.params.max_iterations,
                                      started=started)
            sigma = self.params.uncertainty_sigma_m / half_size
            noise = torch.randn(self.params.uncertainty_samples, n, 3, generator=_gen(self.seed)) * sigma
            uncertainty = self._spread(step, v[0] + noise.to(self.torch_device), tol)
            # independent uniform positions per vertex in the inner cube, a harder start than one point
            inits = torch.rand(self.params.spread_inits, n, 3, generator=_gen(self.seed + 1)) * 1.6 - 0.8
            init_spread = self._spread(step, inits.to(self.torch_device), tol)
        return (v[0].double().cpu().numpy(), trace, uncertainty * half_size, float(init_spread.mean()) * half_size)

    def _spread(self, step, starts, tol: float) -> np.ndarray:
        """(V,) root-mean-square distance of converged vertices from their mean over the
        descents from ``starts`` (K, V, 3), normalised units (LVD Eq. 3)."""
        from avatarbench.methods.nn.vertex_descent import vertex_descent

        if len(starts) < 2:
            return np.zeros(starts.shape[1])
        out, _ = vertex_descent(step, starts, tolerance=tol, max_iterations=self.params.max_iterations)
        dev = out - out.mean(0, keepdim=True)
        return dev.square().sum(-1).mean(0).sqrt().double().cpu().numpy()


class LVD(VertexDescentMethod):
    """LVD, voxel variant (see the module docstring); parameters: the keys of
    ``methods/presets/lvd.yaml``."""

    spec = MethodSpec(
        name="lvd", title="LVD (voxel)", task="registration", inputs=("scan",), citation=CITATION,
        description="Scan registration by learned vertex descent: an IF-Net voxel encoder predicts every body "
                    "vertex's displacement from any point.",
        presets=load_presets("lvd", "lvd"),
    )
    Parameters = LVDParameters
    params: LVDParameters

    def _build(self, n_vertices: int) -> None:
        from avatarbench.methods.nn.vertex_descent import DisplacementField
        from avatarbench.methods.nn.voxel_encoder import IFNetEncoder

        self.encoder = IFNetEncoder(self.params.encoder_channels, displacement=self.params.displacement
                                    ).to(self.torch_device)
        self.field = DisplacementField(self.encoder.feature_size, n_vertices, self.params.width).to(self.torch_device)

    def prepare(self, train: TrainData) -> None:
        import torch

        torch.manual_seed(self.seed)
        frames = [f for s in train.subjects for f in s.frames]
        if not frames:
            raise ValueError("lvd: no training frames")
        if any(f.scan_points is None for f in frames):
            raise ValueError("lvd trains on scans: frames without scan_points were given")
        self.faces = np.asarray(train.subjects[0].faces)
        examples = [ScanExample(f.scan_points, f.body.vertices, self.params)
                    for f in progress(frames, "lvd: distance grids")]
        self._build(examples[0].vertices.shape[0])
        dev = self.torch_device

        def features(chosen, pts):
            grids = torch.as_tensor(np.stack([e.grid for e in chosen])[:, None], device=dev)
            return self.encoder.features(self.encoder(grids), pts)

        self._train_field(examples, features)

    def predict(self, query: ScanQuery) -> Registration:
        import torch

        from avatarbench.datasets.scan import ScanBox, distance_grid

        if self.encoder is None:
            raise RuntimeError("lvd: predict before prepare")
        scan = check_scan(query.scan_points)
        rng = np.random.default_rng(self.seed)
        started = time.perf_counter()
        box = ScanBox.of_points(scan, self.params.scan_half_size_m)
        with torch.no_grad():
            grid = torch.as_tensor(distance_grid(scan, box, self.params.grid_resolution, self.params.truncation),
                                   device=self.torch_device)
            volumes = self.encoder(grid[None, None])

        def step(v):  # (B, V, 3) -> (B, V, 3): each vertex's displacement at its own position
            vols = [x.expand(len(v), *x.shape[1:]) for x in volumes]
            return self.field.diagonal(self.encoder.features(vols, v), v)

        v, trace, uncertainty, init_spread = self._descend(step, query.body, rng, self.params.scan_half_size_m, started)
        trace.vertices = [box.denormalise(x) for x in trace.vertices]
        forward = box.denormalise(v)
        stages = {"forward": Mesh(forward, self.faces, name="lvd forward")}
        if self.params.fit != "none":
            stages.update(self._fit_body(query.body, forward, scan, rng))
        return Registration(stages, trace=trace, uncertainty=uncertainty, init_spread_m=init_spread)

    def _fit_body(self, body, vertices: np.ndarray, scan: np.ndarray, rng: np.random.Generator) -> dict[str, Mesh]:
        from avatarbench.methods.body_fitting import fit_displacements, fit_to_scan, fit_to_vertices

        if body is None:
            raise ValueError("lvd: a body fit needs the query's body model")
        sub = subsample_points(scan, self.params.fit_scan_points, rng)
        fit = fit_to_vertices(body, vertices, steps=self.params.fit_vertices_steps, device=self.device)
        pull = self.params.fit_target_weight
        fit = fit_to_scan(body, sub, init=fit, target=vertices if pull > 0 else None, target_weight=pull,
                          steps=self.params.fit_scan_steps, device=self.device)
        out = {"body": Mesh(fit.vertices, body.faces, name="lvd body fit")}
        if self.params.fit == "body+d":
            d = fit_displacements(fit, body.faces, sub, steps=self.params.displacement_steps, device=self.device)
            out["body+d"] = Mesh(d.vertices, body.faces, name="lvd body+D fit")
        return out


def _gen(seed: int):
    import torch

    return torch.Generator().manual_seed(seed)
