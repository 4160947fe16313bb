# MetaAvatar's comparison with NASA, LEAP and SCANimate (main paper Sec. 5.1) and with its
# ablations (Sec. 5.2), its data-budget study and its fine-tuning-time table (supplementary
# Table 1), on synthetic-cape (default preset: 10 training and 4 test subjects, full Anny
# topology) with the `paper` presets (`metaavatar-cpu`: the same at CPU scale). This is a GPU-scale run:
# at the `paper` presets MetaAvatar's Alg. 1 alone is 160k iterations, then 50 epochs of Alg. 2.
# The budgets are those of the paper's data-budget study: every fine-tuning frame, every k-th,
# and one per sequence.
name: metaavatar
description: MetaAvatar vs its MLP / PosEnc / SIREN ablations, NASA-, LEAP- and SCANimate-style baselines and reference baselines, by data budget.
dataset: {name: synthetic-cape, preset: default, seed: 0}
protocol: metaavatar-cape-v1
# every implicit-surface method (the MetaAvatar family, NASA, LEAP, SCANimate, gt-remeshed) meshes
# its surface on cubic cells of this side in world units, keeping every component: the official
# reconstruction grid of MetaAvatar and SCANimate is 256 samples a side over about 2.2 m
extraction: {spacing_cm: 0.85, components: all, coarse: 8}
# every method that learns skinning weights learns them from scratch, as the papers
priors: {skinning_body_prior: false}
methods:
  - {name: metaavatar, preset: paper}
  - {name: mlp, preset: paper}
  - {name: posenc, preset: paper}
  - {name: siren, preset: paper}
  - {name: nasa, preset: paper}
  - {name: leap, preset: paper}
  - {name: scanimate, preset: paper}
  - {name: body-lbs, preset: paper}
  - {name: nearest-frame, preset: paper}
  - {name: gt-oracle, preset: paper}
budgets: [all, every-2, every-5, every-10, every-20, one-per-sequence]
seeds: [0]
eval_splits: [interpolation, extrapolation]
tables:
  - name: comparison
    title: Method comparison (fine-tuning on every frame), interpolation and extrapolation
    rows: method
    columns: split
    metrics: [chamfer_cm, p2s_cm, normal_consistency, iou]
    where: {budget: all}
    perceptual: true  # a PS column once `avatarbench study score` stored a study of this suite
    fit_time: true    # each row's median fitting seconds per cell, beside its scores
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
    title: Fine-tuning time (s) per subject/cloth-type combination, every frame (supplementary Table 1)
    source: timings
    rows: method
    columns: subject_cloth
    metrics: [fit_s]
    where: {budget: all}
