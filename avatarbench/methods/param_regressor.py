"""``param-regressor``: body shape and pose parameters regressed from one image in one pass.

LVD's ResNet baseline (its Table 1 and Fig. 3): a CNN trained on the same images as LVD
predicts the body model's parameters directly. Here a ResNet (`nn.resnet`, group norm) reads
the view's normal map and silhouette and a linear head gives the shape (through the model's
shape codec: Anny's phenotypes via a sigmoid), 24 rotations in the continuous 6D form (Zhou et
al., CVPR 2019: two columns, Gram-Schmidt) and a translation. The root rotation is taken
relative to the camera (as for LVD, the network never sees the yaw), so the posed body is
turned into the view's normalised camera frame by the frontal camera's axes; the loss is the
mean Euclidean distance to the ground-truth body vertices there (the L2 norm of each vertex's
error, not squared, averaged over vertices and views), through `BodyModel.pose`.
Augmentation as lvd-image's: ``augment_variants`` pose / shape variants of every training frame,
each epoch one drawn variant's views per frame; the yaws are the several views per frame.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from avatarbench.geometry import Mesh
from avatarbench.methods.base import Method, MethodSpec, Registration, TrainData
from avatarbench.methods.lvd import CITATION
from avatarbench.methods.lvd_image import check_view, image_tensor
from avatarbench.methods.nn.progress import progress
from avatarbench.methods.params import parameters, training
from avatarbench.methods.presets import load_presets
from avatarbench.methods.queries import ImageQuery

__all__ = ["ParamRegressor", "ParamRegressorParameters", "rotation_6d_to_matrix"]
FRONTAL = np.array([1.0, -1.0, -1.0])  # model axes (y up, facing +Z) seen by the yaw-0 camera


def rotation_6d_to_matrix(x):
    """(..., 6) -> (..., 3, 3) rotation matrices whose first two columns are the Gram-Schmidt
    orthonormalisation of the two 3-vectors of ``x``."""
    import torch

    a, b = x[..., :3], x[..., 3:]
    c1 = torch.nn.functional.normalize(a, dim=-1)
    c2 = torch.nn.functional.normalize(b - (c1 * b).sum(-1, keepdim=True) * c1, dim=-1)
    return torch.stack([c1, c2, torch.cross(c1, c2, dim=-1)], dim=-1)


@parameters
class ParamRegressorParameters:
    """The input size, the ResNet and its training: all read by `prepare` (nothing is tuned at
    inference). ``augment_variants`` pose / shape variants of every training frame (noise
    ``augment_pose_noise_rad`` on the drawn poses; `datasets.augmentation`), as lvd-image's;
    0 (the default): none. The yaw augmentation is the several training views per frame."""

    image_size: int = training()
    channels: tuple[int, ...] = training()
    blocks_per_stage: int = training()
    epochs: int = training(schedule=True)
    decay_epochs: int = training(schedule=True)
    batch: int = training()
    lr: float = training()
    augment_variants: int = training(0)
    augment_pose_noise_rad: float = training(0.0)

    def __post_init__(self):
        from avatarbench.datasets.augmentation import check_augmentation

        check_augmentation(self.augment_variants, self.augment_pose_noise_rad)


class ParamRegressor(Method):
    """See the module docstring; parameters: the ``param-regressor`` keys of
    ``methods/presets/lvd.yaml``."""

    spec = MethodSpec(
        name="param-regressor", fits_on="image", title="Parameter regressor (ResNet)", task="image", inputs=("image",),
        citation=CITATION,
        description="LVD's ResNet baseline: the body model's shape and pose regressed from one image in one pass.",
        presets=load_presets("lvd", "param-regressor"),
    )
    Parameters = ParamRegressorParameters
    params: ParamRegressorParameters
    registration_stages = ("body",)

    def __init__(self, seed: int = 0, device: str = "cpu", **params: Any):
        import torch

        super().__init__(seed=seed, device=device, **params)
        self.torch_device = torch.device(device)
        self.net = None
        self.body = None
        self._state: dict | None = None
        self.losses: list[float] = []

    def _build(self, body) -> None:
        import torch

        from avatarbench.methods.body_fitting import shape_codec
        from avatarbench.methods.nn.resnet import ResNetEncoder

        self.body = body
        encode, self.decode_shape = shape_codec(body)
        encoder = ResNetEncoder(4, self.params.channels, self.params.blocks_per_stage)
        head = torch.nn.Linear(encoder.feature_size, body.shape_size + 24 * 6 + 3)
        with torch.no_grad():  # start at the default shape, no rotation, centred
            head.weight.mul_(0.01)
            head.bias.zero_()
            head.bias[:body.shape_size] = encode(body.default_shape()[0]).float()
            head.bias[body.shape_size:body.shape_size + 144] = torch.tensor([1.0, 0, 0, 0, 1, 0]).repeat(24)
        self.net = torch.nn.Sequential(encoder, head).to(self.torch_device)
        with torch.no_grad():
            rest = body.rest_vertices(body.default_shape())[0]
        self.rest_centre = rest.mean(0).to(self.torch_device)

    def _vertices(self, images, half_size: float):
        """(B, V, 3) body vertices in the views' normalised camera frames for images (B, 4, S, S)."""
        import torch
        from kornia.geometry.conversions import rotation_matrix_to_axis_angle

        out = self.net(images).double()
        s = self.body.shape_size
        shape = self.decode_shape(out[:, :s])
        mats = rotation_6d_to_matrix(out[:, s:s + 144].reshape(-1, 24, 6))
        rotations = torch.cat([torch.zeros_like(mats[:, :1, :, 0]), rotation_matrix_to_axis_angle(mats[:, 1:])], 1)
        # the body model keeps its tensors on the CPU (`body_fitting.BODY_FIT_DEVICE`): the
        # network's outputs go there and the posed vertices come back, gradients included
        posed = self.body.pose(shape.cpu(), rotations.cpu()).vertices.to(out.device) - self.rest_centre
        # the root rotation, relative to the camera, turns the body about the rest centre
        v = torch.einsum("bij,bvj->bvi", mats[:, 0], posed) * torch.as_tensor(FRONTAL, device=posed.device)
        return v / half_size + out[:, None, s + 144:]

    def prepare(self, train: TrainData) -> None:
        import torch

        from avatarbench.methods.nn.schedule import constant_then_linear_decay

        torch.manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        frames = [f for s in train.subjects for f in s.frames]
        if not frames or any(not f.views for f in frames):
            raise ValueError("param-regressor trains on images: no frames, or frames without views")
        groups = None  # augmentation: groups[i][k] are the rows of variant k (0: the frame) of frame i
        if not self.params.augment_variants:
            views = [(f, v) for f in frames for v in f.views.values()]
            half = views[0][1].half_size_m
            images = np.stack([image_tensor(v, self.params.image_size)
                               for _, v in progress(views, "param-regressor: views")])
            targets = np.stack([v.to_view(f.body.vertices) for f, v in views])
        else:
            half, images, targets, groups = self._variant_views(train, frames)
        n_views = len(images)
        self._build(train.subjects[0].body)
        opt = torch.optim.Adam(self.net.parameters(), lr=self.params.lr)
        const, decay = self.params.epochs, self.params.decay_epochs
        sched = constant_then_linear_decay(opt, const, decay)
        dev = self.torch_device
        self.losses = []
        if groups is not None:
            from avatarbench.datasets.augmentation import augmentation_rng

            draw_rng = augmentation_rng(self.seed, "epochs")
        rows = None
        for _ in progress(range(const + decay), "param-regressor: epochs"):
            if groups is not None:  # every source frame's views in one drawn variant
                chosen = draw_rng.integers(self.params.augment_variants + 1, size=len(groups))
                rows = np.concatenate([g[c] for g, c in zip(groups, chosen)])
            order = rng.permutation(n_views if rows is None else len(rows))
            for s in range(0, len(order), self.params.batch):
                idx = order[s:s + self.params.batch]
                if rows is not None:
                    idx = rows[idx]
                pred = self._vertices(torch.as_tensor(images[idx], device=dev), half)
                loss = (pred - torch.as_tensor(targets[idx], device=dev)).norm(dim=-1).mean()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                self.losses.append(float(loss.detach()))
            sched.step()
        self.net.eval()

    def _variant_views(self, train: TrainData, frames: list) -> tuple[float, np.ndarray, np.ndarray, list]:
        """The crop's half size, the images and target vertices of the views of the training
        frames and of their ``augment_variants`` pose / shape variants
        (`datasets.augmentation.training_variants`, rendered by `observations.observe` as a
        training frame is), and per source frame, per variant, the indices of its rows."""
        from avatarbench.datasets.augmentation import training_variants
        from avatarbench.methods.observations import observe

        p = self.params
        images: list[np.ndarray] = []
        targets: list[np.ndarray] = []

        def add(frame) -> np.ndarray:  # the frame's views as rows; the frame itself is not kept
            start = len(images)
            for v in frame.views.values():
                images.append(image_tensor(v, p.image_size))
                targets.append(v.to_view(frame.body.vertices))
            return np.arange(start, len(images))

        groups = [[add(f)] for f in progress(frames, "param-regressor: views")]
        variants = training_variants(train.subjects, p.augment_variants, p.augment_pose_noise_rad, self.seed)
        for i, _, variant in progress(variants, "param-regressor: pose / shape variants",
                                      total=len(frames) * p.augment_variants):
            groups[i].append(add(observe(variant, self.spec, self.seed, test=False)))
        half = next(iter(frames[0].views.values())).half_size_m
        return half, np.stack(images), np.stack(targets), groups

    def prepared_state(self) -> dict:
        return {"net": self.net.state_dict(), "losses": self.losses}

    def load_prepared_state(self, state: dict) -> None:
        self._state = state  # the network is rebuilt at the first query, which brings the body model
        self.losses = list(state.get("losses", []))
        self.net = None

    def fit(self, subject) -> None:
        """Everything is learnt in `prepare`; nothing is fitted per subject."""

    def predict(self, query: ImageQuery) -> Registration:
        import torch

        view = query.view
        check_view(view)
        if query.body is None:
            raise ValueError("param-regressor: the query carries no body model")
        if self.net is None:
            if self._state is None:
                raise RuntimeError("param-regressor: predict before prepare")
            self._build(query.body)
            self.net.load_state_dict(self._state["net"])
            self.net.eval()
        with torch.no_grad():
            image = torch.as_tensor(image_tensor(view, self.params.image_size), device=self.torch_device)
            v = self._vertices(image[None], view.half_size_m)[0].cpu().numpy()
        return Registration({"body": Mesh(view.to_world(v), query.body.faces, name="param-regressor")})
