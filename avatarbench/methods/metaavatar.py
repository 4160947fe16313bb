"""`metaavatar`: MetaAvatar (Wang et al., NeurIPS 2021), meta-learned hypernetwork SDFs.

A static SIREN SDF is meta-learned over ground-truth canonical frames of the training subjects
with Reptile (Alg. 1); a hypernetwork conditioned on the hierarchical pose encoding of the 23
relative joint rotations then adds pose-dependent residuals to its weights, meta-learned with
the modified Reptile of Alg. 2. A new subject is fitted by fine-tuning the hypernetwork (and
pose encoder) on its canonicalised depth points; the rest of the pipeline is
`avatarbench.methods.canonical_sdf`.

The pose encoder keeps its own rate ``pose_lr`` in Alg. 2's inner and outer optimisers and in
fine-tuning (`adapt_groups`). Every inner step of Alg. 2 and every fine-tuning step adds
``hyper_reg`` x `weight_norm_penalty` of the predicted SIREN weights to the SDF loss
(`field_and_regulariser`); Alg. 1, on the static SIREN, has no such term.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from avatarbench.methods.base import MethodSpec
from avatarbench.methods.canonical_sdf import CanonicalSDFAvatar, CanonicalSDFParameters, Field, load_presets
from avatarbench.methods.nn.progress import progress
from avatarbench.methods.params import parameters, training

if TYPE_CHECKING:
    import numpy as np
    import torch

__all__ = ["MetaAvatar", "MetaAvatarParameters", "CITATION"]

CITATION = ("Wang, Mihajlovic, Ma, Geiger, Tang. MetaAvatar: Learning Animatable Clothed Human Models from Few "
            "Depth Images. NeurIPS 2021")


@parameters
class MetaAvatarParameters(CanonicalSDFParameters):
    """`CanonicalSDFParameters` plus Alg. 1 and the hypernetwork, all read by `prepare`
    (``pose_lr`` too: Alg. 2 adapts the pose encoder at that rate, as fine-tuning does; and
    ``hyper_reg``, the weight of the regulariser on the hypernetwork's output in Alg. 2 and in
    fine-tuning)."""

    static_iterations: int = training()
    static_batch: int = training()
    static_inner_steps: int = training()
    static_inner_lr: float = training()
    static_outer_lr: float = training()
    hyper_hidden: int = training()
    hyper_layers: int = training()
    pose_features: int = training()
    pose_lr: float = training()
    hyper_reg: float = training()


class MetaAvatar(CanonicalSDFAvatar):
    spec = MethodSpec(
        name="metaavatar", title="MetaAvatar", version="1", inputs=("depth",), citation=CITATION,
        description="A meta-learned hypernetwork SDF in canonical space, fine-tuned on a subject's depth frames "
                    "and posed by learned skinning.",
        presets=load_presets("metaavatar"),
    )
    Parameters = MetaAvatarParameters
    params: MetaAvatarParameters

    def build(self) -> "torch.nn.Module":
        from avatarbench.methods.nn.hypernetwork import PoseHyperSiren

        p = self.params
        return PoseHyperSiren(p.sdf_width, p.sdf_hidden, p.hyper_hidden, p.hyper_layers, p.pose_features)

    def field(self, pose: "torch.Tensor", joints: "torch.Tensor") -> Field:
        return _siren_field(self.model.weights(pose, joints))

    def field_and_regulariser(self, pose: "torch.Tensor", joints: "torch.Tensor"
                              ) -> "tuple[Field, torch.Tensor | None]":
        """The field and ``hyper_reg`` x `weight_norm_penalty` of the SIREN weights the
        hypernetwork predicts for these poses (None when ``hyper_reg`` is 0)."""
        from avatarbench.methods.nn.hypernetwork import weight_norm_penalty

        weights = self.model.weights(pose, joints)
        reg = self.params.hyper_reg
        return _siren_field(weights), (reg * weight_norm_penalty(weights) if reg else None)

    def static_field(self, pose: "torch.Tensor", joints: "torch.Tensor") -> Field:
        """Alg. 1's SDF: the static SIREN, the same for every pose."""
        return lambda x: self.model.static(x)[..., 0]

    def adapt_groups(self, lr: float) -> list[dict]:
        """The hypernetwork at ``lr``, the pose encoder at ``pose_lr`` (Alg. 2's inner and
        outer optimisers, fine-tuning)."""
        return [{"params": list(self.model.hyper.parameters()), "lr": lr},
                {"params": list(self.model.pose_encoder.parameters()), "lr": self.params.pose_lr}]

    def meta_learn(self, frames, rng: "np.random.Generator") -> None:
        import torch

        from avatarbench.methods.nn.reptile import reptile_step

        p = self.params
        static_params = list(self.model.static.parameters())
        outer = torch.optim.Adam(static_params, lr=p.static_outer_lr)
        self.static_losses = []
        for _ in progress(range(p.static_iterations), "metaavatar: Alg. 1 iterations"):  # the static SDF alone
            pick = rng.choice(len(frames), size=min(p.static_batch, len(frames)), replace=False)
            batch = [frames[i] for i in pick]
            tasks = [lambda k, fr=fr: self.ground_truth_loss([fr], rng, field=self.static_field) for fr in batch]
            self.static_losses.append(reptile_step(static_params, tasks, inner_steps=p.static_inner_steps,
                                                   inner_lr=p.static_inner_lr, outer_optimizer=outer))
        self.model.hyper.set_base(self.model.static.weights())
        self.meta_losses = self.modified_reptile(frames, rng, epochs=p.meta_epochs, inner_lr=p.inner_lr,
                                                 outer_lr=p.outer_lr)


def _siren_field(weights) -> Field:
    from avatarbench.methods.nn.siren import siren_forward

    return lambda x: siren_forward(x, weights)[..., 0]
