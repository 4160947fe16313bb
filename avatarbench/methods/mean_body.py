"""``mean-body``: the model's mean (default) shape posed like the subject: the trivial
reference of image-based body estimation (what a method is worth that gets the pose exactly
and learns nothing of the shape). It reads the ground-truth pose, so it is not ranked."""
from __future__ import annotations

import numpy as np

from avatarbench.geometry import Mesh
from avatarbench.methods.base import Method, MethodSpec, Registration
from avatarbench.methods.lvd import CITATION
from avatarbench.methods.queries import ImageQuery

__all__ = ["MeanBody"]


class MeanBody(Method):
    spec = MethodSpec(
        name="mean-body", fits_on="ground-truth", title="Mean body, true pose (reference)", task="image",
        inputs=("image", "gt_pose"),
        status="reference", ranked=False, presets={"smoke": {}, "cpu": {}, "paper": {}}, citation=CITATION,
        description="Reference of LVD's Table 1: the body model's default shape posed with the ground-truth pose.",
    )
    registration_stages = ("body",)

    def fit(self, subject) -> None:
        """Nothing to fit."""

    def predict(self, query: ImageQuery) -> Registration:
        import torch

        if query.body is None or query.pose is None:
            raise ValueError("mean-body needs the query's body model and ground-truth pose (input 'gt_pose')")
        body = query.body
        posed = body.pose(body.default_shape(), torch.as_tensor(np.asarray(query.pose)[None]),
                          torch.as_tensor(np.asarray(query.transl)[None]))
        return Registration({"body": Mesh(posed.vertices[0].detach().cpu().numpy(), body.faces, name="mean body")})
