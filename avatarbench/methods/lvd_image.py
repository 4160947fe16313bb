"""LVD's image variant (Corona et al., ECCV 2022, Sec. 3.3): the body from a single image.

* ``prepare``: every training frame is seen from several yaws (`datasets.views`: normal map
  and silhouette); a stacked hourglass with group norm (`nn.hourglass`) encodes the image,
  a query point reads every stack's features at its projection (pixel-aligned), and the
  weight-normalised 3-layer MLP, given those features and the point's coordinates (its depth
  included), predicts the clipped displacement to every body vertex. Points and vertices live
  in the view's normalised camera frame, so the network never needs the camera's yaw. Training
  is `lvd.VertexDescentMethod`'s loop, shared with the voxel variant. Augmentation:
  ``augment_variants`` pose / shape variants of every training frame (`datasets.augmentation`),
  rendered from the same number of yaws; each epoch every training frame contributes the views
  of one drawn variant. The yaw augmentation of the voxel variant is here the several views
  of every frame (training views are drawn from all sides).
* ``predict``: the descent from one point (the image centre at the crop's depth), as the voxel
  variant, then optionally (``fit: body``) the body model fitted to the converged vertices, and
  with ``official_fit_steps`` > 0 the official test script's fit as the ``official`` stage
  (`body_fitting.fit_to_vertices_official` in the official render units). The per-vertex
  uncertainty of Eq. 3 and the spread over random initialisations come with it.

``network: official`` swaps the encoder for the official code's (`nn.hourglass.PIFuHourglass`);
its other facts are preset values (``methods/presets/lvd.yaml``, the ``official`` preset),
translated from the official render units by `OFFICIAL_HALF_IMAGE_UNITS`.
"""
from __future__ import annotations

import time
from typing import Literal

import numpy as np

from avatarbench.geometry import Mesh
from avatarbench.methods.base import MethodSpec, Registration, TrainData
from avatarbench.methods.lvd import CITATION, VertexDescentMethod, VertexDescentParameters
from avatarbench.methods.nn.progress import progress
from avatarbench.methods.params import inference, parameters, training
from avatarbench.methods.presets import load_presets
from avatarbench.methods.queries import ImageQuery

__all__ = ["LVDImage", "LVDImageParameters", "ViewExample", "image_tensor", "check_view", "OFFICIAL_HALF_IMAGE_UNITS"]

# Half the image's width in the official code's render units: it projects a point p to pixel
# p / 0.2 + 512 of 1024 (`networks/LVD_images.py:30`), so the image spans +-102.4 units. Our
# view's normalised frame spans +-1 across the image, so one official unit is 1 / 102.4 of it.
OFFICIAL_HALF_IMAGE_UNITS = 102.4
Network = Literal["hourglass", "official"]


@parameters
class LVDImageParameters(VertexDescentParameters):
    """`VertexDescentParameters` plus the input size and the stacked hourglass (training
    keys); the fits are the body model's to the converged vertices (``fit: body``) and the
    official script's (``official_fit_steps``); there is no scan to refine on. Of the augmentation
    keys only ``augment_variants`` and ``augment_pose_noise_rad`` exist here: the yaw
    augmentation is the several training views of every frame (and of every variant)."""

    image_size: int = training()
    channels: int = training()
    n_stacks: int = training()
    depth: int = training()
    fit: Literal["none", "body"] = inference()
    # the encoder: `nn.hourglass.StackedHourglass` (residual blocks, max pooling, nearest
    # upsampling) or the official code's `PIFuHourglass`; the point's coordinates enter the MLP
    # times ``point_scale`` (the official 102.4 / 50: it reads its points / 50)
    network: Network = training("hourglass")
    point_scale: float = training(1.0)

    def __post_init__(self):
        super().__post_init__()  # the augmentation keys
        levels = 2 ** (self.depth + 1)
        if self.image_size % levels:
            raise ValueError(f"image_size {self.image_size} must be divisible by 2^(depth + 1) = {levels}")
        if self.network == "official" and self.channels % 16:
            raise ValueError(f"network 'official' needs channels divisible by 16, got {self.channels}")
        if not self.point_scale > 0:
            raise ValueError(f"point_scale must be positive, got {self.point_scale}")


def check_view(view) -> None:
    """A clear error for a query without a usable image."""
    if view is None:
        raise ValueError("query has no view: image-based methods need a rendered view")
    image = np.asarray(view.image)
    if image.ndim != 3 or image.shape[2] != 4:
        raise ValueError(f"view image must be (H, W, 4) (normal, silhouette), got shape {image.shape}")
    if not np.isfinite(image).all():
        raise ValueError("view image contains NaN or inf")
    if not image[..., 3].any():
        raise ValueError("view image is empty (no silhouette pixels)")


def image_tensor(view, size: int) -> np.ndarray:
    """(4, size, size) float32: the view's channels, area-averaged to the method's input size."""
    import torch

    x = torch.as_tensor(np.ascontiguousarray(view.image.transpose(2, 0, 1)))[None]
    if x.shape[-1] != size:
        x = torch.nn.functional.interpolate(x, size=(size, size), mode="area" if x.shape[-1] > size else "bilinear")
    return x[0].numpy().astype(np.float32)


class ViewExample:
    """One training view: the image (4, S, S), the clothed surface and the ground-truth body
    vertices in the view's normalised camera frame, the clipping threshold and the projection."""

    def __init__(self, frame, view, p: LVDImageParameters):
        self.image = image_tensor(view, p.image_size)
        self.surface = view.to_view(frame.clothed.vertices).astype(np.float32)
        self.vertices = view.to_view(frame.body.vertices).astype(np.float32)
        self.clip = p.clip_threshold(self.surface[:, 1])  # `paper`: 18% of the body's vertical size
        self.projection = view.projection()


class LVDImage(VertexDescentMethod):
    """LVD, image variant (see the module docstring); parameters: the ``lvd-image`` keys of
    ``methods/presets/lvd.yaml``."""

    spec = MethodSpec(
        name="lvd-image", fits_on="image", title="LVD (image)", task="image", inputs=("image",), citation=CITATION,
        description="Body shape from one image by learned vertex descent on pixel-aligned stacked-hourglass "
                    "features.",
        presets=load_presets("lvd", "lvd-image"),
    )
    Parameters = LVDImageParameters
    params: LVDImageParameters
    # the official image fit's scale starts at 90 (`test_LVD_images.py:141`): metres to render units
    official_scale_init = 90.0

    def _build(self, n_vertices: int) -> None:
        from avatarbench.methods.nn.hourglass import PIFuHourglass, StackedHourglass
        from avatarbench.methods.nn.vertex_descent import DisplacementField

        p = self.params
        encoder = PIFuHourglass if p.network == "official" else StackedHourglass
        self.encoder = encoder(4, p.channels, p.n_stacks, p.depth).to(self.torch_device)
        self.field = DisplacementField(self.encoder.feature_size, n_vertices, p.width, point_scale=p.point_scale
                                       ).to(self.torch_device)

    def _start(self, body, n: int, rng: np.random.Generator, half_size: float) -> np.ndarray:
        start = super()._start(body, n, rng, half_size)
        # the rest body stands y-up facing +Z; the camera frame is y-down looking at its front
        return start * np.array([1.0, -1.0, -1.0]) if self.params.init == "rest" else start

    def _pixel_features(self, maps, points, projection):
        from avatarbench.methods.nn.hourglass import project_points, sample_pixels

        return sample_pixels(maps, project_points(points, *projection))

    def prepare(self, train: TrainData) -> None:
        import torch

        torch.manual_seed(self.seed)
        frames = [f for s in train.subjects for f in s.frames]
        if not frames:
            raise ValueError("lvd-image: no training frames")
        if any(not f.views for f in frames):
            raise ValueError("lvd-image trains on images: frames without views were given")
        self.faces = np.asarray(train.subjects[0].faces)
        if not self.params.augment_variants:
            per_source = None
            examples = [ViewExample(f, v, self.params) for f in progress(frames, "lvd-image: views")
                        for v in f.views.values()]
        else:
            per_source = self._variant_views(train, frames)
            examples = [e for views in per_source for variant in views for e in variant]
        if len({e.projection for e in examples}) != 1:
            raise ValueError("lvd-image: training views must share one camera model")
        projection = examples[0].projection
        self._build(examples[0].vertices.shape[0])
        dev = self.torch_device

        def features(chosen, pts):
            images = torch.as_tensor(np.stack([e.image for e in chosen]), device=dev)
            return self._pixel_features(self.encoder(images), pts, projection)

        if per_source is None:
            self._train_field(examples, features)
        else:
            def draw(rng):  # an epoch: every source frame's views in one drawn variant (0: the frame)
                chosen = rng.integers(self.params.augment_variants + 1, size=len(per_source))
                return [e for views, c in zip(per_source, chosen) for e in views[c]]

            self._train_field(draw, features)
        self._fit_pose_prior(frames)

    def _variant_views(self, train: TrainData, frames: list) -> list[list[list[ViewExample]]]:
        """Per training frame, per variant (0: the frame; then its ``augment_variants`` pose /
        shape variants, `datasets.augmentation.training_variants`, rendered as the harness
        renders a training frame by `observations.observe`): its views as examples."""
        from avatarbench.datasets.augmentation import training_variants
        from avatarbench.methods.observations import observe

        p = self.params
        out = [[[ViewExample(f, v, p) for v in f.views.values()]] for f in frames]
        variants = training_variants(train.subjects, p.augment_variants, p.augment_pose_noise_rad, self.seed)
        for i, _, variant in progress(variants, "lvd-image: pose / shape variants",
                                      total=len(frames) * p.augment_variants):
            seen = observe(variant, self.spec, self.seed, test=False)
            out[i].append([ViewExample(seen, v, p) for v in seen.views.values()])
        return out

    def predict(self, query: ImageQuery) -> Registration:
        import torch

        if self.encoder is None:
            raise RuntimeError("lvd-image: predict before prepare")
        view = query.view
        check_view(view)
        rng = np.random.default_rng(self.seed)
        started = time.perf_counter()
        projection = view.projection()
        with torch.no_grad():
            image = torch.as_tensor(image_tensor(view, self.params.image_size), device=self.torch_device)
            maps = self.encoder(image[None])

        def step(v):  # (B, V, 3) -> (B, V, 3): each vertex's displacement at its own position
            expanded = [m.expand(len(v), *m.shape[1:]) for m in maps]
            return self.field.diagonal(self._pixel_features(expanded, v, projection), v)

        v, trace, uncertainty, init_spread = self._descend(step, query.body, rng, view.half_size_m, started)
        trace.vertices = [view.to_world(x) for x in trace.vertices]
        forward = view.to_world(v)
        stages = {"forward": Mesh(forward, self.faces, name="lvd-image forward")}
        if self.params.fit == "body":
            from avatarbench.methods.body_fitting import BODY_FIT_DEVICE, fit_to_vertices

            if query.body is None:
                raise ValueError("lvd-image: a body fit needs the query's body model")
            fit = fit_to_vertices(query.body, forward, steps=self.params.fit_vertices_steps,
                                  device=BODY_FIT_DEVICE)
            stages["body"] = Mesh(fit.vertices, query.body.faces, name="lvd-image body fit")
        if self.params.official_fit_steps > 0:
            stages["official"] = self._official_fit(query.body, forward,
                                                    unit_m=view.half_size_m / OFFICIAL_HALF_IMAGE_UNITS)
        return Registration(stages, trace=trace, uncertainty=uncertainty, init_spread_m=init_spread)
