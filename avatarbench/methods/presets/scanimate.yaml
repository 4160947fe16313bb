# Hyperparameter presets of SCANimate (Saito et al., CVPR 2021), trained per subject and cloth
# type from scratch in `fit`, as MetaAvatar's comparison ran it (docs/methods/scanimate.md).
#
# `paper`: MetaAvatar's supplementary Sec. 3.3 (80 epochs of skinning pre-training, 200 of cycle
# training, 1000 of the SDF; 8000 points drawn anew each iteration on the clothed meshes; the
# distorted-triangle removal at an edge stretch of 2.0) and, where it is silent, the official
# code (shunsukesaito/SCANimate configs/example.yaml, apps/train_scanimate.py): skinning fields
# 3 x 256 with a 64-d per-frame latent for the inverse one, positional encoding of degree 4, Adam
# lr 0.004 for the skinning fields (x0.1 at half and three quarters of each stage; stage 2 keeps
# stage 1's optimisers) and the SDF (x0.5 at a quarter, x0.1 at half and three quarters); IGR
# SDF 512 wide with a 343 bottleneck, 64-d latent; batch 4; 5000 triangles in the smoothness
# term; 5000 + 5000 near-surface and 2000 box points, 500 per box face; sigma 0.05 m; the
# official reconstruction grid 256^3 (octree there, coarse to fine here). Not run on CPU.
# `cpu`: the `metaavatar-cpu` suite on the default data on 2 cores (predict <= 1 s a frame):
# narrower fields and fewer points; the official 80 / 200 / 1000 epochs scaled as a whole to the
# compute policy's fitting time (docs/metrics.md, "Compute policy": every learned method of the
# suite about 50 s a subject): x 0.0028 took 50.6 s on subject10's 102 frames (2026-12-23, AMD
# EPYC, 2 cores).
# `smoke`: the smoke suite (predict about 0.1 s a frame), the official epochs x 0.019 for the
# smoke suite's ~17 s a subject (x 0.0198 took 18.5 s): a check that the pipeline learns, not a
# reproduction.
#
# Keys:
#   skin_width, skin_frequencies, inv_latent    the skinning fields: width, encoding degree,
#                                               latent size of the inverse field
#   sdf_width, sdf_frequencies, sdf_latent      the IGR SDF (its bottleneck is 343/512 of the width)
#   n_surface                 points per frame and step on the posed clothed mesh (face normals)
#   n_body                    body vertices in the body-weight term per step (null: all, official)
#   n_edge                    triangles per frame in the weight-smoothness term (stage 2)
#   n_scan_igr, n_body_igr, sigma_body   near-surface SDF samples: canonical clothed points and rest
#                             body vertices, jittered by N(0, sigma_body) metres
#   n_bbox, n_bound           uniform box samples; of them, moved onto each box face
#   batch                     frames per step (official 4)
#   pretrain_epochs, cycle_epochs, sdf_epochs   the three stages, in passes over the frames
#                             (fractional below the official schedule; each stage's learning-rate
#                             milestones sit at fractions of its steps, so a suite's `compute`
#                             factor scales the whole schedule)
#   lr_skin, lr_sdf           Adam learning rates (the SDF latent at 0.1 lr_sdf, official)
#   triangle_removal          on (the official pipeline, as MetaAvatar's comparison ran it): the SDF
#                             stage samples only triangles whose canonicalisation stretches no edge
#                             more than max_stretch (nor shrinks one below 0.1), minus the ring at the
#                             border of the removed ones; off: every triangle, which MetaAvatar
#                             (supp. Sec. 3.3) suggests is fairer on registered meshes, where the
#                             removal cuts pose-dependent folds at armpits and elbows
#   max_stretch               the removal's edge-stretch threshold (2.0, supp. Sec. 3.3)
#   replace_hands_feet        canonical clothed points beyond the hands / below the ankles replaced
#                             by the rest body's (official replace_hands_feet)
#   test_pose_filter          predict with the hands and feet unposed and wrists / ankles clipped
#                             (official filter_smpl_pose of its test loader)
# The extraction grid (spacing, components, coarse to fine) is the suite's `extraction:`, the same
# for every implicit-surface method.
scanimate:
  paper:
    skin_width: 256
    skin_frequencies: 4
    inv_latent: 64
    sdf_width: 512
    sdf_frequencies: 4
    sdf_latent: 64
    n_surface: 8000
    n_body: null
    n_edge: 5000
    n_scan_igr: 5000
    n_body_igr: 5000
    n_bbox: 2000
    n_bound: 500
    sigma_body: 0.05
    batch: 4
    pretrain_epochs: 80.0
    cycle_epochs: 200.0
    sdf_epochs: 1000.0
    lr_skin: 0.004
    lr_sdf: 0.004
    triangle_removal: "on"
    max_stretch: 2.0
    replace_hands_feet: true
    test_pose_filter: true
  cpu:
    skin_width: 64
    skin_frequencies: 4
    inv_latent: 16
    sdf_width: 96
    sdf_frequencies: 4
    sdf_latent: 16
    n_surface: 1000
    n_body: 500
    n_edge: 500
    n_scan_igr: 500
    n_body_igr: 250
    n_bbox: 250
    n_bound: 50
    sigma_body: 0.05
    batch: 2
    # the official 80 / 200 / 1000 epochs x 0.0028: on ~105 fitting frames (53 steps an epoch at
    # batch 2) about 12, 30 and 150 steps
    pretrain_epochs: 0.224
    cycle_epochs: 0.56
    sdf_epochs: 2.8
    lr_skin: 0.004
    lr_sdf: 0.004
    triangle_removal: "on"
    max_stretch: 2.0
    replace_hands_feet: true
    test_pose_filter: true
  smoke:
    skin_width: 64
    skin_frequencies: 4
    inv_latent: 16
    sdf_width: 64
    sdf_frequencies: 4
    sdf_latent: 16
    n_surface: 600
    n_body: 300
    n_edge: 300
    n_scan_igr: 300
    n_body_igr: 150
    n_bbox: 150
    n_bound: 30
    sigma_body: 0.05
    batch: 2
    # the official 80 / 200 / 1000 epochs x 0.019: 17, 42 and 209 steps on the smoke subject's 22
    # fine-tuning frames (11 steps an epoch)
    pretrain_epochs: 1.52
    cycle_epochs: 3.8
    sdf_epochs: 19.0
    lr_skin: 0.004
    lr_sdf: 0.004
    triangle_removal: "on"
    max_stretch: 2.0
    replace_hands_feet: true
    test_pose_filter: true
