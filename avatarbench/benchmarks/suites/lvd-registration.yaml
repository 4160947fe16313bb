# LVD's scan registration (its Table 2 layout) on open synthetic data: the fitting preset of
# synthetic-cape (many widely spread adult shapes in random poses, clothed; simulated scans
# with noise and holes). LVD (voxel variant, `cpu` preset: sized for a 2-core CPU) against
# body fitting without correspondences, each stage scored: the network's own vertices
# (forward), the body-model fit (body), the fit with free displacements (body+d) and, for LVD,
# the body fitted to its vertices as the official test script fits it (official). Every
# second frame of each held-out subject is registered.
name: lvd-registration
description: LVD registration vs Chamfer fitting without correspondences on synthetic-cape fitting data (LVD Table 2 layout), with convergence and initialisation analyses.
dataset: {name: synthetic-cape, preset: fitting, seed: 0}
registration: {protocol: lvd-registration-v1, frame_stride: 2}
methods:
  - {name: lvd, preset: cpu}
  - {name: chamfer-fit, preset: cpu}
seeds: [0]
tables:
  - name: registration
    reported: lvd-table2
    title: "Body registration (LVD Table 2 layout): joint and vertex error (cm), reconstruction <-> scan V2V / V2S (mm)"
    rows: method
    columns: stage
    column_order: [forward, body, body+d, official]
    metrics: [joint_error_cm, vertex_error_cm, v2v_recon_to_scan_mm, v2s_recon_to_scan_mm, v2v_scan_to_recon_mm, v2s_scan_to_recon_mm]
    where: {split: test}
  - name: convergence
    title: "LVD convergence: vertex error (cm) after each iteration, all vertices and by body region, and seconds since the scan arrived"
    rows: iteration
    columns: method
    metrics: [descent_vertex_error_cm, descent_vertex_error_cm_torso, descent_vertex_error_cm_head, descent_vertex_error_cm_arms, descent_vertex_error_cm_legs, descent_seconds]
    where: {split: test}
    plot: convergence
  - name: spread
    title: "LVD iterations to converge, share converged, per-vertex uncertainty (Eq. 3, mm) and spread over random initialisations (mm)"
    rows: method
    columns: stage
    metrics: [iterations, converged, uncertainty_mm, init_spread_mm]
    where: {split: test, stage: forward}
    plot: bars
