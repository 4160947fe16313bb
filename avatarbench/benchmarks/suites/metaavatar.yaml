# MetaAvatar's comparison with its ablations (main paper Sec. 5.2), its data-budget study and its
# fine-tuning-time table (supplementary Table 1), on synthetic-cape (default preset: 10 training
# and 4 test subjects, full Anny topology) with the `paper` presets. This is a GPU-scale run:
# the paper's settings meta-learn for 160k + 50 epochs of iterations.
name: metaavatar
description: MetaAvatar vs its MLP / PosEnc / SIREN ablations and reference baselines, by data budget.
dataset: {name: synthetic-cape, preset: default, seed: 0}
protocol: metaavatar-cape-v1
methods:
  - {name: metaavatar, preset: paper}
  - {name: mlp, preset: paper}
  - {name: posenc, preset: paper}
  - {name: siren, preset: paper}
  - {name: body-lbs, preset: paper}
  - {name: nearest-frame, preset: paper}
  - {name: gt-oracle, preset: paper}
budgets: [1, 2, 5, 10, 20, one]
seeds: [0]
eval_splits: [interpolation, extrapolation]
tables:
  - name: comparison
    title: Method comparison (fine-tuning on every frame), interpolation and extrapolation
    rows: method
    columns: split
    metrics: [chamfer_cm, p2s_cm, normal_consistency, iou]
    where: {budget: "1"}
  - name: budgets-interpolation
    title: Data budget (subsampling rate; 'one' = one frame per sequence), interpolation
    rows: method
    columns: budget
    metrics: [chamfer_cm, p2s_cm, normal_consistency]
    where: {split: interpolation}
    plot: budget
  - name: budgets-extrapolation
    title: Data budget (subsampling rate; 'one' = one frame per sequence), extrapolation
    rows: method
    columns: budget
    metrics: [chamfer_cm, p2s_cm, normal_consistency]
    where: {split: extrapolation}
    plot: budget
  - name: timing
    title: Fine-tuning time (s) per subject/cloth-type combination, every frame (supplementary Table 1)
    source: timings
    rows: method
    columns: subject_cloth
    metrics: [fit_s]
    where: {budget: "1"}
