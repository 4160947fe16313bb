"""`chamfer-fit`: body registration with no correspondences (LVD's Table 2 baseline).

The body model's default shape in its rest pose is centred on the scan and its shape, pose and
translation are fitted by minimising the symmetric Chamfer distance to the scan (L-BFGS), then
free per-vertex displacements are added (+D). Without correspondences the fit falls into the
local minima LVD's initialisation avoids (arms and legs matched to the wrong limbs)."""
from __future__ import annotations

import numpy as np

from avatarbench.geometry import Mesh
from avatarbench.methods.base import Method, MethodSpec, Registration
from avatarbench.methods.lvd import CITATION
from avatarbench.methods.params import inference, parameters
from avatarbench.methods.presets import load_presets
from avatarbench.methods.queries import ScanQuery

__all__ = ["ChamferFit", "ChamferFitParameters"]


@parameters
class ChamferFitParameters:
    """The fit's steps and scan points (nothing is learned: all inference keys)."""

    fit_scan_steps: int = inference()
    fit_scan_points: int = inference()
    displacement_steps: int = inference()


class ChamferFit(Method):
    spec = MethodSpec(
        name="chamfer-fit", fits_on="scan", title="Body fit, no correspondences", task="registration", inputs=("scan",),
        status="reference", presets=load_presets("lvd", "chamfer-fit"), citation=CITATION,
        description="Reference of LVD's Table 2: the body model fitted to the scan by Chamfer distance from the "
                    "rest pose, without correspondences.",
    )
    Parameters = ChamferFitParameters
    params: ChamferFitParameters

    registration_stages = ("body", "body+d")

    def fit(self, subject) -> None:
        """Nothing is learned: each scan is fitted on its own in `predict`."""

    def predict(self, query: ScanQuery) -> Registration:
        from avatarbench.methods.body_fitting import BODY_FIT_DEVICE, fit_displacements, fit_to_scan
        from avatarbench.datasets.scan import check_scan, subsample_points

        if query.body is None:
            raise ValueError("chamfer-fit: the query carries no body model to fit")
        scan = subsample_points(check_scan(query.scan_points), self.params.fit_scan_points,
                                np.random.default_rng(self.seed))
        fit = fit_to_scan(query.body, scan, steps=self.params.fit_scan_steps, device=BODY_FIT_DEVICE)
        d = fit_displacements(fit, query.body.faces, scan, steps=self.params.displacement_steps,
                              device=BODY_FIT_DEVICE)
        return Registration({"body": Mesh(fit.vertices, query.body.faces, name="chamfer-fit body"),
                             "body+d": Mesh(d.vertices, query.body.faces, name="chamfer-fit body+D")})
