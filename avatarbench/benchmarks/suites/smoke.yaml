# The smoke benchmark: reference baselines, MetaAvatar with its three ablations, the NASA-,
# LEAP- and SCANimate-style baselines and SNARF (smoke presets: sized for two CPU cores) on the smoke
# synthetic-cape data, under MetaAvatar's CAPE protocol; and body registration of simulated
# scans of the same frames (LVD's voxel variant and Chamfer fitting without correspondences)
# under LVD's, every eighth frame of the held-out subject. The MetaAvatar family's shared
# skinning networks are trained once and cached. To stay under 10 minutes on two cores, smoke
# fits on every fine-tuning frame only (the data-budget study is in `metaavatar-cpu`) and
# scores every second query frame of each split.
name: smoke
description: Reference baselines, MetaAvatar, its MLP / PosEnc / SIREN ablations, NASA, LEAP, SCANimate and SNARF, and LVD registration vs Chamfer fitting, on synthetic-cape smoke.
# The smoke data are the copy shipped with the package (`source: shipped`), the same bytes on
# every machine, so the tables below reproduce to the digit (docs/reproducibility.md).
dataset: {name: synthetic-cape, preset: smoke, seed: 0, source: shipped}
protocol: metaavatar-cape-v1
# every implicit-surface method meshes its surface on cubic cells of this side in world units,
# keeping every component (as the official NASA, LEAP and SCANimate code)
extraction: {spacing_cm: 1.7, components: all, coarse: 4}
# every method that learns skinning weights (the MetaAvatar family, LEAP, SCANimate) corrects
# the body model's weights instead of learning them from scratch: so few CPU steps need the prior
priors: {skinning_body_prior: true}
methods:
  - {name: gt-oracle, preset: smoke}
  - {name: body-lbs, preset: smoke}
  - {name: nearest-frame, preset: smoke}
  - {name: metaavatar, preset: smoke}
  - {name: mlp, preset: smoke}
  - {name: posenc, preset: smoke}
  - {name: siren, preset: smoke}
  - {name: nasa, preset: smoke}
  - {name: leap, preset: smoke}
  - {name: scanimate, preset: smoke}
  - {name: snarf, preset: smoke}
  - {name: lvd, preset: smoke}
  - {name: chamfer-fit, preset: smoke}
registration: {protocol: lvd-registration-v1, frame_stride: 8}
budgets: [all]
seeds: [0]
eval_splits: [interpolation, extrapolation]
eval_frame_stride: 2
tables:
  - name: main
    title: MetaAvatar protocol on synthetic-cape (smoke), fine-tuning on every frame
    rows: method
    columns: split
    metrics: [chamfer_cm, p2s_cm, normal_consistency, iou]
    where: {budget: all}
    perceptual: true  # a PS column once `avatarbench study score` stored a study of this suite
    fit_time: true    # each row's median fitting seconds per cell, beside its scores
  - name: timing
    title: Fine-tuning time (s) per subject/cloth type, every frame
    source: timings
    rows: method
    columns: subject_cloth
    metrics: [fit_s]
    where: {budget: all}
  - name: registration
    title: Body registration of simulated scans (LVD Table 2 layout), every eighth frame
    rows: method
    columns: stage
    column_order: [forward, body, body+d]
    metrics: [joint_error_cm, vertex_error_cm, v2s_recon_to_scan_mm, v2s_scan_to_recon_mm]
    where: {split: test}
