"""`gt-oracle`: the ground truth itself. A sanity reference for the harness, never ranked."""
from __future__ import annotations

from avatarbench.geometry import Mesh
from avatarbench.methods.base import Method, MethodSpec, SubjectData
from avatarbench.methods.queries import AvatarQuery


class GroundTruthOracle(Method):
    spec = MethodSpec(name="gt-oracle", fits_on="ground-truth", title="Ground truth (oracle)", status="reference",
                      ranked=False,
                      description="Sanity check of the harness: the ground truth itself, which must score "
                                  "perfectly.")

    def fit(self, subject: SubjectData) -> None:
        pass

    def predict(self, query: AvatarQuery) -> Mesh:
        if query.oracle_mesh is None:
            raise ValueError("gt-oracle needs the harness to pass the ground truth")
        return query.oracle_mesh
