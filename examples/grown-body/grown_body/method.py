"""The posed body scaled up about its centre: a one-file avatarbench method. Scaling keeps the
surface free of self-crossings (an offset along the normals would push the thighs through each
other), so exact IoU applies to every frame."""
from avatarbench.methods.base import AvatarQuery, Method, MethodSpec, SubjectData
from avatarbench.methods.params import inference, parameters


@parameters
class GrownBodyParameters:
    # inference: read by predict, not by a prepare (a training key would change the checkpoint)
    scale: float = inference()  # the factor about the body's centre


class GrownBody(Method):
    spec = MethodSpec(name="grown-body", title="Posed body scaled 1.02 about its centre",
                      description="The subject's unclothed body in the query's pose, scaled up about its centre.",
                      fits_on="body",  # the body model and pose only: the tables' "fits on" column
                      presets={"smoke": {"scale": 1.02}, "paper": {"scale": 1.02}})
    Parameters = GrownBodyParameters  # self.params is a GrownBodyParameters, checked when constructed

    def fit(self, subject: SubjectData):  # body model, shape, skinning weights, fitting frames
        self.subject = subject

    def predict(self, query: AvatarQuery):  # pose, translation, bone transforms, joints
        body = self.subject.posed_body(query)  # the unclothed body in the query's pose, a Mesh
        centre = body.vertices.mean(axis=0)
        return body.with_vertices(centre + self.params.scale * (body.vertices - centre))
