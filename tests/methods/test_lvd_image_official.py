"""LVD's image variant as its official code builds it (issue 35, item 3): PIFu's hourglass
filter, the absolute clamp, the official training points and the official fit in render units."""
import numpy as np
import pytest
import torch

from avatarbench.methods.lvd_image import OFFICIAL_HALF_IMAGE_UNITS, LVDImage, LVDImageParameters
from avatarbench.methods.nn.hourglass import PIFuHourglass, StackedHourglass, _Hourglass, _ThreeConvBlock


def _zero_convs(module: torch.nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, torch.nn.Conv2d):
            torch.nn.init.zeros_(m.weight)


def test_a_three_conv_block_concatenates_half_quarter_quarter_and_adds_its_input():
    block = _ThreeConvBlock(32, 32)
    convs = [m for m in block.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size) for c in convs] == [
        (32, 16, (3, 3)), (16, 8, (3, 3)), (8, 8, (3, 3))]
    assert all(c.bias is None for c in convs)
    x = torch.rand(2, 32, 8, 8)
    _zero_convs(block)
    assert torch.equal(block(x), x)  # zero convolutions: the identity skip alone
    wider = _ThreeConvBlock(16, 32)
    assert wider(torch.rand(1, 16, 4, 4)).shape == (1, 32, 4, 4)
    with pytest.raises(ValueError, match="divisible by 4"):
        _ThreeConvBlock(8, 10)


def test_the_hourglass_averages_down_and_upsamples_bicubically():
    torch.manual_seed(0)
    x = torch.rand(1, 32, 8, 8)
    one = _Hourglass(1, 32, _ThreeConvBlock, averaging=True)
    _zero_convs(one)  # every block is then the identity: out = x + up(avg(x))
    up = torch.nn.functional.interpolate(torch.nn.functional.avg_pool2d(x, 2), scale_factor=2, mode="bicubic",
                                         align_corners=True)
    assert torch.allclose(one(x), x + up, atol=1e-6)
    # max pooling or nearest upsampling would give another answer on random input
    nearest = torch.nn.functional.interpolate(torch.nn.functional.max_pool2d(x, 2), scale_factor=2)
    assert not torch.allclose(one(x), x + nearest, atol=1e-3)
    two = _Hourglass(2, 32, _ThreeConvBlock, averaging=True)
    _zero_convs(two)
    low = torch.nn.functional.avg_pool2d(x, 2)
    inner = low + torch.nn.functional.interpolate(torch.nn.functional.avg_pool2d(low, 2), scale_factor=2,
                                                  mode="bicubic", align_corners=True)
    want = x + torch.nn.functional.interpolate(inner, scale_factor=2, mode="bicubic", align_corners=True)
    assert torch.allclose(two(x), want, atol=1e-6)


def test_the_official_filter_has_pifus_blocks_and_linear_outputs_for_every_stack():
    torch.manual_seed(0)
    paper_size = PIFuHourglass(4, 256, n_stacks=4, depth=2)
    # the stem's 3 blocks, and per stack: 7 in a depth-2 hourglass (3 per level + 1 innermost) and 1 after it
    assert sum(isinstance(m, _ThreeConvBlock) for m in paper_size.modules()) == 3 + 4 * 8
    assert paper_size.feature_size == 1024  # 4 x 256: the head reads 1024 + 3
    stem = paper_size.stem[0]
    assert (stem.in_channels, stem.out_channels, stem.kernel_size, stem.stride) == (4, 64, (7, 7), (2, 2))
    norms = [m for m in paper_size.modules() if isinstance(m, torch.nn.GroupNorm)]
    assert norms and all(n.num_groups == 32 for n in norms)
    weights = torch.cat([m.weight.detach().flatten() for m in paper_size.modules() if isinstance(m, torch.nn.Conv2d)])
    assert float(weights.std()) == pytest.approx(0.02, rel=0.02)  # the official N(0, 0.02) init
    assert all(float(m.bias.detach().abs().max()) == 0 for m in paper_size.modules()
               if isinstance(m, torch.nn.Conv2d) and m.bias is not None)

    small = PIFuHourglass(4, 32, n_stacks=3, depth=2)
    maps = small(torch.rand(2, 4, 32, 32))
    assert len(maps) == 3 and all(m.shape == (2, 32, 16, 16) for m in maps)
    assert all(float(m.detach().min()) < 0 < float(m.detach().max()) for m in maps)  # linear outputs, not ReLU'd
    ours = StackedHourglass(4, 32, n_stacks=3, depth=2)(torch.rand(2, 4, 32, 32))
    assert all(float(m.min()) >= 0 for m in ours)  # the default hourglass's outputs are
    with pytest.raises(ValueError, match="divisible by 8"):
        small(torch.rand(1, 4, 20, 20))
    with pytest.raises(ValueError, match="divisible by 16"):
        PIFuHourglass(4, 24)


def test_the_official_preset_translates_the_render_units():
    official = LVDImage.spec.presets["official"]
    p = LVDImageParameters(**official)
    half = OFFICIAL_HALF_IMAGE_UNITS
    assert p.network == "official" and (p.channels, p.n_stacks, p.depth, p.image_size) == (256, 4, 2, 256)
    assert p.clip_absolute == pytest.approx(30 / half) and p.uniform_extent == pytest.approx(130 / half)
    assert p.near_surface_sigma == pytest.approx(0.8 / half) and p.point_scale == pytest.approx(half / 50)
    assert round(p.points_per_scan * p.near_surface_share) == 1200 and p.points_per_scan == 1700
    assert (p.batch, p.adam_beta1, p.epochs, p.decay_epochs) == (2, 0.5, 500, 500)
    assert (p.tolerance_m, p.max_iterations, p.official_fit_steps, p.official_shape_weight) == (0.0, 5, 500, 0.02)
    # an absolute clamp ignores the body's height; without one the clamp is a share of it
    heights = np.linspace(-0.7, 0.7, 101)
    assert p.clip_threshold(heights) == pytest.approx(30 / half)
    cpu = LVDImageParameters(**LVDImage.spec.presets["cpu"])
    assert cpu.clip_threshold(heights) == pytest.approx(0.18 * 0.98 * 1.4)
    with pytest.raises(ValueError, match="clip_absolute"):
        LVDImageParameters(**{**official, "clip_absolute": -1.0})
    with pytest.raises(ValueError, match="uniform_extent"):
        LVDImageParameters(**{**official, "uniform_extent": 2.5})
    with pytest.raises(ValueError, match="point_scale"):
        LVDImageParameters(**{**official, "point_scale": 0.0})


def test_the_official_fit_in_render_units_finds_a_scaled_body(body):
    from avatarbench.datasets.actions import action_poses
    from avatarbench.methods.body_fitting import fit_to_vertices_official, initial_params

    shape = torch.tensor([[0.4, 0.7, 0.5, 0.6, 0.5, 0.4]], dtype=torch.float64)
    rot, _ = action_poses("random_pose", 1, body.rest_joints(shape)[0].numpy(), phase=0.21)
    v = body.pose(shape, torch.as_tensor(rot), torch.tensor([[0.0, 0.9, 0.1]], dtype=torch.float64)).vertices[0].numpy()
    centre = v.mean(0)
    target = centre + 1.05 * (v - centre)
    start = np.linalg.norm(initial_params(body, centre).vertices - target, axis=1).mean()
    fit = fit_to_vertices_official(body, target, steps=300, shape_weight=0.02, unit_m=1.2 / OFFICIAL_HALF_IMAGE_UNITS,
                                   scale_init=90.0)
    error = np.linalg.norm(fit.vertices - target, axis=1).mean()
    assert error < 0.2 * start and error < 0.02  # metres
    with pytest.raises(ValueError, match="unit_m"):
        fit_to_vertices_official(body, target, steps=1, unit_m=0.0)
    with pytest.raises(ValueError, match="scale_init"):
        fit_to_vertices_official(body, target, steps=1, scale_init=-1.0)


# the official design at a size a CPU test trains in seconds
TINY_OFFICIAL_IMAGE = {"image_size": 32, "channels": 16, "n_stacks": 2, "depth": 2, "width": 32, "epochs": 3,
                       "decay_epochs": 1, "points_per_scan": 170, "spread_inits": 2, "uncertainty_samples": 2,
                       "fit_vertices_steps": 20, "official_fit_steps": 30, "augment_variants": 0}


@pytest.mark.slow
def test_the_official_preset_trains_descends_five_iterations_and_fits(tiny, data_dir):
    from avatarbench.benchmarks.runner import training_data
    from avatarbench.datasets.views import frame_with_views
    from avatarbench.methods.base import ImageQuery
    from avatarbench.methods.observations import observe
    from avatarbench.testing import check_method

    check_method(LVDImage, preset="official", data_dir=data_dir, overrides=TINY_OFFICIAL_IMAGE, max_frames=1)
    lvd = LVDImage(**{**LVDImage.spec.presets["official"], **TINY_OFFICIAL_IMAGE})
    lvd.prepare(training_data(tiny, LVDImage, 0))
    assert isinstance(lvd.encoder, PIFuHourglass) and lvd.field.point_scale == pytest.approx(2.048)
    assert np.isfinite(lvd.losses).all() and lvd.losses[-1] < lvd.losses[0]
    assert lvd.pose_prior is not None
    ref = next(tiny.frame_refs(tiny.test_subjects[0]))
    frame = observe(tiny.load(ref), LVDImage.spec, 0, test=True)
    view = (frame if frame.views else frame_with_views(frame)).views[0]
    out = lvd.predict(ImageQuery(view, tiny.body_model))
    assert out.trace.iterations == 5 and not out.trace.converged  # tolerance 0: a fixed 5 iterations
    assert set(out.stages) == {"forward", "body", "official"} == set(lvd.registration_stages)
    for mesh in out.stages.values():
        assert mesh.vertices.shape == frame.body.vertices.shape and np.isfinite(mesh.vertices).all()
