# Hyperparameter presets of SNARF (Chen et al., ICCV 2021), trained per subject / cloth type.
#
# `paper`: the official code (xuchen-ethz/snarf at ae0c893) with its CAPE experiment
# (config/experiments/cape.yaml over config/config.yaml): the skinning field an MLP of 4 x 128
# (softplus beta 100, weight norm, no positional encoding, 25 outputs for the hierarchical
# softmax, config.yaml:34-47) with its logits x 20 (lib/model/deformer.py:27); the occupancy
# network 8 x 256 with a skip at layer 4, geometric init with bias 1, weight norm, NeRF encoding
# of 4 frequencies, the 69 non-root pose values / pi concatenated at layer 0 (cape.yaml;
# lib/model/network.py; lib/snarf_model.py:50); Broyden from 9 bones in training and all 24 in
# evaluation (deformer.py:29; test.py:34), 50 steps, tolerance 1e-5, divergence 1
# (lib/model/broyden.py:4); the roots' occupancy blended with soft_blend 5 in training and the
# largest valid one in evaluation (lib/model/helpers.py:6-25; config.yaml:50); Adam 1e-3,
# gradient norm clipped at 0.1, batches of 8 frames (config/datamodule/cape.yaml:7) of 2,000
# random registration vertices moved by N(0, 0.01 m) and 250 points uniform in +-1.8 m
# (datamodule/cape.yaml:10-14, lib/dataset/cape.py:75-84, lib/model/sample.py:89-115), 100k
# steps (cape.yaml:2-3); the bone occupancy (weight 1, 5 points per bone) and joint-weight (10)
# terms in the first epoch only (config.yaml:51-53, lib/snarf_model.py:95-114, sample.py:8-86);
# the canonical space with the hips at +-30 degrees (lib/model/smpl.py:34-41). Extraction: the
# suite's grid in the posed space (the official code extracts by MISE and keeps the largest
# component; the harness owns extraction here). Not run on CPU: about a day on a 2080 Ti
# (README.md:118).
#
# `cpu` and `smoke`: sized for two cores by the compute policy (docs/metrics.md: every learned
# method of a suite gets about the same fitting seconds a subject; about 8 s in `smoke`, 24 s in
# `metaavatar-cpu`). A SNARF step runs Broyden on every point from every start bone and two
# autograd Jacobians, so the per-step point counts are cut to 2 frames of 500 + 62 points and the
# networks narrowed (skinning 4 x 64, occupancy 6 x 128): 0.3-0.35 s a step on 2 cores (the tiny
# test data, 2026-12-24), hence 25 steps (`smoke`: 7.9 s on the smoke subject in the suite) and 40 (`cpu`:
# 20.5-25 s a subject of the default data, inside the policy's band). Each frame's pool of
# labelled points (4,096 + 1,024) is made when a step first draws the frame. That is far too
# few steps for SNARF to learn a surface (docs/methods/snarf.md, "Measured": on subject10
# Chamfer 4.2 cm at 40 steps, 1.3 cm at 640 steps and 223 s): its rows in those suites are
# blobs, which docs/results/metaavatar.md explains. The mesh is extracted in the canonical
# space and forward-skinned (the official fast mode, README.md:58), since a posed-space grid
# needs a root search at every grid point.
#
# Keys:
#   skin_width, skin_depth, softmax, logit_scale   the skinning field (hierarchical | plain softmax)
#   occ_width, occ_depth, occ_skip, occ_frequencies, occ_cond_layer, occ_init_bias   the occupancy network
#   train_bones, test_bones        the bones whose inverse transforms start Broyden (training, evaluation)
#   max_steps, tolerance, divergence   Broyden's steps, convergence and divergence thresholds (metres)
#   soft_blend                     training's blend of the converged roots' probabilities
#   steps, batch, lr, grad_clip    Adam steps, frames per step, learning rate, gradient norm clip (0: none)
#   n_surface, n_uniform           points per frame and step near the surface / uniform in the cube
#   pool_surface, pool_uniform     labelled points computed once per frame in `fit` (the near ones
#                                  from the mesh's vertices, drawn with replacement)
#   near_sigma_m, uniform_half_m   the near points' Gaussian offset; the uniform cube's half size about
#                                  the mesh's centre
#   bone_points, bone_occ_weight, bone_weight_weight, regulariser_epochs   the bone terms, for that
#                                  many passes over the frames
#   canonical_hip_deg              the canonical pose's hip spread
#   extraction_space               posed (the grid in the posed space) | canonical (fast mode)
#   box_margin_m                   extraction box: the body's box grown by the clothing's reach plus this
#   prior_spacing_m, prior_margin_m   with the suite's skinning body prior: the grid the canonical
#                                  body's closest-point weights are tabulated on, and how far past
#                                  the canonical body's box it reaches
# The extraction grid (spacing, components, coarse to fine) is the suite's `extraction:`, the
# skinning body prior the suite's `priors:` (docs/methods/snarf.md, "The body prior").
snarf:
  paper:
    skin_width: 128
    skin_depth: 4
    softmax: hierarchical
    logit_scale: 20.0
    occ_width: 256
    occ_depth: 8
    occ_skip: [4]
    occ_frequencies: 4
    occ_cond_layer: 0
    occ_init_bias: 1.0
    train_bones: [0, 1, 2, 4, 5, 16, 17, 18, 19]
    test_bones: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23]
    max_steps: 50
    tolerance: 1.0e-5
    divergence: 1.0
    soft_blend: 5.0
    steps: 100000
    batch: 8
    lr: 1.0e-3
    grad_clip: 0.1
    n_surface: 2000
    n_uniform: 250
    pool_surface: 100000
    pool_uniform: 20000
    near_sigma_m: 0.01
    uniform_half_m: 1.8
    bone_points: 5
    bone_occ_weight: 1.0
    bone_weight_weight: 10.0
    regulariser_epochs: 1.0
    canonical_hip_deg: 30.0
    extraction_space: posed
    box_margin_m: 0.03
  cpu:
    skin_width: 64
    skin_depth: 4
    softmax: hierarchical
    logit_scale: 20.0
    occ_width: 128
    occ_depth: 6
    occ_skip: [3]
    occ_frequencies: 4
    occ_cond_layer: 0
    occ_init_bias: 1.0
    train_bones: [0, 1, 2, 4, 5, 16, 17, 18, 19]
    test_bones: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23]
    max_steps: 50
    tolerance: 1.0e-5
    divergence: 1.0
    soft_blend: 5.0
    steps: 40
    batch: 2
    lr: 1.0e-3
    grad_clip: 0.1
    n_surface: 500
    n_uniform: 62
    pool_surface: 4096
    pool_uniform: 1024
    near_sigma_m: 0.01
    uniform_half_m: 1.8
    bone_points: 5
    bone_occ_weight: 1.0
    bone_weight_weight: 10.0
    regulariser_epochs: 1.0
    canonical_hip_deg: 30.0
    extraction_space: canonical
    box_margin_m: 0.03
  smoke:
    skin_width: 64
    skin_depth: 4
    softmax: hierarchical
    logit_scale: 20.0
    occ_width: 128
    occ_depth: 6
    occ_skip: [3]
    occ_frequencies: 4
    occ_cond_layer: 0
    occ_init_bias: 1.0
    train_bones: [0, 1, 2, 4, 5, 16, 17, 18, 19]
    test_bones: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23]
    max_steps: 50
    tolerance: 1.0e-5
    divergence: 1.0
    soft_blend: 5.0
    steps: 25
    batch: 2
    lr: 1.0e-3
    grad_clip: 0.1
    n_surface: 500
    n_uniform: 62
    pool_surface: 4096
    pool_uniform: 1024
    near_sigma_m: 0.01
    uniform_half_m: 1.8
    bone_points: 5
    bone_occ_weight: 1.0
    bone_weight_weight: 10.0
    regulariser_epochs: 1.0
    canonical_hip_deg: 30.0
    extraction_space: canonical
    box_margin_m: 0.03
