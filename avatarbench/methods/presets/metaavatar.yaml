# Hyperparameter presets of MetaAvatar and its ablations (MLP / PosEnc / SIREN).
#
# `paper`: the values of the MetaAvatar supplementary (Sec. 1, 2 and 4) and, where it is silent,
# of the official code (taconite/MetaAvatar-release): SIREN 5 x 256 static SDF; hypernetwork heads
# of two 256-wide LayerNorm layers; 6 features per joint in the pose encoder (144 in all);
# fine-tuning 12 frames per step with the pose encoder at 1e-4, in Alg. 2's inner and outer Adam
# too; Alg. 1 and 2 on the training frames' depth points carried to the canonical surface, each
# frame once per epoch; Alg. 2's inner loop 24 passes over the M drawn frames in batches of 12;
# the regulariser 1e2 x ||theta|| / n on the hypernetwork's predicted weights in Alg. 2 and in
# fine-tuning; the hands and feet posed with their parents' transforms. The
# official skinning networks use 200k Adam iterations of 12 frames; the grid is 256^3. Alg. 1 runs
# the text's 160k iterations and keeps the last state; the skinning networks keep their last state
# too, and see every training frame, as the official code's.
#
# `official`: `paper` with the official code's model selection where its text and code differ
# (configs/meta-avatar/*_stage0-separate-skinning_1gpus.yaml, *_stage1-*.yaml, train.py:206-220):
# Alg. 1 for 20k iterations instead of 160k, validated every 10k, and the skinning networks
# validated every 20k of their 200k steps, each keeping the state of lowest validation loss. The
# official code validates on its test subjects; here a seeded 20 % of the training subjects is
# held out instead (and not trained on by that stage). The ablations (no Alg. 1; not in the
# official code) take only the skinning selection, so they share MetaAvatar's skinning networks.
#
# Which the suites use: `metaavatar` the `paper` presets, `metaavatar-cpu` the `cpu` presets,
# `smoke` the `smoke` presets; no suite uses `official` (name it in a suite's methods to run it).
#
# `cpu`: `smoke`'s networks and rates on the `default` data (10 training subjects, 1,800 frames),
# for the `metaavatar-cpu` suite on 2 CPU cores: Alg. 2 epochs cut so each method makes about as
# many Alg. 2 iterations as in smoke (an epoch visits every training frame once), longer skinning
# training. The fine-tuning epochs (9 steps each on a subject's ~105 frames) are the compute
# policy's (docs/metrics.md, "Compute policy"): every learned method of the suite fits a subject
# in the same wall time, about 50 s on 2 cores. Measured on 2026-12-23 (AMD EPYC, 2 cores,
# subject10's 102 frames) at 16 epochs: MetaAvatar 32.7 s, MLP 30.4, PosEnc 38.6, SIREN 32.8;
# scaled to 24, 26, 21 and 24 epochs.
#
# `smoke`: sized for a 2-core CPU (the whole smoke suite, every method, in under 10 minutes):
# narrower networks, far fewer iterations, and learning rates raised so that so few steps move
# the weights at all (MetaAvatar's Alg. 2 only to 1e-5, a tenth of the ablations': the
# hypernetwork's many outputs per weight move together). Fine-tuning takes about 16 s a subject
# for every learned method of the smoke suite (the compute policy; at 48 epochs MetaAvatar took
# 15-17 s and PosEnc 19.8, so 40; the MLP 23.6 s at 72, so 54); the ablations' Alg. 2 epochs are
# cut so that the suite stays under 10 minutes (`prepare` is not held to one time:
# docs/metrics.md). MetaAvatar meta-learns on depth points, as `paper`; the ablations, which
# start from nothing, on the whole canonical surface. Numbers from `smoke` are a check that the
# pipeline learns, not a reproduction. Whether the skinning networks correct the body's weights
# (`skinning_body_prior`) is the suite's `priors:`, the same for every method that learns
# skinning (LEAP and SCANimate too): on in `smoke`, `ci` and `metaavatar-cpu`, off (as the
# paper) in `metaavatar`.
#
# Keys shared by all four methods:
#   sdf_width, sdf_hidden       the SDF network (hidden width, number of hidden layers)
#   skinning_*                  skinning networks: width, Adam steps, frames and points per step, lr,
#                               body_prior (learn corrections of the nearest body point's weights)
#   skinning_max_frames         training frames they sample (default 400; null: every frame)
#   skinning_validation         none (default: the last state) or subjects (keep the state of lowest
#                               validation loss, L_r + L_s + 10 L_skin on held-out training subjects);
#                               with skinning_val_share (share of the training subjects held out,
#                               default 0.2), skinning_eval_every (steps between validations, default
#                               1000) and skinning_val_frames (held-out frames validated, default 48)
#   n_surface, n_off            depth / surface points and uniform off-surface points per frame
#   meta_points                 what Alg. 1 and Alg. 2 learn on: depth (default; the official code's:
#                               each training frame's 5000 depth points carried to its canonical
#                               mesh by the registration, with the canonical face normals, each
#                               drawn frame's points fixed for its inner loop: the task fine-tuning
#                               then solves) or surface (samples of the whole canonical mesh, new
#                               ones at every inner step)
#   meta_epochs, inner_steps, inner_lr, outer_lr   Alg. 2 (modified Reptile), Adam inner and outer
#   inner_unit                  what inner_steps counts: passes (over the M drawn frames, in batches
#                               of meta_batch, each pass in a new order: inner_steps x ceil(M /
#                               meta_batch) Adam steps; the official code) or steps (Adam steps in
#                               all, cycling over the batches)
#   meta_batch                  frames per inner step of Alg. 2 (default: finetune_batch)
#   finetune_epochs, finetune_batch, finetune_lr    per-subject fine-tuning (Adam)
#   reprojection_threshold_m    drop depth points whose canonicalisation re-projects farther
#   filtered_points             what the dropped points still enter in fine-tuning: off_surface
#                               (default, the official loss: the off-surface and eikonal terms) or
#                               dropped (no term)
#   extremity_transforms        parent (default, the official code's: hands and feet posed with the
#                               wrists' and ankles' transforms, as CAPE registers them poorly) or own
#                               (every bone its own transform)
# The extraction grid (spacing in world cm, components, coarse to fine) is the suite's
# `extraction:`, the same for every implicit-surface method.
# MetaAvatar only:
#   static_iterations, static_batch, static_inner_steps, static_inner_lr, static_outer_lr   Alg. 1
#   static_validation           none (default: the last phi) or subjects (keep the phi of lowest
#                               validation loss: the last inner-loop loss of Alg. 1 on held-out
#                               training subjects' frames, as the official code's); with
#                               static_val_share (default 0.2), static_eval_every (iterations between
#                               validations, default 1000), static_val_frames (default 12)
#   hyper_hidden, hyper_layers, pose_features, pose_lr    hypernetwork and pose encoder (pose_lr: the
#                               pose encoder's rate in Alg. 2's inner and outer Adam and in fine-tuning)
#   hyper_reg                   weight of the regulariser mean_frames ||theta||_2 / n added to every
#                               inner step of Alg. 2 and every fine-tuning step; theta: a frame's
#                               predicted SIREN weight matrices (biases excluded), n their count
#
# finetune_epochs, finetune_lr, reprojection_threshold_m, filtered_points, extremity_transforms
# and the extraction are inference keys: changing only them reuses the prepared checkpoint
# (`canonical_sdf.CanonicalSDFParameters`).

common:
  paper: &common_paper
    skinning_width: 256
    skinning_steps: 200000
    skinning_batch: 12
    skinning_points: 2048
    skinning_lr: 1.0e-4
    skinning_max_frames: null    # every training frame, as the official loader (data/cape_corr.py:160-170)
    n_surface: 5000
    n_off: 5000
    meta_points: depth           # the official code's meta-learning data (data/cape_corr.py:474-583)
    inner_steps: 24
    inner_unit: passes
    finetune_epochs: 256
    finetune_batch: 12
    reprojection_threshold_m: 0.02
  official_skinning: &official_skinning   # merged into the `official` presets below
    skinning_validation: subjects
    skinning_eval_every: 20000   # validate_every of *_stage0-separate-skinning_1gpus.yaml
  smoke: &common_smoke
    skinning_width: 128
    skinning_steps: 300
    skinning_batch: 8
    skinning_points: 1024
    skinning_lr: 1.0e-3
    n_surface: 1500
    n_off: 1500
    meta_points: depth   # as paper: the depth is rendered anyway; carrying it costs < 1 s a prepare
    finetune_epochs: 24
    finetune_batch: 12
    reprojection_threshold_m: 0.02
  cpu: &common_cpu
    <<: *common_smoke
    skinning_steps: 2000   # 10 training subjects: more frames to cover than smoke's two
    finetune_epochs: 24    # the compute policy's ~50 s a subject (MetaAvatar, SIREN; the MLP and PosEnc set their own)

metaavatar:
  paper: &metaavatar_paper
    <<: *common_paper
    sdf_width: 256
    sdf_hidden: 5
    static_iterations: 160000
    static_batch: 3
    static_inner_steps: 24
    static_inner_lr: 1.0e-4
    static_outer_lr: 1.0e-5
    meta_epochs: 50.0
    inner_lr: 1.0e-6
    outer_lr: 1.0e-6
    hyper_hidden: 256
    hyper_layers: 2
    pose_features: 6
    pose_lr: 1.0e-4
    hyper_reg: 100.0
    finetune_lr: 1.0e-6
  official:
    <<: [*official_skinning, *metaavatar_paper]
    static_iterations: 20000     # max_iterations of *_stage1-inner-1e-4-outer-1e-5_1gpus.yaml
    static_validation: subjects
    static_eval_every: 10000     # its validate_every
  smoke:
    <<: *common_smoke
    sdf_width: 64
    sdf_hidden: 2
    static_iterations: 120
    static_batch: 3
    static_inner_steps: 6
    static_inner_lr: 1.0e-4
    static_outer_lr: 1.0e-3
    meta_epochs: 10.0        # with inner / outer lr 1e-5: enough Alg. 2 steps to move the hypernetwork
    inner_steps: 2         # passes over M (1-40) frames in batches of 12: 4.4 Adam steps per iteration on average
    inner_unit: passes     # as paper
    inner_lr: 1.0e-5
    outer_lr: 1.0e-5
    hyper_hidden: 32
    hyper_layers: 2
    pose_features: 6
    pose_lr: 1.0e-4
    hyper_reg: 100.0       # as paper
    finetune_epochs: 48
    finetune_lr: 1.0e-5
  cpu:
    <<: *common_cpu
    sdf_width: 64
    sdf_hidden: 2
    static_iterations: 300
    static_batch: 3
    static_inner_steps: 6
    static_inner_lr: 1.0e-4
    static_outer_lr: 1.0e-3
    meta_epochs: 1.0         # 1,800 training frames: one epoch is about 2x smoke's 10 in Alg. 2 iterations
    inner_steps: 2
    inner_unit: passes
    inner_lr: 1.0e-5
    outer_lr: 1.0e-5
    hyper_hidden: 32
    hyper_layers: 2
    pose_features: 6
    pose_lr: 1.0e-4
    hyper_reg: 100.0
    finetune_lr: 1.0e-5

# The ablations: Alg. 2 with phi* = 0 (no static initialisation), beta 1e-5, alpha 1e-4, 100 epochs.
# Their depth and width are not given by the paper or the official code; the SDF's (5 x 256) is used.
# activation (MLP, PosEnc): relu (default) or softplus (IGR's, beta 100; smooth but slower).
# first_layer_fan_in (SIREN): all (SIREN's 1/n over point + pose, default) or point (the point's
# columns drawn with the bound of a 3-input SIREN, so the SDF can resolve hands and feet).
# geometric_init: IGR's sphere initialisation of the MLP / PosEnc networks (not SIREN).
# smoke: Alg. 2 with Adam as the outer optimiser moves each weight by about outer_lr per
# iteration, so from scratch it needs many short iterations (meta_batch frames per inner step).
ablation_paper: &ablation_paper
  <<: *common_paper
  sdf_width: 256
  sdf_hidden: 5
  meta_epochs: 100.0
  inner_lr: 1.0e-4
  outer_lr: 1.0e-5
  finetune_lr: 1.0e-4
ablation_official: &ablation_official
  <<: [*official_skinning, *ablation_paper]

mlp:
  paper: *ablation_paper
  official: *ablation_official
  smoke:
    <<: *common_smoke
    meta_points: surface   # from phi* = 0 its few epochs keep what no view saw (docs/methods/metaavatar.md)
    sdf_width: 64
    sdf_hidden: 2
    activation: softplus
    geometric_init: true
    meta_epochs: 25.0        # a quarter of the paper's count: the MLP's softplus epochs are the smoke suite's costliest
    meta_batch: 3
    inner_steps: 6
    inner_unit: steps      # 6 Adam steps in all: a pass over M (1-40) frames in batches of 3 is 7.2 steps on average
    inner_lr: 1.0e-4
    outer_lr: 2.0e-3
    finetune_epochs: 54    # the compute policy's ~17 s a subject
    finetune_lr: 1.0e-4
  cpu:
    <<: *common_cpu
    meta_points: surface   # as smoke
    sdf_width: 64
    sdf_hidden: 2
    activation: softplus
    geometric_init: true
    meta_epochs: 5.0   # 1,800 training frames: about smoke's Alg. 2 iterations
    meta_batch: 3
    inner_steps: 6
    inner_unit: steps
    inner_lr: 1.0e-4
    outer_lr: 2.0e-3
    finetune_epochs: 26   # the compute policy's ~50 s a subject
    finetune_lr: 1.0e-4

posenc:
  paper: *ablation_paper
  official: *ablation_official
  smoke:
    <<: *common_smoke
    meta_points: surface   # from phi* = 0 its few epochs keep what no view saw (docs/methods/metaavatar.md)
    sdf_width: 64
    sdf_hidden: 2
    activation: softplus
    geometric_init: true
    meta_epochs: 12.0
    meta_batch: 3
    inner_steps: 6
    inner_unit: steps      # 6 Adam steps in all: a pass over M (1-40) frames in batches of 3 is 7.2 steps on average
    inner_lr: 1.0e-4
    outer_lr: 2.0e-3
    finetune_epochs: 40    # the compute policy's ~16 s a subject (48 took 19.8 s)
    finetune_lr: 3.0e-4
  cpu:
    <<: *common_cpu
    meta_points: surface   # as smoke
    sdf_width: 64
    sdf_hidden: 2
    activation: softplus
    geometric_init: true
    meta_epochs: 1.0   # 1,800 training frames: about smoke's Alg. 2 iterations
    meta_batch: 3
    inner_steps: 6
    inner_unit: steps
    inner_lr: 1.0e-4
    outer_lr: 2.0e-3
    finetune_epochs: 21   # the compute policy's ~50 s a subject
    finetune_lr: 3.0e-4

siren:
  paper: *ablation_paper
  official: *ablation_official
  smoke:
    <<: *common_smoke
    meta_points: surface   # from phi* = 0 its few epochs keep what no view saw (docs/methods/metaavatar.md)
    sdf_width: 64
    sdf_hidden: 2
    meta_epochs: 50.0
    meta_batch: 2
    inner_steps: 3
    inner_unit: steps      # 3 Adam steps in all: a pass over M (1-40) frames in batches of 2 is 10.5 steps on average
    inner_lr: 5.0e-5
    outer_lr: 2.0e-4
    finetune_epochs: 48
    finetune_lr: 5.0e-5
    first_layer_fan_in: point   # deviation: the point's columns as in a 3-input SIREN (docs/methods/metaavatar.md)
  cpu:
    <<: *common_cpu
    meta_points: surface   # as smoke
    sdf_width: 64
    sdf_hidden: 2
    meta_epochs: 5.0   # 1,800 training frames: about smoke's Alg. 2 iterations
    meta_batch: 2
    inner_steps: 3
    inner_unit: steps
    inner_lr: 5.0e-5
    outer_lr: 2.0e-4
    finetune_lr: 5.0e-5
    first_layer_fan_in: point   # deviation: the point's columns as in a 3-input SIREN (docs/methods/metaavatar.md)
