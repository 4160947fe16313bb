# Hyperparameter presets of LVD (voxel variant, scan registration) and the no-correspondence
# baseline `chamfer-fit`.
#
# `paper`: the LVD supplementary: voxel input 128^3 read by an IF-Net backbone (channels 16, 32,
# 64, 128, 128 as IF-Net's), a 3-layer MLP with weight normalisation, Adam lr 1e-3 with batch 4
# for 500 epochs and 500 more with linear decay, targets clipped at 18% of the scan's vertical
# size. The MLP width, the number of training points per scan and their near-surface spread are
# not in the paper (512, 5000, half of them within sigma 0.05 of the surface here).
# Augmentation as the supplementary (Sec. 2: 6 versions of every scan, the original and 5 pose /
# shape variants) and the official loader (`data/voxels_SMPL.py`: each epoch a random version
# and a yaw in 60-degree steps, ground truth turned with the scan). The paper does not give its
# pose noise: 0.1 rad per axis-angle component of the 23 non-root parts (about 9 degrees per
# joint on average) makes each borrowed pose new while keeping it plausible: the paper pruned
# re-posed scans with contact artefacts by hand, and nothing is pruned here.
# `cpu`: the default registration suite on a 2-core CPU in about 3 hours (48^3 grid, narrower
# encoder and MLP, 256 points per scan, 40 + 20 epochs). `smoke`: the smoke suite (32^3, 20 + 10
# epochs): a check that the pipeline learns, not a reproduction. Neither augments: the
# synthetic test scans all face the camera (the pelvis turns at most 30 degrees; the
# lvd-registration-turned suite turns the data itself, training scans included), so 60-degree
# yaws teach orientations the data never tests, and a few CPU epochs cannot absorb the extra
# variety (measured on smoke, docs/methods/lvd.md#augmentation: LVD's forward joint error 10.3
# cm without augmentation, 26.8 with the yaws, 11.5 with one pose / shape variant).
#
# Keys:
#   grid_resolution, truncation, scan_half_size_m   the distance grid (`datasets.scan.distance_grid`)
#   encoder_channels, displacement                  IF-Net encoder blocks, neighbour offset (normalised)
#   width                                           hidden width of the displacement MLP
#   epochs, decay_epochs, batch, lr                 Adam; lr decays linearly to 0 over decay_epochs
#   points_per_scan, near_surface_share, near_surface_sigma    training points (normalised units)
#   clip_share                                      target clipping: share of the scan's vertical size
#   init, tolerance_m, max_iterations               inference: start (origin | random | rest), stop
#   fit                                             none | body | body+d (stages after the forward pass)
#   fit_vertices_steps, fit_scan_steps, fit_scan_points, displacement_steps   body fit (L-BFGS) and +D (Adam)
#   fit_target_weight                               optional, default 0 (not set in any preset): weight of a pull
#                                                   towards LVD's converged vertices in the Chamfer stage (that weight
#                                                   x their mean squared distance, added to the Chamfer loss). 0 is
#                                                   the paper's procedure (Sec. 5.3): the converged vertices only
#                                                   initialise the body fit, which then fits the scan alone, so LVD
#                                                   is compared with `chamfer-fit` as an initialisation. > 0 uses
#                                                   them as soft correspondences throughout, more than the paper does.
#   uncertainty_samples, uncertainty_sigma_m        Eq. 3: perturbed restarts around the result
#   spread_inits                                    random initialisations for the spread analysis
#   augment_variants                                pose / shape variants per training scan, scanned again
#                                                   (`datasets.augmentation`); each epoch a scan is seen in
#                                                   one drawn version (the original or a variant). 0: none
#   augment_pose_noise_rad                          a variant's pose: another training frame's plus this
#                                                   Gaussian noise (radians) on the non-root parts; its shape:
#                                                   moved towards another training subject's by t ~ U(0, 1)
#   augment_yaw_step_deg                            each epoch a scan and its ground truth turn together about
#                                                   the vertical axis by a random multiple of this step (must
#                                                   divide 360). 0: no yaw
# The three default to 0 (no augmentation) where a configuration leaves them out.
#   voxel_input                                     truncated-distance (default: the truncated distance grid of
#                                                   a fixed cube of half size scan_half_size_m) | squared-distance
#                                                   (the official code: the scan scaled to scan_height, 7 clamped
#                                                   channels of the squared distance over +-grid_extent)
#   scan_height, grid_extent                        squared-distance only (defaults 1.5, 0.8: the official values)
#   network                                         ifnet (default: the paper's IF-Net blocks and 3-layer MLP) |
#                                                   official (7 weight-normalised blocks of encoder_channels, the
#                                                   first strided, features at the point only; a 6-layer head of
#                                                   widths width, 4 x 2 width)
#   near_points_around                              scan (default: near points around scan points) | body (around
#                                                   the ground-truth body vertices, drawn without replacement,
#                                                   as the official loader)
#   uniform_extent                                  the uniform points' cube, +-this (default 1)
#   adam_beta1                                      Adam's beta1 (default 0.9, the paper's; the official code 0.5)
#   official_fit_steps, official_fit_lr             the "official" stage: the body fitted to the converged vertices
#                                                   as test_LVD_3Dscans.py:113-135 does (Adam at lr decaying linearly
#                                                   to 0 over the steps, mean L1 in the official normalised units, a
#                                                   scale, 1e-8 x a pose prior, 0.01 x the squared shape offset).
#                                                   0 steps (the default): no such stage
#   pose_prior_components                           that stage's pose prior: a Gaussian mixture of this many
#                                                   components (SMPLify's 8) fitted by EM to the training poses in
#                                                   prepare (SMPLify's own mixture is licence-bound)
#   official_shape_weight, clip_absolute            as lvd-image's below (defaults 0.01, the scan script's, and 0)
#
# `official`: LVD's official code (enriccorona/LVD) where it differs from the paper's text:
# models/LVD_voxels_SMPL.py:61 (network: hidden_dim 2048, 7 input channels, +-0.8), :87-94 and
# test_LVD_3Dscans.py:40-45, 84-96 (input), networks/LVD_voxels.py:17-38 (7 blocks of 32, 64, 96,
# 128, 128, 128, 128 channels; head 2048, 4 x 4096), data/voxels_SMPL.py:59-62, 84-92 (400 uniform
# points in +-0.8 and 1,800 around the body's vertices, sigma 0.05), :69-73 (augmentation),
# models/LVD_voxels_SMPL.py:153-164 (L1, targets clamped at 0.3 = 20% of the 1.5 height: clip_share 0.2
# of the scan's 1-99 percentile height here), options/train_options.py:16 (beta1 0.5), the README's
# voxel training command (README.md:105: lr 1e-3, batch 4, 50 + 50 epochs) and test_LVD_3Dscans.py:101-109 (inference
# from the origin for a fixed 10 iterations: tolerance 0). The official head reads 6,890 x 3
# outputs; here the body's 1,229 x 3. Scan fits and analyses as `paper`, plus the official fit
# of test_LVD_3Dscans.py:113-135 as the `official` stage (`cpu` has it too, beside its own
# fit). GPU only.

lvd:
  paper:
    grid_resolution: 128
    truncation: 0.1
    scan_half_size_m: 1.2
    encoder_channels: [16, 32, 64, 128, 128]
    displacement: 0.0722
    width: 512
    epochs: 500
    decay_epochs: 500
    batch: 4
    lr: 1.0e-3
    points_per_scan: 5000
    near_surface_share: 0.5
    near_surface_sigma: 0.05
    clip_share: 0.18
    init: origin
    tolerance_m: 0.001
    max_iterations: 20
    fit: body+d
    fit_vertices_steps: 500
    fit_scan_steps: 100
    fit_scan_points: 5000
    displacement_steps: 150
    uncertainty_samples: 16
    uncertainty_sigma_m: 0.05
    spread_inits: 1000
    augment_variants: 5
    augment_pose_noise_rad: 0.1
    augment_yaw_step_deg: 60.0
  official:
    voxel_input: squared-distance
    scan_height: 1.5
    grid_extent: 0.8
    grid_resolution: 128
    truncation: 0.1
    scan_half_size_m: 1.2
    network: official
    encoder_channels: [32, 64, 96, 128, 128, 128, 128]
    displacement: 0.0
    width: 2048
    epochs: 50
    decay_epochs: 50
    batch: 4
    lr: 1.0e-3
    adam_beta1: 0.5
    points_per_scan: 2200
    near_surface_share: 0.8181818181818182
    near_surface_sigma: 0.05
    near_points_around: body
    uniform_extent: 0.8
    clip_share: 0.2
    init: origin
    tolerance_m: 0.0
    max_iterations: 10
    fit: body+d
    fit_vertices_steps: 500
    fit_scan_steps: 100
    fit_scan_points: 5000
    displacement_steps: 150
    uncertainty_samples: 16
    uncertainty_sigma_m: 0.05
    spread_inits: 1000
    augment_variants: 5
    augment_pose_noise_rad: 0.1
    augment_yaw_step_deg: 60.0
    official_fit_steps: 500
    official_fit_lr: 0.1
    pose_prior_components: 8
  cpu:
    grid_resolution: 48
    truncation: 0.1
    scan_half_size_m: 1.2
    encoder_channels: [16, 32, 64, 64]
    displacement: 0.0722
    width: 256
    epochs: 40
    decay_epochs: 20
    batch: 4
    lr: 1.0e-3
    points_per_scan: 256
    near_surface_share: 0.5
    near_surface_sigma: 0.05
    clip_share: 0.18
    init: origin
    tolerance_m: 0.001
    max_iterations: 20
    fit: body+d
    fit_vertices_steps: 500
    fit_scan_steps: 60
    fit_scan_points: 3000
    displacement_steps: 100
    uncertainty_samples: 8
    uncertainty_sigma_m: 0.05
    spread_inits: 32
    augment_variants: 0
    augment_pose_noise_rad: 0.0
    augment_yaw_step_deg: 0.0
    official_fit_steps: 500
    official_fit_lr: 0.1
    pose_prior_components: 8
  smoke:
    grid_resolution: 32
    truncation: 0.1
    scan_half_size_m: 1.2
    encoder_channels: [8, 16, 32, 32]
    displacement: 0.0722
    width: 256
    epochs: 20
    decay_epochs: 10
    batch: 4
    lr: 1.0e-3
    points_per_scan: 256
    near_surface_share: 0.5
    near_surface_sigma: 0.05
    clip_share: 0.18
    init: origin
    tolerance_m: 0.001
    max_iterations: 20
    fit: body+d
    fit_vertices_steps: 300
    fit_scan_steps: 40
    fit_scan_points: 2000
    displacement_steps: 60
    uncertainty_samples: 4
    uncertainty_sigma_m: 0.05
    spread_inits: 8
    augment_variants: 0
    augment_pose_noise_rad: 0.0
    augment_yaw_step_deg: 0.0

chamfer-fit:
  paper:
    fit_scan_steps: 300
    fit_scan_points: 5000
    displacement_steps: 150
  cpu:
    fit_scan_steps: 150
    fit_scan_points: 3000
    displacement_steps: 100
  smoke:
    fit_scan_steps: 80
    fit_scan_points: 2000
    displacement_steps: 60

# LVD's image variant (`lvd-image`). `paper`: the supplementary's 256 x 256 input, a stacked
# hourglass of 4 stacks with group norm and 256 channels (features 128 x 128, F = 1024), the
# 3-layer weight-normalised MLP, Adam 1e-3, batch 4, 500 + 500 epochs, 5 pose / shape variants
# of every training frame (6 versions, as the supplementary). `cpu`: sized down for a 2-core CPU
# (64 x 64 input, 2 stacks of 32 channels, 20 + 8 epochs over 4 views of every training frame;
# training took about 77 min), long enough for LVD to tie the parameter regressor on the frontal
# view and beat it on the average of the four views (`fitting` data); the loss still fell about
# 3% per epoch at the end: it is not trained to convergence. `smoke`: a check that the pipeline
# learns. `cpu` and `smoke` have no variants (as lvd's: the CPU epochs are too few for them).
#   image_size                 input side (the harness renders 256; area-averaged down)
#   channels, n_stacks, depth  hourglass width, stacks, levels per hourglass
#   fit                        none | body (the body model fitted to the converged vertices)
#   augment_variants, augment_pose_noise_rad   as lvd's; the variants are rendered from as many
#                              yaws as the frames. There is no yaw key: the yaw augmentation is
#                              the several training views of every frame (drawn from all sides)
#   network                    hourglass (default: residual blocks, max pooling, nearest upsampling,
#                              group-normed ReLU outputs) | official (PIFu's HGFilter as the official
#                              code builds it: three-conv blocks, average pooling, bicubic upsampling,
#                              linear outputs, N(0, 0.02) conv init; `nn.hourglass.PIFuHourglass`)
#   point_scale                the point's coordinates enter the MLP times this (default 1)
#   clip_absolute              targets clamped at this value (normalised units) instead of clip_share of
#                              the body's height; 0 (the default): clip_share
#   official_shape_weight      the official stage's weight of the squared shape offset (default 0.01, the
#                              scan script's; the image script's 0.02)
# the other keys as lvd's. The official stage's distances are in the official render units: 1 /
# 102.4 of the half image (`lvd_image.OFFICIAL_HALF_IMAGE_UNITS`), its scale starts at 90.
#
# `official`: the official code (enriccorona/LVD ac3f535) where it differs from the paper's text,
# in the view's normalised frame, where the image spans +-1 and the official +-102.4 units
# (networks/LVD_images.py:30): networks/LVD_images.py:16-20 (HGFilter(4, 2, 4 channels, 256,
# 'group', 'no_down', linear outputs); the 3-layer weight-normalised head 1027, 512, 512),
# :33 (points / 50: point_scale 102.4 / 50), data/images_SMPL.py:45-49, 97-106 (500 uniform points
# in +-130 units and 1,200 around distinct body vertices with sigma 0.8 units: 1,700 points,
# share 12 / 17, sigma 0.8 / 102.4, extent 130 / 102.4), models/LVD_images_wmask_SMPL.py:182-190
# (L1 on targets clamped at 30 units: clip_absolute 30 / 102.4), options/train_options.py:16
# (beta1 0.5), the README's image command (README.md:99: lr 1e-3, batch 2, 500 + 500 epochs),
# test_LVD_images.py:75-83 (5 iterations from the origin) and :88-111 (the official fit, shape
# weight 0.02). The projection stays the views' pinhole camera (the official renders are
# orthographic; these views are not). GPU only.
lvd-image:
  paper:
    image_size: 256
    channels: 256
    n_stacks: 4
    depth: 2
    width: 512
    epochs: 500
    decay_epochs: 500
    batch: 4
    lr: 1.0e-3
    points_per_scan: 5000
    near_surface_share: 0.5
    near_surface_sigma: 0.05
    clip_share: 0.18
    init: origin
    tolerance_m: 0.001
    max_iterations: 20
    fit: body
    fit_vertices_steps: 500
    uncertainty_samples: 16
    uncertainty_sigma_m: 0.05
    spread_inits: 1000
    augment_variants: 5
    augment_pose_noise_rad: 0.1
  official:
    image_size: 256
    network: official
    channels: 256
    n_stacks: 4
    depth: 2
    width: 512
    point_scale: 2.048
    epochs: 500
    decay_epochs: 500
    batch: 2
    lr: 1.0e-3
    adam_beta1: 0.5
    points_per_scan: 1700
    near_surface_share: 0.7058823529411765
    near_surface_sigma: 0.0078125
    near_points_around: body
    uniform_extent: 1.26953125
    clip_share: 0.18
    clip_absolute: 0.29296875
    init: origin
    tolerance_m: 0.0
    max_iterations: 5
    fit: body
    fit_vertices_steps: 500
    uncertainty_samples: 16
    uncertainty_sigma_m: 0.05
    spread_inits: 1000
    augment_variants: 5
    augment_pose_noise_rad: 0.1
    official_fit_steps: 500
    official_fit_lr: 0.1
    official_shape_weight: 0.02
    pose_prior_components: 8
  cpu:
    image_size: 64
    channels: 32
    n_stacks: 2
    depth: 3
    width: 256
    epochs: 20
    decay_epochs: 8
    batch: 4
    lr: 1.0e-3
    points_per_scan: 256
    near_surface_share: 0.5
    near_surface_sigma: 0.05
    clip_share: 0.18
    init: origin
    tolerance_m: 0.001
    max_iterations: 20
    fit: body
    fit_vertices_steps: 300
    uncertainty_samples: 8
    uncertainty_sigma_m: 0.05
    spread_inits: 32
    augment_variants: 0
    augment_pose_noise_rad: 0.0
    official_fit_steps: 500
    official_fit_lr: 0.1
    official_shape_weight: 0.02
    pose_prior_components: 8
  smoke:
    image_size: 32
    channels: 16
    n_stacks: 1
    depth: 2
    width: 128
    epochs: 10
    decay_epochs: 5
    batch: 4
    lr: 1.0e-3
    points_per_scan: 128
    near_surface_share: 0.5
    near_surface_sigma: 0.05
    clip_share: 0.18
    init: origin
    tolerance_m: 0.001
    max_iterations: 20
    fit: body
    fit_vertices_steps: 100
    uncertainty_samples: 4
    uncertainty_sigma_m: 0.05
    spread_inits: 8
    augment_variants: 0

# `param-regressor`, LVD's ResNet baseline. `paper`: ResNet-18's stages (the paper uses a
# pre-trained ResNet-18; nothing is downloaded here, so it trains from scratch) and LVD's
# schedule. `cpu` and `smoke`: narrower, fewer epochs, the same images and variants as
# lvd-image's presets.
#   image_size, channels, blocks_per_stage    input side and ResNet stages
#   epochs, decay_epochs, batch, lr           Adam, constant then linear decay
#   augment_variants, augment_pose_noise_rad  as lvd-image's (yaws: the several views per frame)
param-regressor:
  paper:
    image_size: 256
    channels: [64, 128, 256, 512]
    blocks_per_stage: 2
    epochs: 500
    decay_epochs: 500
    batch: 4
    lr: 1.0e-3
    augment_variants: 5
    augment_pose_noise_rad: 0.1
  cpu:
    image_size: 64
    channels: [32, 64, 128, 128]
    blocks_per_stage: 1
    epochs: 24
    decay_epochs: 12
    batch: 16
    lr: 1.0e-3
    augment_variants: 0
    augment_pose_noise_rad: 0.0
  smoke:
    image_size: 32
    channels: [16, 32, 32]
    blocks_per_stage: 1
    epochs: 10
    decay_epochs: 5
    batch: 8
    lr: 1.0e-3
    augment_variants: 0
