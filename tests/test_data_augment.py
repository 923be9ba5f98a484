"""Mask-realism and photometric augmentation (intertrack.data.augment)."""

import numpy as np
import pytest

from intertrack.data.augment import (
    augment_image,
    augment_masks,
    erode_dilate,
    jitter_boundary,
    jpeg_roundtrip_mask,
)


def _masks(h=120, w=160):
    yy, xx = np.mgrid[0:h, 0:w]
    human = ((yy - 60) / 45.0) ** 2 + ((xx - 70) / 25.0) ** 2 <= 1
    obj = (np.abs(yy - 70) < 15) & (np.abs(xx - 105) < 18) & ~human
    return human, obj


def test_erode_shrinks_dilate_grows():
    human, _ = _masks()
    for r in (1, 3, 5):
        grown, shrunk = erode_dilate(human, r), erode_dilate(human, -r)
        assert (grown >= human).all() and grown.sum() > human.sum()
        assert (shrunk <= human).all() and shrunk.sum() < human.sum()
    assert np.array_equal(erode_dilate(human, 0), human)
    # by about the radius: the ellipse's area grows by ~perimeter * r
    perim = human.sum() - erode_dilate(human, -1).sum()
    assert 2.0 * perim < erode_dilate(human, 3).sum() - human.sum() < 4.0 * perim


def test_strength_zero_is_identity():
    human, obj = _masks()
    h, o = augment_masks(human, obj, np.random.default_rng(0), strength=0.0)
    assert np.array_equal(h, human) and np.array_equal(o, obj)
    img = np.random.default_rng(1).integers(0, 256, (30, 40, 3), dtype=np.uint8)
    assert np.array_equal(augment_image(img, np.random.default_rng(0), strength=0.0), img)


def test_masks_disjoint_deterministic_and_changed():
    human, obj = _masks()
    changed = 0
    for seed in range(30):
        h, o = augment_masks(human, obj, np.random.default_rng(seed), strength=1.0)
        h2, o2 = augment_masks(human, obj, np.random.default_rng(seed), strength=1.0)
        assert h.dtype == bool and h.shape == human.shape
        assert np.array_equal(h, h2) and np.array_equal(o, o2)
        assert not (h & o).any()
        changed += not (np.array_equal(h, human) and np.array_equal(o, obj))
        # still the same masks, roughly (IoU)
        assert (h & human).sum() / max((h | human).sum(), 1) > 0.6
    assert changed >= 25
    # strong settings change more than mild ones, on average
    def err(s):
        return np.mean([(augment_masks(human, obj, np.random.default_rng(k), strength=s)[0] ^ human).sum() for k in range(20)])
    assert err(0.3) < err(1.5)


def test_masks_disjoint_even_if_given_overlapping():
    human, obj = _masks()
    obj = obj | (human & (np.arange(160) > 80)[None])
    h, o = augment_masks(human, obj, np.random.default_rng(0), strength=1.0)
    assert not (h & o).any()


def test_jitter_and_jpeg():
    human, obj = _masks()
    a, _b = jitter_boundary([human, obj], np.random.default_rng(0), amplitude=2.0)
    diff = a ^ human
    assert 0 < diff.sum() < 0.2 * human.sum()
    # changes only near the boundary
    from scipy import ndimage

    dist = ndimage.distance_transform_edt(~human) + ndimage.distance_transform_edt(human)
    assert dist[diff].max() < 12
    j = jpeg_roundtrip_mask(human, 75)
    assert j.dtype == bool and (j ^ human).sum() < 0.05 * human.sum()


def test_augment_image_deterministic_and_photometric():
    img = np.random.default_rng(0).integers(40, 200, (60, 80, 3), dtype=np.uint8)
    a = augment_image(img, np.random.default_rng(3))
    b = augment_image(img, np.random.default_rng(3))
    c = augment_image(img, np.random.default_rng(4))
    assert a.dtype == np.uint8 and a.shape == img.shape
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.abs(a.astype(int) - img).mean() > 1
    # blur every time smooths noise; never keeps it
    blurred = augment_image(img, np.random.default_rng(5), strength=1e-6, blur_p=1.0)
    sharp = augment_image(img, np.random.default_rng(5), strength=1e-6, blur_p=0.0)
    assert np.abs(np.diff(blurred.astype(int), axis=1)).mean() < 0.8 * np.abs(np.diff(sharp.astype(int), axis=1)).mean()
    with pytest.raises(ValueError):
        augment_image(img[..., 0], np.random.default_rng(0))
