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
(`field_and_regulariser`); Alg. 1, on the static SIREN, has no such term. Alg. 1 draws the
training frames in shuffled epochs, ``static_batch`` at a time (`epoch_batches`, the official
loader's), and with ``meta_points: depth`` each frame's points stay fixed for its inner loop.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Literal

from avatarbench.methods.base import MethodSpec
from avatarbench.methods.canonical_sdf import (CanonicalSDFAvatar, CanonicalSDFParameters, Field,
                                               check_selection_keys, epoch_batches, hold_out_subjects, load_presets)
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

    static_iterations: int = training(schedule=True)
    static_batch: int = training()
    static_inner_steps: int = training()
    static_inner_lr: float = training()
    static_outer_lr: float = training()
    static_validation: Literal["none", "subjects"] = training("none")  # model selection: `MetaAvatar.meta_learn`
    static_val_share: float = training(0.2)  # share of the training subjects held out for it
    static_eval_every: int = training(1000, schedule=True)  # Alg. 1 iterations between validations
    static_val_frames: int = training(12)  # held-out frames in the fixed validation set
    hyper_hidden: int = training()
    hyper_layers: int = training()
    pose_features: int = training()
    pose_lr: float = training()
    hyper_reg: float = training()

    def __post_init__(self):
        super().__post_init__()
        check_selection_keys(self, "static")


class MetaAvatar(CanonicalSDFAvatar):
    spec = MethodSpec(
        name="metaavatar", fits_on="depth", title="MetaAvatar", version="1", inputs=("depth",), citation=CITATION,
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
        """Alg. 1 on the static SIREN, then Alg. 2 (`modified_reptile`) on every frame.

        ``static_validation: subjects``: the official code's model selection for Alg. 1 (it
        keeps the checkpoint of lowest validation loss) on subjects held out of the training
        subjects (`hold_out_subjects`, seeded), which Alg. 1 then does not train on; after every
        ``static_eval_every`` iterations and after the last, `static_validation_loss` on a fixed
        set of their frames, and phi* is the static SIREN of lowest loss (the earliest on a
        tie). ``self.static_val_curve``: (iterations, loss) pairs; ``self.static_best_step``."""
        import numpy as np
        import torch

        from avatarbench.methods.nn.reptile import reptile_step

        p = self.params
        static_params = list(self.model.static.parameters())
        outer = torch.optim.Adam(static_params, lr=p.static_outer_lr)
        fit_frames, val_frames = frames, None
        if p.static_validation == "subjects":
            held = hold_out_subjects([_subject_of(fr) for fr in frames], p.static_val_share, self.seed)
            fit_frames = [fr for fr in frames if _subject_of(fr) not in held]
            pool = [fr for fr in frames if _subject_of(fr) in held]
            pick = np.random.default_rng([self.seed, 3]).choice(len(pool), size=min(p.static_val_frames, len(pool)),
                                                                replace=False)
            val_frames = [pool[i] for i in np.sort(pick)]
        self.static_losses, self.static_val_curve, self.static_best_step = [], [], None
        best = None
        batches = epoch_batches(len(fit_frames), p.static_batch, rng)  # each frame once per epoch
        for it in progress(range(p.static_iterations), "metaavatar: Alg. 1 iterations"):  # the static SDF alone
            batch = [fit_frames[i] for i in next(batches)]
            fixed = [self.fixed_samples([fr], rng) for fr in batch]  # None: new points at every inner step
            tasks = [lambda k, fr=fr, pts=pts: self.ground_truth_loss([fr], rng, field=self.static_field, samples=pts)
                     for fr, pts in zip(batch, fixed)]
            self.static_losses.append(reptile_step(static_params, tasks, inner_steps=p.static_inner_steps,
                                                   inner_lr=p.static_inner_lr, outer_optimizer=outer))
            done = it + 1
            if val_frames is not None and (done % p.static_eval_every == 0 or done == p.static_iterations):
                value = self.static_validation_loss(val_frames)
                self.static_val_curve.append((done, value))
                if best is None or value < best[0]:
                    best = (value, [q.detach().clone() for q in static_params])
                    self.static_best_step = done
        if best is not None:
            with torch.no_grad():
                for q, b in zip(static_params, best[1]):
                    q.copy_(b)
        self.model.hyper.set_base(self.model.static.weights())
        self.meta_losses = self.modified_reptile(frames, rng, epochs=p.meta_epochs, inner_lr=p.inner_lr,
                                                 outer_lr=p.outer_lr)

    def static_validation_loss(self, frames) -> float:
        """Alg. 1's validation loss as the official code computes it: per frame, the inner loop
        of Alg. 1 from the current phi (``static_inner_steps`` Adam steps at
        ``static_inner_lr``) and its last loss; the mean over ``frames`` (training.py:139-141,
        184-203). The point samples come from a fixed seed, so every validation sees the same
        batch; phi is left unchanged."""
        import numpy as np
        import torch

        from avatarbench.methods.nn.reptile import inner_loop

        p = self.params
        static_params = list(self.model.static.parameters())
        start = [q.detach().clone() for q in static_params]
        rng = np.random.default_rng([self.seed, 4])
        finals = []
        for fr in frames:
            samples = self.fixed_samples([fr], rng)  # one batch for the whole inner loop, as training.py:189-199
            finals.append(inner_loop(static_params, lambda k, fr=fr, samples=samples: self.ground_truth_loss(
                [fr], rng, field=self.static_field, samples=samples), p.static_inner_steps, p.static_inner_lr)[-1])
            with torch.no_grad():
                for q, q0 in zip(static_params, start):
                    q.copy_(q0)
                    q.grad = None
        return float(np.mean(finals))


def _subject_of(frame) -> str:
    """The subject id of a training frame (its task is ``subject/cloth type``)."""
    return frame.task.rsplit("/", 1)[0]


def _siren_field(weights) -> Field:
    from avatarbench.methods.nn.siren import siren_forward

    return lambda x: siren_forward(x, weights)[..., 0]
