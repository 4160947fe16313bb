"""`body-lbs`: the unclothed body posed by LBS, the floor any clothing method must beat."""
from __future__ import annotations

from avatarbench.geometry import Mesh
from avatarbench.methods.base import Method, MethodSpec, SubjectData
from avatarbench.methods.queries import AvatarQuery


class BodyLBS(Method):
    spec = MethodSpec(name="body-lbs", fits_on="body", title="Unclothed body (LBS)", status="reference",
                      description="Reference: the subject's minimally-clothed body posed by skinning.")

    def fit(self, subject: SubjectData) -> None:
        self._subject = subject

    def predict(self, query: AvatarQuery) -> Mesh:
        posed = self._subject.posed_body(query)
        return Mesh(posed.vertices, posed.faces, name="body-lbs")
