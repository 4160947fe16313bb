# Hyperparameter presets of LEAP (Mihajlovic et al., CVPR 2021) with MetaAvatar's one-hot cloth
# type (MetaAvatar supplementary Sec. 3.2).
#
# `paper`: the supplementary's schedule for LEAP on CAPE (Adam 1e-4, batch 30, about 300k
# iterations; 2048 uniform + 2048 near-surface points a step) and, where it is silent, the official
# code (neuralbodies/leap): skinning networks 200 wide with 100-d PointNet codes and an 80-d
# transform code, trained for the configs' max_iterations (500k) at Adam 1e-4, batch 30
# (configurations/{fwd,inv}_lbs.yml, train_leap.py:45); shape code 100 (PointNet 128 wide),
# structure code 6 per bone, local feature 120, occupancy decoder 256 wide
# (configurations/leap_model.yml). The official occupancy step takes 2048 posed and 2048 canonical
# points, each half uniform in the box padded by 10 % and half on the surface with sigma 1 cm
# (datasets/amass.py:94-158); that is the text's 2048 uniform + 2048 near-surface in all, though
# the text says "in the canonical space". Every training vertex of the body feeds the PointNets.
# The paper trains LEAP once on all training and fine-tuning data (two days on a V100); here
# prepare trains on the training subjects and fit continues on the subject's frames: fit_steps,
# fit_batch and fit_lr are not in the paper or code (2000 steps of the same optimiser settings).
#
# `cpu`: the `metaavatar-cpu` suite on the default data (10 training subjects, 13,348-vertex
# meshes) on a 2-core CPU, aiming at prepare about 10 minutes and predict about 1 s a frame (at the
# suite's 1.7 cm grid). Narrower networks, 512 body vertices for the PointNets, 200 training
# frames. Fitting follows the compute policy (docs/metrics.md, "Compute policy": every learned
# method of the suite about 50 s a subject): on subject10's 102 frames (2026-12-23, AMD EPYC, 2
# cores) 200 fit steps took 56.6 s and 125 took 51.4 s, about 43 s of which is labelling each
# frame's point pools. In `metaavatar-cpu` (2026-12-24) 160 steps gave a median of 51.8 s over
# the four subjects, 1.27x the learned rows' median, outside the policy's band: labelling is
# about 0.32 s a frame (34 s of 106 frames) and a step 0.11 s, so 110.
#
# `smoke`: the smoke suite (about 30 s of CPU for prepare, a 16 s fit, about 0.5 s a frame): a
# check that the pipeline learns, not a reproduction. Learning rates are raised (1e-3 for the
# skinning networks and fitting, 3e-3 for the occupancy network: on the tiny data, 3e-3 gave IoU
# 0.78 against 0.75 at 1e-3 in the same 250 steps) so so few steps move the networks at all.
# `cpu` and `smoke` re-estimate the batch-norm statistics after training (bn_recalibration).
#
# Keys:
#   lbs_hidden, lbs_pn_dim, lbs_trans_dim   skinning networks: width, PointNet code, transform code
#   lbs_steps, lbs_batch, lbs_lr            their Adam steps, frames a step, learning rate
#   shape_dim, shape_hidden                 the shape code (PointNet of the canonical body) and width
#   structure_dim                           structure code per bone (24 bones)
#   feature_len, onet_hidden                per-point local feature, occupancy decoder width
#   occ_steps, occ_batch, occ_lr            occupancy network training in prepare (Adam)
#   n_posed, n_canonical                    points a frame a step, posed / canonical space
#   uniform_share, points_padding, surface_sigma   how they are drawn (official amass.py defaults)
#   pool_factor                             points drawn and labelled once per frame, x a step's
#                                           (each step draws its points from that pool)
#   encoder_points                          body vertices the PointNets read (null: all)
#   max_frames                              training frames prepare uses (null: all)
#   bn_recalibration                        batches that re-estimate the batch-norm statistics of the
#                                           trained networks (0: none, as the official code; their running
#                                           averages lag the weights after few steps at a high rate)
#   fit_steps, fit_batch, fit_lr            per-subject fine-tuning of the occupancy network
#   box_padding_m                           grid box: the posed body's box padded by this (metres);
#                                           the grid itself is the suite's `extraction:`
#   threshold                               occupancy level of the surface (official 0.5)
leap:
  paper:
    lbs_hidden: 200
    lbs_pn_dim: 100
    lbs_trans_dim: 80
    lbs_steps: 500000
    lbs_batch: 30
    lbs_lr: 1.0e-4
    shape_dim: 100
    shape_hidden: 128
    structure_dim: 6
    feature_len: 120
    onet_hidden: 256
    occ_steps: 300000
    occ_batch: 30
    occ_lr: 1.0e-4
    n_posed: 2048
    n_canonical: 2048
    uniform_share: 0.5
    points_padding: 0.1
    surface_sigma: 0.01
    pool_factor: 4
    encoder_points: null
    max_frames: null
    bn_recalibration: 0
    fit_steps: 2000
    fit_batch: 30
    fit_lr: 1.0e-4
    box_padding_m: 0.08
    threshold: 0.5
  cpu:
    lbs_hidden: 64
    lbs_pn_dim: 64
    lbs_trans_dim: 32
    lbs_steps: 1000
    lbs_batch: 8
    lbs_lr: 1.0e-3
    shape_dim: 64
    shape_hidden: 64
    structure_dim: 6
    feature_len: 48
    onet_hidden: 96
    occ_steps: 1500
    occ_batch: 8
    occ_lr: 1.0e-3
    n_posed: 512
    n_canonical: 512
    uniform_share: 0.5
    points_padding: 0.1
    surface_sigma: 0.01
    pool_factor: 4
    encoder_points: 512
    max_frames: 200
    bn_recalibration: 20
    fit_steps: 110
    fit_batch: 8
    fit_lr: 1.0e-3
    box_padding_m: 0.08
    threshold: 0.5
  smoke:
    lbs_hidden: 64
    lbs_pn_dim: 32
    lbs_trans_dim: 32
    lbs_steps: 120
    lbs_batch: 4
    lbs_lr: 1.0e-3
    shape_dim: 32
    shape_hidden: 32
    structure_dim: 6
    feature_len: 32
    onet_hidden: 64
    occ_steps: 250
    occ_batch: 4
    occ_lr: 3.0e-3
    n_posed: 512
    n_canonical: 512
    uniform_share: 0.5
    points_padding: 0.1
    surface_sigma: 0.01
    pool_factor: 4
    encoder_points: 256
    max_frames: null
    bn_recalibration: 20
    fit_steps: 320   # the smoke suite's ~16 s a subject (60 took 5.5 s, 200 11.1 s, 360 17.4-20.3 s)
    fit_batch: 4
    fit_lr: 1.0e-3
    box_padding_m: 0.08
    threshold: 0.5
