"""Augmentations: geometry shared by input and target, photometric / occlusion on the input only."""

from __future__ import annotations

import torch

from rbpose.aae.augment import AugmentConfig, BackgroundPool, augment_batch, random_occlusion_masks


def _views(b=16, s=64):
    v = torch.zeros(b, 4, s, s, dtype=torch.uint8)
    v[:, 0, 20:44, 16:40] = 200
    v[:, 1, 20:44, 16:40] = 50
    v[:, 2, 24:30, 20:36] = 255
    v[:, 3, 20:44, 16:40] = 255
    return v


def test_geometry_is_shared_and_photometry_is_input_only():
    g = torch.Generator().manual_seed(0)
    pool = BackgroundPool.noise(64, n=64)
    quiet = AugmentConfig(p_occlusion=0, p_dropout=0, brightness=0, contrast=(1, 1), gain=(1, 1), gain_per_channel=0,
                          hue_deg=0,
                          saturation=(1, 1), p_blur=0, noise_sigma=0)
    x, y = augment_batch(_views(), pool, quiet, g)
    obj = y.sum(1, keepdim=True) > 0.6  # on the (warped) object
    inner = -torch.nn.functional.max_pool2d(-obj.float(), 5, 1, 2) > 0.5  # 2 px away from its rim
    assert inner.sum() > 1000
    # without photometric jitter the input equals the target on the object: same warp applied to both
    assert torch.allclose(x[inner.expand_as(x)], y[inner.expand_as(y)], atol=0.02)
    # the target background stays black, the input gets a background
    assert y[~obj.expand_as(y)].mean() < 0.05 and x[~obj.expand_as(x)].mean() > 0.1
    # scale jitter: the object area varies from image to image
    areas = obj.flatten(1).sum(1).float()
    assert areas.max() / areas.min() > 1.2

    x2, y2 = augment_batch(_views(), pool, AugmentConfig(), torch.Generator().manual_seed(0))
    assert torch.allclose(y2, y)  # photometric settings change the input only...
    assert (x2 - x).abs().mean() > 0.02  # ...and they do change it
    assert 0 <= float(x2.min()) and float(x2.max()) <= 1


def test_occluders_respect_the_budget():
    g = torch.Generator().manual_seed(1)
    alpha = _views(64)[:, 3:4].float() / 255
    budget = torch.full((64,), 0.3)
    occ = random_occlusion_masks(alpha, budget, g, n_shapes=6)
    frac = (occ * alpha).flatten(1).sum(1) / alpha.flatten(1).sum(1)
    assert float(frac.max()) <= 0.3 + 1e-6
    assert float(frac.mean()) > 0.1  # occluders do land on the object


def test_input_colours_can_come_from_another_render_and_the_target_stays_the_view():
    quiet = AugmentConfig(p_occlusion=0, p_dropout=0, brightness=0, contrast=(1, 1), gain=(1, 1), gain_per_channel=0,
                          hue_deg=0, saturation=(1, 1), p_blur=0, noise_sigma=0)
    pool = BackgroundPool.noise(64, n=64)
    views = _views()
    lit = (views[:, :3].float() * 0.5).to(torch.uint8)  # the same silhouette, half as bright
    x0, y0 = augment_batch(views, pool, quiet, torch.Generator().manual_seed(3))
    x1, y1 = augment_batch(views, pool, quiet, torch.Generator().manual_seed(3), input_rgb=lit)
    assert torch.equal(y0, y1)  # the target is the codebook view, whatever lit the input
    obj = y0.sum(1, keepdim=True) > 0.6
    inner = (-torch.nn.functional.max_pool2d(-obj.float(), 5, 1, 2) > 0.5).expand_as(x0)
    assert torch.allclose(x1[inner], 0.5 * x0[inner], atol=0.02)  # warped alike, colours from input_rgb
    bg = (y0.sum(1, keepdim=True) == 0).expand_as(x0)
    assert bg.sum() > 1000 and torch.allclose(x1[bg], x0[bg])  # the same background
    import pytest

    with pytest.raises(ValueError, match="input_rgb"):
        augment_batch(views, pool, quiet, torch.Generator(), input_rgb=lit[:, :2])
