# The CI regression-gate benchmark (`avatarbench run ci`, then `avatarbench gate`; docs/gate.md):
# the reference baselines, one learned avatar method (SIREN, the MetaAvatar family's cheapest
# member with its own meta-learning) and Chamfer fitting for registration, all at their `smoke`
# presets on the smoke synthetic-cape data, under MetaAvatar's and LVD's protocols. Sized for
# under 5 minutes cold on two CPU cores (measured in docs/gate.md): SIREN's smoke prepare (50
# epochs of Alg. 2, about 60 s with the skinning networks) is most of the cells' time, Anny's
# cache and the data take most of the rest; every fitting frame, every
# fourth query frame of each split, every eighth frame registered. Deterministic: fixed data and
# method seeds; two runs into fresh results directories gave bit-identical gate values.
# Timing tables are left out on purpose: wall seconds vary from machine to machine and are no
# thing to gate on.
name: ci
description: Reference baselines, SIREN and Chamfer fitting at their smoke presets on synthetic-cape smoke, for the CI regression gate.
# The data are the smoke data shipped with the package (`source: shipped`): the gate compares
# methods, not what another machine's cloth simulation made (docs/reproducibility.md).
dataset: {name: synthetic-cape, preset: smoke, seed: 0, source: shipped}
protocol: metaavatar-cape-v1
extraction: {spacing_cm: 1.7, components: all, coarse: 4}  # SIREN's grid: cubic cells of 1.7 cm, every component
# every method that learns skinning weights (the MetaAvatar family, LEAP, SCANimate) corrects
# the body model's weights instead of learning them from scratch: so few CPU steps need the prior
priors: {skinning_body_prior: true}
methods:
  - {name: gt-oracle, preset: smoke}
  - {name: body-lbs, preset: smoke}
  - {name: nearest-frame, preset: smoke}
  - {name: siren, preset: smoke}
  - {name: chamfer-fit, preset: smoke}
registration: {protocol: lvd-registration-v1, frame_stride: 8}
budgets: [all]
seeds: [0]
eval_splits: [interpolation, extrapolation]
eval_frame_stride: 4
tables:
  - name: main
    title: MetaAvatar protocol on synthetic-cape (smoke), fine-tuning on every frame, every fourth query frame
    rows: method
    columns: split
    metrics: [chamfer_cm, p2s_cm, normal_consistency, iou]
    where: {budget: all}
  - name: registration
    title: Body registration of simulated scans (LVD Table 2 layout), every eighth frame
    rows: method
    columns: stage
    column_order: [body, body+d]
    metrics: [joint_error_cm, vertex_error_cm, v2s_recon_to_scan_mm, v2s_scan_to_recon_mm]
    where: {split: test}
