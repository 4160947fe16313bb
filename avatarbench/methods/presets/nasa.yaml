# Hyperparameter presets of NASA (Deng et al., ECCV 2020), trained per subject / cloth type.
#
# `paper`: MetaAvatar's supplementary (Sec. 3.1): Adam 1e-4, 200k iterations, batches of 12
# frames, each with 1024 points uniform in the box and 1024 near the surface, and 2048 more on the
# surface for the part (weight) term; where the text is silent, the official code's flags
# (tensorflow_graphics/projects/nasa/lib/utils.py:38-98): the D (deformable) variant
# (--use_joint --projection), soft-max blending with constant 5 (--soft_blend), 960 hidden units
# over 24 parts (40 per part network, --total_dim), label_w 0.5, minimal_w 0.05; 100k uniform and
# 100k near-surface points per frame (lib/datasets.py:31-32), the part-term points drawn from the
# mesh's vertices (lib/models.py:68-79); extraction refined to 256^3 from 32^3 (mise.MISE(32, 3,
# 0.5), utils.py:114) in a box 1.1 times the ground-truth mesh's (utils.py:111-126), which a test
# query does not give: here the query's posed body box grown by the clothing's reach in fitting
# (box_margin_m). Not given anywhere: the spread of the near-surface points (0.01 m here) and the
# box of the uniform points (the mesh's bounding box scaled by 1.1, as the official extraction's).
# Not run on CPU: about 10 h on a V100 (supplementary Sec. 6).
#
# `cpu`: the `metaavatar-cpu` suite on the default data (13,348-vertex meshes) on 2 cores:
# `smoke`'s step, 20k + 20k pooled points per frame, the paper's-scale near-surface noise of
# 0.01 m, and the compute policy's fitting time (docs/metrics.md, "Compute policy": every learned
# method of the suite about 50 s a subject): 600 steps took 40.3 s on subject10's 102 frames
# (2026-12-23, AMD EPYC, 2 cores); in `metaavatar-cpu` (2026-12-24) 740 steps gave a median of
# 32.2 s over the four subjects (28-40 s), 0.79x the learned rows' median, outside the policy's
# band, so 900.
# `smoke`: the smoke suite: 2 frames per step, 256 + 256 points and 256 part-term points, 500
# steps at lr 5e-3 (50x the paper's, so that so few steps move the weights); 500 for the smoke
# suite's ~17 s a subject (400 took 12.9 s, 540 18.5 s). Measured on the tiny
# data's coat subject (extrapolation IoU; the unclothed body's is 0.82): 0.66-0.67 as set here,
# 0.67-0.71 with 800 steps, 0.51-0.58 with 800 steps of half the points, 0.58-0.67 with 400 steps
# of 4 frames at 3e-3, 0.37-0.42 with max blending. 4096 + 4096 pooled points per frame and
# near-surface noise of 0.02 m (wider, so few points still cover the band around the surface), a
# 49^3 grid refined from 13^3 (65^3 gave the same IoU). Numbers from `smoke` check that the
# pipeline learns, not a reproduction. torch's thread count is the harness's (its own default, or
# the CPUs a Ray / Slurm worker asked for).
#
# Keys:
#   variant            deformable (NASA's "D": the root joint in every part's frame, projected to 4
#                      values per part, is fed to each part network) or rigid ("R": the point alone)
#   blend, soft_blend  softmax (sum_p softmax(k o)_p o_p with k = soft_blend) or max over the parts
#   width              hidden width of each part network (official total_dim / n_parts = 960 / 24)
#   steps, batch, lr   Adam steps, frames per step, learning rate
#   n_uniform, n_near  labelled points per frame and step, uniform in the box / near the surface
#   n_label            part-term points per frame and step (official sample_vert)
#   pool_uniform, pool_near   labelled points computed once per frame in `fit` (official 100k each)
#   near_sigma_m       std (metres) of the Gaussian offsets of the near-surface points
#   box_scale          the uniform points' box: the posed clothed mesh's bounding box scaled by it
#   label_points       vertices (default, the official loader: the mesh's vertices) or surface
#                      (area-uniform samples, pool_label per frame, labelled by their nearest
#                      triangle corner: the supplementary's wording "sampled on the surface")
#   label_weight, minimal_weight   weights of the part term and of the small-parts term
#   box_margin_m       extraction box: the query's posed body box, grown by how far the fitting
#                      frames' clothing reached past their bodies, plus this margin
# The extraction grid (spacing, components, coarse to fine) is the suite's `extraction:`, the same
# for every implicit-surface method (docs/metrics.md, "Extraction").
nasa:
  smoke:
    variant: deformable
    blend: softmax
    soft_blend: 5.0
    width: 40
    steps: 500
    batch: 2
    lr: 5.0e-3
    n_uniform: 256
    n_near: 256
    n_label: 256
    pool_uniform: 4096
    pool_near: 4096
    near_sigma_m: 0.02
    box_scale: 1.1
    label_points: vertices
    label_weight: 0.5
    minimal_weight: 0.05
    box_margin_m: 0.03
  cpu:
    variant: deformable
    blend: softmax
    soft_blend: 5.0
    width: 40
    steps: 900
    batch: 2
    lr: 5.0e-3
    n_uniform: 256
    n_near: 256
    n_label: 256
    pool_uniform: 20000
    pool_near: 20000
    near_sigma_m: 0.01
    box_scale: 1.1
    label_points: vertices
    label_weight: 0.5
    minimal_weight: 0.05
    box_margin_m: 0.03
  paper:
    variant: deformable
    blend: softmax
    soft_blend: 5.0
    width: 40
    steps: 200000
    batch: 12
    lr: 1.0e-4
    n_uniform: 1024
    n_near: 1024
    n_label: 2048
    pool_uniform: 100000
    pool_near: 100000
    near_sigma_m: 0.01
    box_scale: 1.1
    label_points: vertices
    label_weight: 0.5
    minimal_weight: 0.05
    box_margin_m: 0.03
