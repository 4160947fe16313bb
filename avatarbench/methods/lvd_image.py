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
  variant, then optionally (``fit: body``) the body model fitted to the converged vertices.
  The per-vertex uncertainty of Eq. 3 and the spread over random initialisations come with it.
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

__all__ = ["LVDImage", "LVDImageParameters", "ViewExample", "image_tensor", "check_view"]


@parameters
class LVDImageParameters(VertexDescentParameters):
    """`VertexDescentParameters` plus the input size and the stacked hourglass (training
    keys); the only fit is the body model's to the converged vertices. Of the augmentation
    keys only ``augment_variants`` and ``augment_pose_noise_rad`` exist here: the yaw
    augmentation is the several training views of every frame (and of every variant)."""

    image_size: int = training()
    channels: int = training()
    n_stacks: int = training()
    depth: int = training()
    fit: Literal["none", "body"] = inference()

    def __post_init__(self):
        super().__post_init__()  # the augmentation keys
        levels = 2 ** (self.depth + 1)
        if self.image_size % levels:
            raise ValueError(f"image_size {self.image_size} must be divisible by 2^(depth + 1) = {levels}")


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
        lo, hi = np.percentile(self.surface[:, 1], [1, 99])
        self.clip = float(p.clip_share * (hi - lo))  # 18% of the body's vertical size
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

    def _build(self, n_vertices: int) -> None:
        from avatarbench.methods.nn.hourglass import StackedHourglass
        from avatarbench.methods.nn.vertex_descent import DisplacementField

        self.encoder = StackedHourglass(4, self.params.channels, self.params.n_stacks, self.params.depth
                                        ).to(self.torch_device)
        self.field = DisplacementField(self.encoder.feature_size, n_vertices, self.params.width).to(self.torch_device)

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
            from avatarbench.methods.body_fitting import fit_to_vertices

            if query.body is None:
                raise ValueError("lvd-image: a body fit needs the query's body model")
            fit = fit_to_vertices(query.body, forward, steps=self.params.fit_vertices_steps, device=self.device)
            stages["body"] = Mesh(fit.vertices, query.body.faces, name="lvd-image body fit")
        return Registration(stages, trace=trace, uncertainty=uncertainty, init_spread_m=init_spread)
