"""LVD (Corona et al., ECCV 2022): learned vertex descent for registering a body to a scan.

* ``prepare``: for every training frame, the scan's distance grid (`datasets.scan`) and the
  ground-truth body vertices in the scan's normalised cube; an IF-Net-style encoder and a
  weight-normalised 3-layer MLP learn, at query points uniform in the cube and near the
  surface, the clipped displacement from the point to every body vertex (L1, Adam, constant
  then linearly decaying learning rate, as the supplementary). Augmentation (training keys,
  off by default): ``augment_variants`` pose / shape variants of every training frame
  (`datasets.augmentation`, the supplementary's Sec. 2), scanned again, and yaws in steps of
  ``augment_yaw_step_deg`` (the official loader's 60 degrees); each epoch every training scan
  is seen in one drawn variant and yaw, its ground-truth vertices turned with it.
* ``predict``: every vertex starts at one point (``init``: the cube's centre, a random point,
  or the default body at rest) and moves by its own predicted displacement until the mean
  update falls below ``tolerance_m`` (`nn.vertex_descent`). Then, by ``fit``, the body model's
  shape and pose are fitted to the converged vertices and refined on the scan by Chamfer
  (``body``), and free per-vertex displacements are added (``body+d``): LVD's Table 2
  stages, all returned for scoring; with ``official_fit_steps`` > 0 also ``official``, the body
  fitted to the converged vertices as the official test script does (Adam on L1 with a scale, a
  Gaussian-mixture pose prior fitted to the training poses in ``prepare``, a shape term:
  `body_fitting.fit_to_vertices_official`). As in the paper (Sec. 5.3), the converged vertices only
  initialise the Chamfer stage; ``fit_target_weight`` > 0 adds, as an option, a pull towards
  them there (that weight x their mean squared distance). The per-vertex uncertainty of Eq. 3
  (spread of restarts from perturbed results) and the spread over random initialisations come
  with it.

The image variant, with the training loop and the descent shared from here, is
`avatarbench.methods.lvd_image`.
"""
from __future__ import annotations

import time
from typing import Any, Callable, Literal, get_args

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
NearPoints = Literal["scan", "body"]
VoxelInput = Literal["truncated-distance", "squared-distance"]
Network = Literal["ifnet", "official"]
INITS, FITS = get_args(Init), get_args(Fit)


@parameters
class VertexDescentParameters:
    """The keys LVD's voxel and image variants share (``methods/presets/lvd.yaml`` says what
    each is): the displacement field and its training loop (training keys), the descent, its
    restarts and the body fit (inference keys: changing them reuses the checkpoint)."""

    width: int = training()
    epochs: int = training(schedule=True)
    decay_epochs: int = training(schedule=True)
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
    # training-data augmentation (`datasets.augmentation`); the defaults mean none
    augment_variants: int = training(0)
    augment_pose_noise_rad: float = training(0.0)
    # where the near training points lie and how far the uniform ones spread (`training_points`),
    # and Adam's beta1: the defaults are the paper's text, "body", 0.8 and 0.5 the official code's
    near_points_around: NearPoints = training("scan")
    uniform_extent: float = training(1.0)
    adam_beta1: float = training(0.9)
    # targets clamped at this value in normalised units instead of ``clip_share`` of the height
    # (the official image network's absolute clamp); 0: ``clip_share``
    clip_absolute: float = training(0.0)
    # the official code's body fit as a stage of its own ("official", beside "body"): Adam steps,
    # learning rate and shape weight (`body_fitting.fit_to_vertices_official`); 0 steps: no such
    # stage. Its pose prior is a mixture of this many Gaussians fitted to the training poses in
    # `prepare`
    official_fit_steps: int = inference(0)
    official_fit_lr: float = inference(0.1)
    official_shape_weight: float = inference(0.01)
    pose_prior_components: int = training(8)

    def __post_init__(self):
        from avatarbench.datasets.augmentation import check_augmentation

        check_augmentation(self.augment_variants, self.augment_pose_noise_rad)
        self._check_training_points()

    def _check_training_points(self) -> None:
        # beyond 1 the uniform points leave the input (the official image loader's +-130 units
        # around an image of +-102.4): they read zero features there
        if not 0.0 < self.uniform_extent <= 2.0:
            raise ValueError(f"uniform_extent must be in (0, 2] (normalised units), got {self.uniform_extent}")
        if not 0.0 <= self.adam_beta1 < 1.0:
            raise ValueError(f"adam_beta1 must be in [0, 1), got {self.adam_beta1}")
        if not self.clip_absolute >= 0.0 or not self.official_shape_weight >= 0.0:  # also rejects NaN
            raise ValueError(f"clip_absolute and official_shape_weight must be >= 0, got {self.clip_absolute}, "
                             f"{self.official_shape_weight}")

    def clip_threshold(self, heights: np.ndarray) -> float:
        """The clamp of a training example's targets: ``clip_absolute`` when set, else
        ``clip_share`` of the 1-99 percentile extent of ``heights`` (its surface's vertical
        coordinates, normalised units)."""
        if self.clip_absolute > 0:
            return float(self.clip_absolute)
        lo, hi = np.percentile(heights, [1, 99])
        return float(self.clip_share * (hi - lo))


@parameters
class LVDParameters(VertexDescentParameters):
    """`VertexDescentParameters` plus the scan's distance grid and the IF-Net encoder
    (training keys) and the fit to the scan (inference keys). ``fit_target_weight``: weight of
    the mean squared distance to the converged vertices in the Chamfer stage; 0 (the default,
    as the paper): none, the converged vertices only initialise it. ``augment_yaw_step_deg``:
    each epoch every training scan is turned, with its ground-truth vertices, by a random
    multiple of this step about the vertical axis (the official loader's 60); 0 (the
    default): never."""

    grid_resolution: int = training()
    truncation: float = training()
    scan_half_size_m: float = training()
    encoder_channels: tuple[int, ...] = training()
    displacement: float = training()
    fit_scan_steps: int = inference()
    fit_scan_points: int = inference()
    displacement_steps: int = inference()
    fit_target_weight: float = inference(0.0)
    augment_yaw_step_deg: float = training(0.0)
    # the voxel input and the network: the paper's text (IF-Net over a truncated distance grid of
    # a fixed cube) or the official code's (`scan_box`, `scan_grid`, `LVD._build`)
    voxel_input: VoxelInput = training("truncated-distance")
    scan_height: float = training(1.5)
    grid_extent: float = training(0.8)
    network: Network = training("ifnet")

    def __post_init__(self):
        from avatarbench.datasets.augmentation import check_augmentation

        check_augmentation(self.augment_variants, self.augment_pose_noise_rad, self.augment_yaw_step_deg)
        self._check_training_points()
        if not self.scan_height > 0 or not 0.0 < self.grid_extent <= 1.0:
            raise ValueError(f"scan_height must be > 0 and grid_extent in (0, 1], got {self.scan_height}, "
                             f"{self.grid_extent}")
        if not self.fit_target_weight >= 0.0:  # also rejects NaN
            raise ValueError(f"fit_target_weight must be >= 0, got {self.fit_target_weight}")


def scan_box(scan: np.ndarray, p: LVDParameters):
    """The cube a scan is normalised to: ``truncated-distance`` (the paper's text, Sec. 4 of the
    supplementary: IF-Net's input) a fixed cube of half size ``scan_half_size_m`` on the scan,
    so body size stays in the input; ``squared-distance`` (the official code) the scan scaled
    to a height of ``scan_height`` (the paper's "normalised between -0.75 and 0.75")."""
    from avatarbench.datasets.scan import ScanBox

    if p.voxel_input == "squared-distance":
        return ScanBox.of_height(scan, p.scan_height)
    return ScanBox.of_points(scan, p.scan_half_size_m)


def scan_grid(scan: np.ndarray, box, p: LVDParameters, device: str = "cpu") -> np.ndarray:
    """(C, R, R, R) float32 network input of a scan in its box: the truncated distance
    (C = 1, voxel centres over [-1, 1]) or the official 7 squared-distance channels over
    [-grid_extent, grid_extent] (`datasets.scan`), computed on ``device`` when it is a GPU."""
    from avatarbench.datasets.scan import distance_grid, squared_distance_channels

    if p.voxel_input == "squared-distance":
        return squared_distance_channels(scan, box, p.grid_resolution, p.grid_extent,
                                         device=None if device == "cpu" else device)
    return distance_grid(scan, box, p.grid_resolution, p.truncation)[None]


def grid_channels(p: LVDParameters) -> int:
    """The channels of `scan_grid`'s output."""
    return 7 if p.voxel_input == "squared-distance" else 1


class ScanExample:
    """One training scan as the network sees it: grid (C, R, R, R), normalised surface points
    (N, 3), normalised ground-truth body vertices (V, 3) and the clipping threshold.

    ``yaw_deg`` (augmentation): the scan and its body vertices are first turned together by
    that angle about the vertical axis through the scan box's centre; the box is then placed
    on the turned scan. ``grid``: None computes the distance grid now; a function
    ``grid(scan_m, box)`` defers it to each read of ``grid`` (a cache, `_ScanDraws`)."""

    def __init__(self, scan: np.ndarray, body_vertices: np.ndarray, p: LVDParameters, *, yaw_deg: float = 0.0,
                 grid: Callable[[np.ndarray, Any], np.ndarray] | None = None, device: str = "cpu"):
        box = scan_box(scan, p)
        if yaw_deg % 360.0:
            from avatarbench.datasets.augmentation import rotate_yaw

            scan = rotate_yaw(scan, yaw_deg, box.centre)
            body_vertices = rotate_yaw(body_vertices, yaw_deg, box.centre)
            box = scan_box(scan, p)
        if grid is None:
            self._grid = scan_grid(scan, box, p, device)
        else:
            self._grid = lambda: grid(scan, box)
        self.surface = box.normalise(scan).astype(np.float32)
        self.vertices = box.normalise(body_vertices).astype(np.float32)
        self.clip = p.clip_threshold(self.surface[:, 1])  # `paper`: 18% of the scan's vertical size

    @property
    def grid(self) -> np.ndarray:
        """(C, R, R, R) float32 input grid of the (turned) scan (`scan_grid`)."""
        return self._grid() if callable(self._grid) else self._grid


# Upper bound of the memory `_ScanDraws` spends on cached distance grids (4 GiB): past it,
# grids are computed again whenever drawn (48^3: ~0.09 s each, 128^3: ~1.7 s).
GRID_CACHE_BYTES = 4 * 2**30


class _ScanDraws:
    """The augmented training scans of `LVD.prepare`: per source scan, its variants (0 the
    original) as (scan points, body vertices) in metres, and the yaws (multiples of
    ``augment_yaw_step_deg``). `draw` gives an epoch's examples: every source in one variant
    and one yaw, drawn uniformly. Distance grids are computed when first read and cached per
    (source, variant, yaw) while the cache stays within `GRID_CACHE_BYTES`; with more possible
    keys than that holds (the cache's upper bound: sources x min(keys per source, epochs) x
    grid bytes), the grids past the cap are computed on the fly each time (deterministic
    either way)."""

    def __init__(self, sources: list[list[tuple[np.ndarray, np.ndarray]]], p: LVDParameters, device: str = "cpu"):
        self.sources, self.p, self.device = sources, p, device
        step = p.augment_yaw_step_deg
        self.yaws = (0.0,) if step == 0 else tuple(k * step for k in range(int(round(360.0 / step))))
        keys_per_source = len(sources[0]) * len(self.yaws)
        grid_bytes = 4 * grid_channels(p) * p.grid_resolution ** 3
        self.upper_bound_bytes = len(sources) * min(keys_per_source, p.epochs + p.decay_epochs) * grid_bytes
        self.cache: dict[tuple[int, int, int], np.ndarray] = {}
        self.cached_bytes = 0

    def _grid(self, key: tuple[int, int, int], scan: np.ndarray, box) -> np.ndarray:
        grid = self.cache.get(key)
        if grid is None:
            grid = scan_grid(scan, box, self.p, self.device)
            if self.cached_bytes + grid.nbytes <= GRID_CACHE_BYTES:
                self.cache[key] = grid
                self.cached_bytes += grid.nbytes
        return grid

    def example(self, source: int, variant: int, yaw_index: int) -> ScanExample:
        """Variant ``variant`` of source scan ``source`` turned by ``yaws[yaw_index]``."""
        scan, vertices = self.sources[source][variant]
        key = (source, variant, yaw_index)
        return ScanExample(scan, vertices, self.p, yaw_deg=self.yaws[yaw_index],
                           grid=lambda s, b: self._grid(key, s, b))

    def draw(self, rng: np.random.Generator) -> list[ScanExample]:
        """One epoch's examples: each source scan in a variant and a yaw drawn from ``rng``."""
        n = len(self.sources)
        variants = rng.integers(len(self.sources[0]), size=n)
        yaws = rng.integers(len(self.yaws), size=n)
        return [self.example(i, int(variants[i]), int(yaws[i])) for i in range(n)]


def training_points(centres: np.ndarray, n: int, near_share: float, sigma: float, rng: np.random.Generator, *,
                    extent: float = 1.0, distinct: bool = False) -> np.ndarray:
    """(n, 3) training query points in the normalised cube: ``near_share`` of them ``centres``
    (scan points, or the ground-truth body vertices as the official loader) displaced by
    N(0, sigma), the rest uniform in [-extent, extent]^3. ``distinct``: the centres drawn
    without replacement (the official loader's shuffled vertex indices), cycling through
    fresh permutations when more are needed than there are centres; else with replacement."""
    n_near = int(round(near_share * n))
    if distinct:
        picks = [rng.permutation(len(centres)) for _ in range(-(-n_near // len(centres)))]
        idx = np.concatenate(picks)[:n_near] if picks else np.zeros(0, dtype=int)
    else:
        idx = rng.integers(len(centres), size=n_near)
    near = centres[idx] + rng.normal(0.0, sigma, (n_near, 3))
    return np.concatenate([near, rng.uniform(-extent, extent, (n - n_near, 3))]).astype(np.float32)


class VertexDescentMethod(Method):
    """What LVD's voxel and image variants share: the training loop of the displacement field
    and the descent with its uncertainty and initialisation spread.

    A subclass builds ``self.encoder`` and ``self.field`` (`_build`), turns training frames
    into examples with ``vertices``, ``surface`` (normalised) and ``clip``, and gives
    `_train_field` the features of a batch of examples at query points."""

    Parameters = VertexDescentParameters
    params: VertexDescentParameters
    pose_prior = None  # `pose_prior.PoseMixture` of the training poses, from `prepare`
    # the official fit's scale parameter starts here (`test_LVD_3Dscans.py:158`: 1)
    official_scale_init = 1.0

    def __init__(self, seed: int = 0, device: str = "cpu", **params: Any):
        import torch

        super().__init__(seed=seed, device=device, **params)
        self.torch_device = torch.device(device)
        self.encoder = self.field = None
        self.faces: np.ndarray | None = None
        self.losses: list[float] = []

    def _train_field(self, examples: list | Callable[[np.random.Generator], list], features) -> None:
        """Adam with a constant then linearly decaying learning rate, L1 on clipped
        displacement targets at ``points_per_scan`` points per example; ``features(chosen,
        points)`` gives the (B, M, F) features of a batch of examples at points (B, M, 3).

        ``examples``: the examples of every epoch, or (augmentation) a function giving an
        epoch's examples (one drawn variant of each source), called at the start of every
        epoch with a generator of its own (`datasets.augmentation.augmentation_rng`, stream
        ``"epochs"``), so the draws of the training points keep their sequence."""
        import torch

        from avatarbench.methods.nn.schedule import constant_then_linear_decay
        from avatarbench.methods.nn.vertex_descent import displacement_targets

        draw = examples if callable(examples) else None
        if draw is not None:
            from avatarbench.datasets.augmentation import augmentation_rng

            draw_rng = augmentation_rng(self.seed, "epochs")
        rng = np.random.default_rng(self.seed)
        params = list(self.encoder.parameters()) + list(self.field.parameters())
        opt = torch.optim.Adam(params, lr=self.params.lr, betas=(self.params.adam_beta1, 0.999))
        const, decay = self.params.epochs, self.params.decay_epochs
        sched = constant_then_linear_decay(opt, const, decay)
        batch, dev, p = self.params.batch, self.torch_device, self.params
        around_body = p.near_points_around == "body"
        self.losses = []
        for _ in progress(range(const + decay), f"{self.spec.name}: epochs"):
            if draw is not None:
                examples = draw(draw_rng)
            order = rng.permutation(len(examples))
            for s in range(0, len(order), batch):
                chosen = [examples[i] for i in order[s:s + batch]]
                pts = torch.as_tensor(np.stack([
                    training_points(e.vertices if around_body else e.surface, p.points_per_scan,
                                    p.near_surface_share, p.near_surface_sigma, rng, extent=p.uniform_extent,
                                    distinct=around_body) for e in chosen]), device=dev)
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
        import torch

        state = {"encoder": self.encoder.state_dict(), "field": self.field.state_dict(),
                 "faces": torch.from_numpy(np.asarray(self.faces)),
                 "n_vertices": self.field.n_vertices, "losses": self.losses}
        if self.pose_prior is not None:
            state["pose_prior"] = self.pose_prior.to_state()
        return state

    def load_prepared_state(self, state: dict) -> None:
        import torch

        from avatarbench.methods.pose_prior import PoseMixture

        self.faces = torch.as_tensor(state["faces"]).cpu().numpy()
        self.losses = list(state.get("losses", []))
        self._build(int(state.get("n_vertices", self.faces.max() + 1)))  # older checkpoints: from the faces
        self.encoder.load_state_dict(state["encoder"])
        self.field.load_state_dict(state["field"])
        self.encoder.eval()
        self.field.eval()
        self.pose_prior = PoseMixture.from_state(state["pose_prior"]) if "pose_prior" in state else None

    def _fit_pose_prior(self, frames: list) -> None:
        """The official fit's pose prior: a Gaussian mixture of ``pose_prior_components``
        fitted by EM to the training frames' poses (`pose_prior.fit_pose_mixture`)."""
        from avatarbench.methods.pose_prior import fit_pose_mixture

        # fewer training frames than components (a tiny test set): one component per frame at most
        self.pose_prior = fit_pose_mixture(np.stack([f.pose for f in frames]),
                                           min(self.params.pose_prior_components, len(frames)), seed=self.seed)

    def _official_fit(self, body, vertices: np.ndarray, unit_m: float | None = None) -> Mesh:
        """The official code's fit of the body to the converged vertices (world, metres; Adam,
        L1 in units of ``unit_m`` metres, scale, pose prior, shape term; no scan term:
        `body_fitting.fit_to_vertices_official`)."""
        from avatarbench.methods.body_fitting import BODY_FIT_DEVICE, fit_to_vertices_official

        name = self.spec.name
        if body is None:
            raise ValueError(f"{name}: a body fit needs the query's body model")
        if self.pose_prior is None:
            raise ValueError(f"{name}: the official fit needs the pose prior that prepare fits; this checkpoint was "
                             "written without one (run the suite again with --overwrite to retrain it)")
        p = self.params
        fit = fit_to_vertices_official(body, vertices, pose_prior=self.pose_prior, steps=p.official_fit_steps,
                                       lr=p.official_fit_lr, shape_weight=p.official_shape_weight, unit_m=unit_m,
                                       scale_init=self.official_scale_init, device=BODY_FIT_DEVICE)
        return Mesh(fit.vertices, body.faces, name=f"{name} official fit")

    @property
    def registration_stages(self) -> tuple[str, ...]:
        stages = ("forward", "body", "body+d")[:FITS.index(self.params.fit) + 1]
        return stages + (("official",) if self.params.official_fit_steps > 0 else ())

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
        name="lvd", fits_on="scan", title="LVD (voxel)", task="registration", inputs=("scan",), citation=CITATION,
        description="Scan registration by learned vertex descent: an IF-Net voxel encoder predicts every body "
                    "vertex's displacement from any point.",
        presets=load_presets("lvd", "lvd"),
    )
    Parameters = LVDParameters
    params: LVDParameters

    def _build(self, n_vertices: int) -> None:
        """``network: ifnet``: IF-Net's blocks and the 3-layer MLP (the paper's text);
        ``official``: the official code's 7 weight-normalised blocks and 6-layer head."""
        from avatarbench.methods.nn.vertex_descent import DisplacementField
        from avatarbench.methods.nn.voxel_encoder import IFNetEncoder, LVDVoxelEncoder

        p = self.params
        extent = p.grid_extent if p.voxel_input == "squared-distance" else 1.0
        if p.network == "official":
            self.encoder = LVDVoxelEncoder(p.encoder_channels, grid_channels(p), extent=extent)
            hidden = DisplacementField.official_widths(p.width)
        else:
            self.encoder = IFNetEncoder(p.encoder_channels, grid_channels(p), displacement=p.displacement, extent=extent)
            hidden = None
        self.encoder.to(self.torch_device)
        self.field = DisplacementField(self.encoder.feature_size, n_vertices, p.width, hidden=hidden).to(self.torch_device)

    def prepare(self, train: TrainData) -> None:
        import torch

        torch.manual_seed(self.seed)
        frames = [f for s in train.subjects for f in s.frames]
        if not frames:
            raise ValueError("lvd: no training frames")
        if any(f.scan_points is None for f in frames):
            raise ValueError("lvd trains on scans: frames without scan_points were given")
        self.faces = np.asarray(train.subjects[0].faces)
        p = self.params
        if p.augment_variants == 0 and p.augment_yaw_step_deg == 0:
            examples = [ScanExample(f.scan_points, f.body.vertices, p, device=self.device)
                        for f in progress(frames, "lvd: distance grids")]
            n_vertices = examples[0].vertices.shape[0]
        else:
            examples = self._augmented_scans(train, frames).draw
            n_vertices = len(frames[0].body.vertices)
        self._build(n_vertices)
        dev = self.torch_device

        def features(chosen, pts):
            grids = torch.as_tensor(np.stack([e.grid for e in chosen]), device=dev)
            return self.encoder.features(self.encoder(grids), pts)

        self._train_field(examples, features)
        self._fit_pose_prior(frames)

    def _augmented_scans(self, train: TrainData, frames: list) -> _ScanDraws:
        """Every training scan with ``augment_variants`` pose / shape variants
        (`datasets.augmentation.training_variants`), each scanned again as the harness scans
        a training frame (`observations.observe`, its own seed from the variant's action)."""
        from avatarbench.datasets.augmentation import training_variants
        from avatarbench.methods.observations import observe

        p = self.params
        sources = [[(f.scan_points, f.body.vertices)] for f in frames]
        variants = training_variants(train.subjects, p.augment_variants, p.augment_pose_noise_rad, self.seed)
        for i, _, variant in progress(variants, "lvd: pose / shape variants", total=len(frames) * p.augment_variants):
            scanned = observe(variant, self.spec, self.seed, test=False)
            # float32 halves the memory of the variants' scans (20,000 points each)
            sources[i].append((scanned.scan_points.astype(np.float32), variant.body.vertices.astype(np.float32)))
        return _ScanDraws(sources, p, self.device)

    def predict(self, query: ScanQuery) -> Registration:
        import torch

        if self.encoder is None:
            raise RuntimeError("lvd: predict before prepare")
        scan = check_scan(query.scan_points)
        rng = np.random.default_rng(self.seed)
        started = time.perf_counter()
        box = scan_box(scan, self.params)
        with torch.no_grad():
            grid = torch.as_tensor(scan_grid(scan, box, self.params, self.device), device=self.torch_device)
            volumes = self.encoder(grid[None])

        def step(v):  # (B, V, 3) -> (B, V, 3): each vertex's displacement at its own position
            vols = [x.expand(len(v), *x.shape[1:]) for x in volumes]
            return self.field.diagonal(self.encoder.features(vols, v), v)

        v, trace, uncertainty, init_spread = self._descend(step, query.body, rng, box.half_size, started)
        trace.vertices = [box.denormalise(x) for x in trace.vertices]
        forward = box.denormalise(v)
        stages = {"forward": Mesh(forward, self.faces, name="lvd forward")}
        if self.params.fit != "none":
            stages.update(self._fit_body(query.body, forward, scan, rng))
        if self.params.official_fit_steps > 0:
            stages["official"] = self._official_fit(query.body, forward)
        return Registration(stages, trace=trace, uncertainty=uncertainty, init_spread_m=init_spread)

    def _fit_body(self, body, vertices: np.ndarray, scan: np.ndarray, rng: np.random.Generator) -> dict[str, Mesh]:
        from avatarbench.methods.body_fitting import BODY_FIT_DEVICE, fit_displacements, fit_to_scan, fit_to_vertices

        if body is None:
            raise ValueError("lvd: a body fit needs the query's body model")
        sub = subsample_points(scan, self.params.fit_scan_points, rng)
        fit = fit_to_vertices(body, vertices, steps=self.params.fit_vertices_steps, device=BODY_FIT_DEVICE)
        pull = self.params.fit_target_weight
        fit = fit_to_scan(body, sub, init=fit, target=vertices if pull > 0 else None, target_weight=pull,
                          steps=self.params.fit_scan_steps, device=BODY_FIT_DEVICE)
        out = {"body": Mesh(fit.vertices, body.faces, name="lvd body fit")}
        if self.params.fit == "body+d":
            d = fit_displacements(fit, body.faces, sub, steps=self.params.displacement_steps,
                                  device=BODY_FIT_DEVICE)
            out["body+d"] = Mesh(d.vertices, body.faces, name="lvd body+D fit")
        return out


def _gen(seed: int):
    import torch

    return torch.Generator().manual_seed(seed)
