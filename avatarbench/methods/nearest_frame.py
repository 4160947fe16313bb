"""`nearest-frame`: the fitted frame with the closest pose, unposed to canonical and re-posed
(with the query pose's blend shapes in place of the fitted frame's, where the body model has them)."""
from __future__ import annotations

import numpy as np

from avatarbench.datasets.lbs_numpy import pose_distance, repose_canonical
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
        self._canonical = [(f.canonical.vertices, f.pose_offsets) for f in subject.frames]

    def predict(self, query: AvatarQuery) -> Mesh:
        best = int(np.argmin(pose_distance(query.pose, self._poses)))
        canonical, own = self._canonical[best]
        return Mesh(repose_canonical(canonical, self._weights, query.bone_transforms, own_offsets=own,
                                     target_offsets=query.pose_offsets), self._faces, name="nearest-frame")
