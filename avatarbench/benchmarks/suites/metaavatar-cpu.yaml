# MetaAvatar's comparison (main paper Sec. 5.1 and 5.2) at a scale two CPU cores finish in one
# sitting: MetaAvatar, its MLP / PosEnc / SIREN ablations, the NASA-, LEAP- and SCANimate-style
# baselines, SNARF (the later forward-skinning baseline) and the reference baselines, at their
# `cpu` presets, on synthetic-cape `default`
# (10 training subjects, 4 held-out subjects in coat, baggy, shortshort and longlong). The `cpu`
# presets are far smaller than the papers' schedules: this tests the ordering of the methods on
# more than one subject, it is not a reproduction of the paper's numbers. Each learned method's
# `cpu` preset fits a subject in about 50 s on two cores (the compute policy, docs/metrics.md),
# which the comparison table's note checks.
# Budgets: every fine-tuning frame, every fifth and one per sequence (on this data `every-20` is
# one per sequence: 20 frames per action). Every third query frame of each split is scored.
# `gt-remeshed` is the Chamfer floor of that extraction spacing (docs/results/metaavatar.md).
name: metaavatar-cpu
description: MetaAvatar vs its ablations, NASA-, LEAP- and SCANimate-style baselines, SNARF and reference baselines at CPU scale, by data budget.
dataset: {name: synthetic-cape, preset: default, seed: 0}
protocol: metaavatar-cape-v1
# every implicit-surface method meshes its surface on cubic cells of this side in world units,
# keeping every component (as the official NASA, LEAP and SCANimate code)
extraction: {spacing_cm: 1.7, components: all, coarse: 4}
# every method that learns skinning weights (the MetaAvatar family, LEAP, SCANimate) corrects
# the body model's weights instead of learning them from scratch: so few CPU steps need the prior
priors: {skinning_body_prior: true}
methods:
  - {name: metaavatar, preset: cpu}
  - {name: mlp, preset: cpu}
  - {name: posenc, preset: cpu}
  - {name: siren, preset: cpu}
  - {name: nasa, preset: cpu}
  - {name: leap, preset: cpu}
  - {name: scanimate, preset: cpu}
  - {name: snarf, preset: cpu}
  - {name: body-lbs, preset: paper}
  - {name: nearest-frame, preset: paper}
  - {name: gt-oracle, preset: paper}
  # the ground truth extracted by marching cubes on the suite's grid: the floor of Chamfer (to
  # the nearest predicted vertex) that the grid alone sets
  - {name: gt-remeshed, preset: cpu}
budgets: [all, every-5, one-per-sequence]
seeds: [0]
eval_splits: [interpolation, extrapolation]
eval_frame_stride: 3
tables:
  - name: comparison
    title: Method comparison (fine-tuning on every frame), interpolation and extrapolation
    rows: method
    columns: split
    metrics: [chamfer_cm, p2s_cm, normal_consistency, iou]
    where: {budget: all}
    perceptual: true  # a PS column once `avatarbench study score` stored a study of this suite
    fit_time: true    # each row's median fitting seconds per cell, beside its scores
  - name: paired-metaavatar
    title: Every method minus MetaAvatar, per subject (fine-tuning on every frame)
    rows: method
    columns: split
    metrics: [chamfer_cm, p2s_cm, normal_consistency, iou]
    where: {budget: all}
    paired: metaavatar
  - name: paired-metaavatar-one-per-sequence
    title: Every method minus MetaAvatar, per subject (one fine-tuning frame per sequence)
    rows: method
    columns: split
    metrics: [chamfer_cm, p2s_cm, normal_consistency, iou]
    where: {budget: one-per-sequence}
    paired: metaavatar
  - name: budgets-interpolation
    title: Data budget (which fine-tuning frames are kept), interpolation
    rows: method
    columns: budget
    metrics: [chamfer_cm, p2s_cm, normal_consistency]
    where: {split: interpolation}
    plot: budget
  - name: budgets-extrapolation
    title: Data budget (which fine-tuning frames are kept), extrapolation
    rows: method
    columns: budget
    metrics: [chamfer_cm, p2s_cm, normal_consistency]
    where: {split: extrapolation}
    plot: budget
  - name: timing
    reported: metaavatar-finetune-hours
    title: Fine-tuning time (s) per subject/cloth-type combination, every frame
    source: timings
    rows: method
    columns: subject_cloth
    metrics: [fit_s]
    where: {budget: all}
