"""`gt-remeshed`: the ground truth meshed again by marching cubes at an extraction spacing.

Under `metaavatar-cape-v1` Chamfer goes from each ground-truth vertex to the nearest
*predicted vertex*. A method that extracts its surface on a grid of spacing h pays a share of h
even when its surface is exact, because a ground-truth vertex on that surface still lies some
way from the nearest marching-cubes vertex. This oracle measures that floor: it takes the
ground truth's own signed distance and extracts it exactly as the learned methods extract
theirs (`avatarbench.methods.nn.extraction.extract_mesh`: coarse to fine, marching cubes, the
suite's component policy), on the suite's grid of cubic cells around the posed ground truth. A
learned method's Chamfer minus this row's is what its surface, not its grid, costs. Never
ranked (it reads the ground truth).
"""
from __future__ import annotations

import numpy as np

from avatarbench.geometry import Mesh
from avatarbench.methods.base import Method, MethodSpec, SubjectData
from avatarbench.methods.params import ExtractionParameters, inference, parameters
from avatarbench.methods.queries import AvatarQuery

__all__ = ["GroundTruthRemeshed", "GroundTruthRemeshedParameters"]


@parameters
class GroundTruthRemeshedParameters(ExtractionParameters):
    """``margin_cm``: free space between the ground truth's bounding box and the grid's (at
    least two grid cells, so the border clamp never cuts the surface); the grid itself is the
    suite's extraction (`ExtractionParameters`), as every implicit method's."""

    margin_cm: float = inference(5.0)

    def __post_init__(self):
        super().__post_init__()
        if self.margin_cm < 0:
            raise ValueError(f"margin_cm must be >= 0, got {self.margin_cm}")


class GroundTruthRemeshed(Method):
    spec = MethodSpec(name="gt-remeshed", fits_on="ground-truth",
                      title="Ground truth re-meshed at the extraction spacing (oracle)",
                      status="reference", ranked=False,
                      presets={"smoke": {}, "cpu": {}, "paper": {}},
                      description="Floor of a grid-extracted method: the ground truth's own signed distance, "
                                  "extracted by marching cubes on the suite's grid, as every implicit method extracts.")
    Parameters = GroundTruthRemeshedParameters

    def fit(self, subject: SubjectData) -> None:
        pass

    def predict(self, query: AvatarQuery) -> Mesh:
        import torch  # here, not at import: listing the methods must not load torch

        from avatarbench.datasets.samples import signed_distance
        from avatarbench.methods.nn.extraction import extract_mesh

        gt = query.oracle_mesh
        if gt is None:
            raise ValueError("gt-remeshed needs the harness to pass the ground truth (an unranked method's query)")
        vertices = np.asarray(gt.vertices, dtype=np.float64)
        margin = max(self.params.margin_cm / 100.0, 2 * self.params.spacing_m)
        mesh = Mesh(vertices, np.asarray(gt.faces))

        def sdf(points: torch.Tensor) -> torch.Tensor:
            return torch.as_tensor(signed_distance(points.double().numpy(), mesh))

        return extract_mesh(sdf, lo=vertices.min(0) - margin, hi=vertices.max(0) + margin,
                            spacing=self.params.spacing_m, coarse=self.params.coarse,
                            components=self.params.components, name="gt-remeshed")
