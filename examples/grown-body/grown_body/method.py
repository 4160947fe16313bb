"""The posed body scaled up about its centre: a one-file avatarbench method. Scaling keeps the
surface free of self-crossings (an offset along the normals would push the thighs through each
other), so exact IoU applies to every frame."""
import torch

from avatarbench.geometry import Mesh
from avatarbench.methods.base import Method, MethodSpec


class GrownBody(Method):
    spec = MethodSpec(name="grown-body", title="Posed body scaled 1.02 about its centre",
                      presets={"smoke": {"scale": 1.02}, "paper": {"scale": 1.02}})

    def fit(self, subject):  # SubjectData: body model, shape, skinning weights, fitting frames
        self.subject = subject

    def predict(self, query):  # Query: pose, translation, bone transforms, joints
        posed = self.subject.body.pose(self.subject.shape, torch.as_tensor(query.pose)[None],
                                       torch.as_tensor(query.transl)[None])
        vertices = posed.vertices[0].numpy()
        centre = vertices.mean(axis=0)
        return Mesh(centre + self.params["scale"] * (vertices - centre), self.subject.faces)
