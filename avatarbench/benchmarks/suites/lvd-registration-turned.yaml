# lvd-registration on scans of people who need not face the scanner: the same fitting data,
# with every frame's body turned about its root by a yaw uniform in +-180 degrees after a tilt
# of up to 15 degrees (`SyntheticPreset.root_yaw_deg`, `root_tilt_deg`; training and held-out
# subjects alike). The plain suite's scans turn the pelvis at most 30 degrees, so fitting from
# the rest pose without correspondences starts close to every answer; here it does not, as on
# the paper's scans (its Table 2). LVD and chamfer-fit at the same presets as lvd-registration;
# compare the two suites' registration tables.
name: lvd-registration-turned
description: lvd-registration on fitting data turned to every heading (yaw +-180, tilt up to 15 degrees).
dataset: {name: synthetic-cape, preset: fitting, seed: 0, overrides: {root_yaw_deg: 180.0, root_tilt_deg: 15.0}}
registration: {protocol: lvd-registration-v1, frame_stride: 2}
methods:
  - {name: lvd, preset: cpu}
  - {name: chamfer-fit, preset: cpu}
seeds: [0]
tables:
  - name: registration
    reported: lvd-table2
    title: "Body registration on turned scans (LVD Table 2 layout): joint and vertex error (cm), reconstruction <-> scan V2V / V2S (mm)"
    rows: method
    columns: stage
    column_order: [forward, body, body+d, official]
    metrics: [joint_error_cm, vertex_error_cm, v2v_recon_to_scan_mm, v2s_recon_to_scan_mm, v2v_scan_to_recon_mm, v2s_scan_to_recon_mm]
    where: {split: test}
