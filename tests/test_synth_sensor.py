"""The camera sensor model (intertrack.synth.sensor)."""

import dataclasses

import numpy as np
import pytest

from intertrack.synth.sensor import SensorModel, linear_to_srgb, srgb_to_linear, standard_normal


def _image(seed=0, h=90, w=120):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_identity_settings_give_identity():
    x = np.stack([np.arange(256, dtype=np.uint8)] * 3, -1)[None].repeat(4, 0)
    assert np.array_equal(SensorModel.identity().apply(x, np.random.default_rng(0)), x)
    img = _image()
    assert np.array_equal(SensorModel().apply(img, np.random.default_rng(1)), img)
    # JPEG alone at high quality is close to identity on a smooth image
    yy, xx = np.mgrid[0:90, 0:120]
    smooth = np.stack([xx * 2, yy * 2, xx + yy], -1).astype(np.uint8)
    out = SensorModel(jpeg_quality=95).apply(smooth, np.random.default_rng(0))
    assert np.abs(out.astype(int) - smooth).mean() < 1.5


def test_srgb_roundtrip():
    v = np.linspace(0, 1, 1001)
    np.testing.assert_allclose(linear_to_srgb(srgb_to_linear(v)), v, atol=1e-12)


def test_shot_noise_grows_with_signal():
    """Noise variance in linear light is signal / full_well + read^2."""
    m = SensorModel(full_well=200.0, read_sigma=0.002)
    rng = np.random.default_rng(0)
    variances, signals = [], []
    for level in (40, 120, 230):
        img = np.full((200, 200, 3), level, np.uint8)
        out = m.apply(img, rng)
        lin = srgb_to_linear(out / 255.0)
        signals.append(srgb_to_linear(level / 255.0))
        variances.append(lin.var())
    assert variances[0] < variances[1] < variances[2]
    expected = np.array(signals) / 200.0 + 0.002**2
    np.testing.assert_allclose(variances, expected, rtol=0.15)


def test_deterministic_per_rng_state_and_varies_per_frame():
    m = SensorModel.random(np.random.default_rng(4))
    img = _image(3)
    a = m.apply(img, np.random.default_rng(9))
    b = m.apply(img, np.random.default_rng(9))
    rng = np.random.default_rng(9)
    c1, c2 = m.apply(img, rng), m.apply(img, rng)
    assert np.array_equal(a, b) and np.array_equal(a, c1) and not np.array_equal(c1, c2)
    assert SensorModel.random(np.random.default_rng(4)) == m


def test_random_settings_in_range_and_effects():
    rng = np.random.default_rng(0)
    ms = [SensorModel.random(rng) for _ in range(200)]
    assert all(75 <= m.jpeg_quality <= 95 and 0 <= m.blur_sigma <= 1 and 0 <= m.vignetting <= 0.3 for m in ms)
    assert all(abs(np.mean(m.wb_gains) - 1) < 1e-9 and 0.75 <= m.exposure <= 1.3 for m in ms)
    grey = np.full((60, 80, 3), 128, np.uint8)
    # vignetting darkens the corners, exposure scales, white balance tints
    out = SensorModel(vignetting=0.3).apply(grey, rng)
    assert out[0, 0].mean() < out[30, 40].mean() - 10
    assert SensorModel(exposure=1.3).apply(grey, rng).mean() > 140
    warm = SensorModel(wb_gains=(1.1, 1.0, 0.9)).apply(grey, rng)
    assert warm[..., 0].mean() > 128 > warm[..., 2].mean()
    # blur smooths an edge
    edge = np.zeros((20, 20, 3), np.uint8)
    edge[:, 10:] = 255
    blurred = SensorModel(blur_sigma=1.0).apply(edge, rng)
    assert 0 < blurred[5, 9, 0] < 255 and 0 < blurred[5, 10, 0] < 255
    with pytest.raises(ValueError):
        SensorModel().apply(grey[..., 0], rng)


def test_standard_normal_moments():
    z = standard_normal(np.random.default_rng(0), (400, 500))
    assert z.dtype == np.float32 and abs(z.mean()) < 0.01 and abs(z.std() - 1) < 0.01
    assert dataclasses.is_dataclass(SensorModel)


def test_apply_is_the_documented_chain_step_by_step():
    """apply() against the module doc's chain written out naively in float64 (same noise draws):
    exposure and vignetting, blur, shot and read noise, white balance, clipping, sRGB encoding."""
    from scipy import ndimage

    m = dataclasses.replace(SensorModel.random(np.random.default_rng(2)), jpeg_quality=None)
    img = _image(5)
    h, w = img.shape[:2]
    got = m.apply(img, np.random.default_rng(3))
    lin = srgb_to_linear(img / 255.0)
    y = (np.arange(h) - (h - 1) / 2) / ((h - 1) / 2)
    x = (np.arange(w) - (w - 1) / 2) / ((w - 1) / 2)
    lin = lin * m.exposure * (1 - m.vignetting * (x[None] ** 2 + y[:, None] ** 2) / 2)[..., None]
    lin = ndimage.gaussian_filter(lin, (m.blur_sigma, m.blur_sigma, 0), mode="nearest", truncate=3.0)
    noise = standard_normal(np.random.default_rng(3), lin.shape).astype(np.float64)
    lin = lin + np.sqrt(np.clip(lin, 0, None) / m.full_well + m.read_sigma**2) * noise
    ref = np.round(linear_to_srgb(np.clip(lin * np.asarray(m.wb_gains), 0, 1)) * 255).astype(int)
    diff = np.abs(got.astype(int) - ref)
    assert diff.max() <= 1 and (diff == 0).mean() > 0.99, (diff.max(), (diff == 0).mean())
