"""`nearest-frame`: the fitted frame with the closest pose, unposed to canonical and re-posed."""
from __future__ import annotations

import numpy as np

from avatarbench.datasets.lbs_numpy import pose_distance, skin_numpy
from avatarbench.geometry import Mesh
from avatarbench.methods.base import Method, MethodSpec, SubjectData
from avatarbench.methods.queries import AvatarQuery


class NearestFrame(Method):
    spec = MethodSpec(name="nearest-frame", fits_on="registered", title="Nearest training frame, re-posed",
                      status="reference",
                      description="Reference: the canonical clothing of the fitted frame with the closest pose, "
                                  "posed by LBS.")

    def fit(self, subject: SubjectData) -> None:
        if not subject.frames:
            raise ValueError(f"{subject.subject_id}: no fitting frames")
        self._weights = subject.skinning_weights
        self._faces = subject.faces
        self._poses = np.stack([f.pose for f in subject.frames])
        self._canonical = [f.canonical.vertices for f in subject.frames]

    def predict(self, query: AvatarQuery) -> Mesh:
        best = int(np.argmin(pose_distance(query.pose, self._poses)))
        return Mesh(skin_numpy(self._canonical[best], self._weights, query.bone_transforms), self._faces,
                    name="nearest-frame")
