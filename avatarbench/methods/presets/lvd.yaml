# Hyperparameter presets of LVD (voxel variant, scan registration) and the no-correspondence
# baseline `chamfer-fit`.
#
# `paper`: the LVD supplementary: voxel input 128^3 read by an IF-Net backbone (channels 16, 32,
# 64, 128, 128 as IF-Net's), a 3-layer MLP with weight normalisation, Adam lr 1e-3 with batch 4
# for 500 epochs and 500 more with linear decay, targets clipped at 18% of the scan's vertical
# size. The MLP width, the number of training points per scan and their near-surface spread are
# not in the paper (512, 5000, half of them within sigma 0.05 of the surface here).
# `cpu`: the default registration suite on a 2-core CPU in about 3 hours (48^3 grid, narrower
# encoder and MLP, 256 points per scan, 40 + 20 epochs). `smoke`: the smoke suite (32^3, 20 + 10
# epochs, under a minute of training): a check that the pipeline learns, not a reproduction.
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
# 3-layer weight-normalised MLP, Adam 1e-3, batch 4, 500 + 500 epochs. `cpu`: sized down for
# a 2-core CPU (64 x 64 input, 2 stacks of 32 channels, 20 + 8 epochs over 4 views of every
# training frame: about 77 min of training), long enough for LVD to tie the parameter
# regressor on the frontal view and beat it on the average of the four views (`fitting`
# data); the loss still falls about 3% per epoch at the end: it is not trained to convergence.
# `smoke`: a check that the pipeline learns.
#   image_size                 input side (the harness renders 256; area-averaged down)
#   channels, n_stacks, depth  hourglass width, stacks, levels per hourglass
#   fit                        none | body (the body model fitted to the converged vertices)
# the other keys as lvd's.
lvd-image:
  paper:
    image_size: 256
    channels: 256
    n_stacks: 4
    depth: 4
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

# `param-regressor`, LVD's ResNet baseline. `paper`: ResNet-18's stages (the paper uses a
# pre-trained ResNet-18; nothing is downloaded here, so it trains from scratch) and LVD's
# schedule. `cpu` and `smoke`: narrower, fewer epochs, the same images as lvd-image's presets.
#   image_size, channels, blocks_per_stage    input side and ResNet stages
#   epochs, decay_epochs, batch, lr           Adam, constant then linear decay
param-regressor:
  paper:
    image_size: 256
    channels: [64, 128, 256, 512]
    blocks_per_stage: 2
    epochs: 500
    decay_epochs: 500
    batch: 4
    lr: 1.0e-3
  cpu:
    image_size: 64
    channels: [32, 64, 128, 128]
    blocks_per_stage: 1
    epochs: 24
    decay_epochs: 12
    batch: 16
    lr: 1.0e-3
  smoke:
    image_size: 32
    channels: [16, 32, 32]
    blocks_per_stage: 1
    epochs: 10
    decay_epochs: 5
    batch: 8
    lr: 1.0e-3
