# LVD's single-view body estimation (its Table 1 layout) on open synthetic data: the fitting
# preset of synthetic-cape (many widely spread adult shapes in random poses, clothed), each
# test frame seen as a normal map and silhouette from yaws 0, 90, 180 and 270 degrees
# (`avatarbench.datasets.views`). LVD's image variant (`cpu` preset: sized for a 2-core CPU)
# against the parameter-regression baseline trained on the same images, and the mean body in
# the true pose as the trivial (unranked) reference. Every fourth frame of each held-out
# subject is used, each once per view.
name: lvd-image
description: LVD (image) vs a parameter regressor on synthetic-cape fitting data, per viewing angle (LVD Table 1 layout), with convergence and spread analyses.
dataset: {name: synthetic-cape, preset: fitting, seed: 0}
registration: {protocol: lvd-image-v1, frame_stride: 4}
methods:
  - {name: lvd-image, preset: cpu}
  - {name: param-regressor, preset: cpu}
  - {name: mean-body, preset: cpu}
seeds: [0]
tables:
  - name: image
    reported: lvd-table1
    title: "Single-view body estimation (LVD Table 1 layout): V2V and V2S (mm) per viewing angle (degrees) and their average; body-model meshes"
    rows: method
    columns: view
    column_order: [0, 90, 180, 270, avg]
    metrics: [v2v_mm, v2s_mm]
    where: {split: test, stage: body}
    average: true
  - name: image-forward
    title: "LVD (image) before the body fit: V2V and V2S (mm) of the converged vertices per viewing angle"
    rows: method
    columns: view
    column_order: [0, 90, 180, 270, avg]
    metrics: [v2v_mm, v2s_mm]
    where: {split: test, stage: forward}
    average: true
  - name: image-official
    title: "LVD (image) with the official test script's body fit (Adam, L1, scale, pose prior): V2V and V2S (mm) per viewing angle"
    rows: method
    columns: view
    column_order: [0, 90, 180, 270, avg]
    metrics: [v2v_mm, v2s_mm]
    where: {split: test, stage: official}
    average: true
  - name: image-convergence
    title: "LVD (image) convergence: vertex error (cm) after each iteration, all vertices and by body region, and seconds since the image arrived"
    rows: iteration
    columns: method
    metrics: [descent_vertex_error_cm, descent_vertex_error_cm_torso, descent_vertex_error_cm_head, descent_vertex_error_cm_arms, descent_vertex_error_cm_legs, descent_seconds]
    where: {split: test}
    plot: convergence
  - name: image-spread
    title: "LVD (image) iterations to converge, share converged, per-vertex uncertainty (Eq. 3, mm) and spread over random initialisations (mm)"
    rows: method
    columns: stage
    metrics: [iterations, converged, uncertainty_mm, init_spread_mm]
    where: {split: test, stage: forward}
    plot: bars
