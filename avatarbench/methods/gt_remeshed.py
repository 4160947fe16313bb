"""`gt-remeshed`: the ground truth meshed again by marching cubes at an extraction spacing.

Under `metaavatar-cape-v1` Chamfer goes from each ground-truth vertex to the nearest
*predicted vertex*. A method that extracts its surface on a grid of spacing h pays a share of h
even when its surface is exact, because a ground-truth vertex on that surface still lies some
way from the nearest marching-cubes vertex. This oracle measures that floor: it takes the
ground truth's own signed distance and extracts it exactly as the learned methods extract
theirs (`avatarbench.methods.nn.extraction.extract_mesh`: coarse to fine, marching cubes, the
largest component), on a cubic grid of the given spacing around the posed ground truth. A
learned method's Chamfer minus this row's is what its surface, not its grid, costs. Never
ranked (it reads the ground truth).
"""
from __future__ import annotations

import numpy as np

from avatarbench.geometry import Mesh
from avatarbench.methods.base import Method, MethodSpec, SubjectData
from avatarbench.methods.params import inference, parameters
from avatarbench.methods.queries import AvatarQuery

__all__ = ["GroundTruthRemeshed", "GroundTruthRemeshedParameters"]


@parameters
class GroundTruthRemeshedParameters:
    """``spacing_cm``: the grid's sample spacing (the `cpu` presets of every avatar method
    extract at about 1.7 cm, the `paper` presets at about 0.85 cm); ``margin_cm``: free space
    between the ground truth's bounding box and the grid's; ``coarse``: the coarse-to-fine
    factor of the extraction (as the methods' presets)."""

    spacing_cm: float = inference(1.7)
    margin_cm: float = inference(5.0)
    coarse: int = inference(4)

    def __post_init__(self):
        if not self.spacing_cm > 0:
            raise ValueError(f"spacing_cm must be positive, got {self.spacing_cm}")
        if self.margin_cm < 2 * self.spacing_cm:
            raise ValueError(f"margin_cm ({self.margin_cm}) must be at least two grid steps (2 x spacing_cm = "
                             f"{2 * self.spacing_cm}) so the border clamp never cuts the surface")
        if self.coarse < 1:
            raise ValueError(f"coarse must be >= 1, got {self.coarse}")


class GroundTruthRemeshed(Method):
    spec = MethodSpec(name="gt-remeshed", fits_on="ground-truth",
                      title="Ground truth re-meshed at the extraction spacing (oracle)",
                      status="reference", ranked=False,
                      presets={"smoke": {"spacing_cm": 1.7}, "cpu": {"spacing_cm": 1.7},
                               "paper": {"spacing_cm": 0.85}},
                      description="Floor of a grid-extracted method: the ground truth's own signed distance, "
                                  "extracted by marching cubes at the methods' grid spacing.")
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
        spacing, margin = self.params.spacing_cm / 100.0, self.params.margin_cm / 100.0
        centre = 0.5 * (vertices.min(0) + vertices.max(0))
        half = 0.5 * float((vertices.max(0) - vertices.min(0)).max()) + margin
        coarse = self.params.coarse
        steps = int(np.ceil(2 * half / spacing / coarse)) * coarse  # extraction rounds steps to the coarse factor
        half = 0.5 * steps * spacing  # so the grid's step is exactly spacing_cm
        mesh = Mesh(vertices, np.asarray(gt.faces))

        def sdf(points: torch.Tensor) -> torch.Tensor:
            return torch.as_tensor(signed_distance(points.double().numpy(), mesh))

        return extract_mesh(sdf, lo=centre - half, hi=centre + half, resolution=steps + 1,
                            coarse=coarse, name="gt-remeshed")
