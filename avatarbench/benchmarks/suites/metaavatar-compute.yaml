# Quality against compute (issue 32): every learned avatar method of MetaAvatar's comparison, and
# SNARF, at a quarter, half, one and two times its `cpu` schedule (a suite entry's `compute` scales every
# stage's length, learning-rate milestones and validation cadence with it:
# `avatarbench.methods.params.scale_schedule`), on two of the default data's four held-out
# subjects (the loose coat and the long-sleeved longlong), fine-tuning on every frame. The
# `compute` plot draws each metric against the median fitting seconds per cell, one line per
# method: a ranking is read at equal seconds, or as "ahead at every factor measured".
# At 1x the methods fit a subject in 24-34 s on two CPU cores (the compute policy,
# docs/metrics.md), and `prepare` (MetaAvatar's Alg. 1 and 2, LEAP's networks) runs once per
# factor for both subjects: 80 minutes of cells on two cores, plus the data's 20 minutes the
# first time (measured 2026-12-24, docs/results/metaavatar.md).
name: metaavatar-compute
description: Every learned avatar method at 0.25x-2x its cpu schedule on two held-out subjects, scores against fitting seconds.
dataset: {name: synthetic-cape, preset: default, seed: 0}
protocol: metaavatar-cape-v1
extraction: {spacing_cm: 1.7, components: all, coarse: 4}
# every method that learns skinning weights (the MetaAvatar family, LEAP, SCANimate) corrects
# the body model's weights instead of learning them from scratch: so few CPU steps need the prior
priors: {skinning_body_prior: true}
test_subjects: [subject10, subject13]
methods:
  - {name: metaavatar, preset: cpu, compute: 0.25}
  - {name: metaavatar, preset: cpu, compute: 0.5}
  - {name: metaavatar, preset: cpu, compute: 1}
  - {name: metaavatar, preset: cpu, compute: 2}
  - {name: siren, preset: cpu, compute: 0.25}
  - {name: siren, preset: cpu, compute: 0.5}
  - {name: siren, preset: cpu, compute: 1}
  - {name: siren, preset: cpu, compute: 2}
  - {name: posenc, preset: cpu, compute: 0.25}
  - {name: posenc, preset: cpu, compute: 0.5}
  - {name: posenc, preset: cpu, compute: 1}
  - {name: posenc, preset: cpu, compute: 2}
  - {name: mlp, preset: cpu, compute: 0.25}
  - {name: mlp, preset: cpu, compute: 0.5}
  - {name: mlp, preset: cpu, compute: 1}
  - {name: mlp, preset: cpu, compute: 2}
  - {name: nasa, preset: cpu, compute: 0.25}
  - {name: nasa, preset: cpu, compute: 0.5}
  - {name: nasa, preset: cpu, compute: 1}
  - {name: nasa, preset: cpu, compute: 2}
  - {name: leap, preset: cpu, compute: 0.25}
  - {name: leap, preset: cpu, compute: 0.5}
  - {name: leap, preset: cpu, compute: 1}
  - {name: leap, preset: cpu, compute: 2}
  - {name: scanimate, preset: cpu, compute: 0.25}
  - {name: scanimate, preset: cpu, compute: 0.5}
  - {name: scanimate, preset: cpu, compute: 1}
  - {name: scanimate, preset: cpu, compute: 2}
  - {name: snarf, preset: cpu, compute: 0.25}
  - {name: snarf, preset: cpu, compute: 0.5}
  - {name: snarf, preset: cpu, compute: 1}
  - {name: snarf, preset: cpu, compute: 2}
  # the Chamfer floor of the grid (the ground truth on the same cells), unranked
  - {name: gt-remeshed, preset: cpu}
budgets: [all]
seeds: [0]
eval_splits: [interpolation, extrapolation]
eval_frame_stride: 6
tables:
  - name: quality-compute
    title: Scores against fitting seconds (every frame), each method at 0.25x, 0.5x, 1x and 2x its cpu schedule
    rows: method
    columns: split
    metrics: [chamfer_cm, p2s_cm, normal_consistency, iou]
    where: {budget: all}
    fit_time: true
    plot: compute
