"""`chamfer-fit`: body registration with no correspondences (LVD's Table 2 baseline).

The body model's default shape in its rest pose is centred on the scan and its shape, pose and
translation are fitted by minimising the symmetric Chamfer distance to the scan (L-BFGS), then
free per-vertex displacements are added (+D). Without correspondences the fit falls into the
local minima LVD's initialisation avoids (arms and legs matched to the wrong limbs)."""
from __future__ import annotations

from typing import Any

import numpy as np

from avatarbench.geometry import Mesh
from avatarbench.methods.base import Method, MethodSpec, Query, Registration
from avatarbench.methods.presets import load_presets

__all__ = ["ChamferFit"]


class ChamferFit(Method):
    spec = MethodSpec(
        name="chamfer-fit", title="Body fit, no correspondences", task="registration", inputs=("scan",),
        status="reference", presets=load_presets("lvd", "chamfer-fit"),
        paper="reference baseline of LVD (ECCV 2022) Table 2: Chamfer registration from the rest pose",
    )

    def __init__(self, seed: int = 0, device: str = "cpu", **params: Any):
        super().__init__(seed=seed, device=device, **params)
        self.p = self.require_params(params, ("fit_scan_steps", "fit_scan_points", "displacement_steps"))

    registration_stages = ("body", "body+d")

    def fit(self, subject) -> None:
        """Nothing is learned: each scan is fitted on its own in `predict`."""

    def predict(self, query: Query) -> Registration:
        from avatarbench.methods.body_fitting import fit_displacements, fit_to_scan
        from avatarbench.datasets.scan import check_scan, subsample_points

        if query.body is None:
            raise ValueError("chamfer-fit: the query carries no body model to fit")
        scan = subsample_points(check_scan(query.scan_points), self.p["fit_scan_points"],
                                np.random.default_rng(self.seed))
        fit = fit_to_scan(query.body, scan, steps=self.p["fit_scan_steps"], device=self.device)
        d = fit_displacements(fit, query.body.faces, scan, steps=self.p["displacement_steps"], device=self.device)
        return Registration({"body": Mesh(fit.vertices, query.body.faces, name="chamfer-fit body"),
                             "body+d": Mesh(d.vertices, query.body.faces, name="chamfer-fit body+D")})
