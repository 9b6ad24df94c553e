"""Augmentation transforms, each on its contract."""

from __future__ import annotations

import numpy as np
import pytest

from stereorisk.augment import Augment, adjust_colour


def _sample(h=120, w=200, seed=0):
    rng = np.random.default_rng(seed)
    disp = rng.uniform(0, 50, (h, w)).astype(np.float32)
    valid = rng.random((h, w)) < 0.3  # sparse, KITTI-like
    disp[~valid] = 0
    return {"left": rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
            "right": rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
            "disp": disp, "valid": valid, "noc": valid & (rng.random((h, w)) < 0.5), "name": "x"}


def test_colour_identity_and_hand_computed_cases() -> None:
    img = np.random.default_rng(1).integers(0, 256, (8, 9, 3), dtype=np.uint8)
    np.testing.assert_array_equal(adjust_colour(img, 1.0, 1.0, 1.0, 0.0), img)
    np.testing.assert_array_equal(adjust_colour(img, 0.5, 1.0, 1.0, 0.0), np.round(img * 0.5).astype(np.uint8))
    grey = adjust_colour(img, 1.0, 1.0, 0.0, 0.0)
    assert (np.ptp(grey.astype(int), axis=2) <= 1).all()  # saturation 0: grey
    flat = adjust_colour(img, 1.0, 0.0, 1.0, 0.0)  # contrast 0: the mean grey level everywhere
    assert np.ptp(flat.astype(int)) <= 1
    red = np.zeros((1, 1, 3), np.uint8)
    red[..., 0] = 255
    np.testing.assert_array_equal(adjust_colour(red, 1, 1, 1, 1 / 3), [[[0, 255, 0]]])  # 120 degrees


def test_colour_is_shared_or_independent_per_view_and_leaves_gt_alone() -> None:
    s = _sample()
    s["right"] = s["left"].copy()
    out = Augment(crop=None, occlusion=False, asymmetric_prob=1.0)(s, np.random.default_rng(0))
    assert not np.array_equal(out["left"], out["right"])  # the same image, different factors
    np.testing.assert_array_equal(out["disp"], s["disp"])
    np.testing.assert_array_equal(out["valid"], s["valid"])
    same = Augment(crop=None, occlusion=False, asymmetric_prob=0.0)(s, np.random.default_rng(0))
    np.testing.assert_array_equal(same["left"], same["right"])  # one jitter for both views
    assert not np.array_equal(same["left"], s["left"])
    # the default: independent jitters in about 20 % of samples (RAFT-Stereo's probability)
    aug = Augment(crop=None, occlusion=False)
    outs = [aug(s, np.random.default_rng(k)) for k in range(200)]
    differ = [not np.array_equal(o["left"], o["right"]) for o in outs]
    assert 0.1 < np.mean(differ) < 0.3


def test_factor_ranges_follow_the_paper() -> None:
    a = Augment()
    assert (a.brightness, a.contrast, a.saturation, a.hue) == ((0.6, 1.4), (0.6, 1.4), (0.0, 1.4), (-0.16, 0.16))
    assert a.crop == (320, 736) and a.occlusion_size == (50, 100)


def test_occlusion_right_only_mean_colour_and_counts() -> None:
    s = _sample(300, 400)
    aug = Augment(crop=None, colour=False)
    counts = []
    rng = np.random.default_rng(5)
    for _ in range(600):
        out = aug(s, rng)
        np.testing.assert_array_equal(out["left"], s["left"])
        changed = (out["right"] != s["right"]).any(-1)
        mean = np.round(s["right"].reshape(-1, 3).mean(0)).astype(np.uint8)
        assert (out["right"][changed] == mean).all()
        counts.append(changed.any())
    p_none = 1 - np.mean(counts)
    assert abs(p_none - 0.5) < 0.07  # P(0 rectangles) = 0.5


def test_occlusion_rectangle_sizes() -> None:
    """One rectangle on a ramp image: its bounding box has sides in [50, 100] (or is clipped)."""
    aug = Augment(crop=None, colour=False, occlusion_counts=(0, 1, 0, 0))
    ramp = (np.arange(400 * 400 * 3).reshape(400, 400, 3) % 251).astype(np.uint8)
    rng = np.random.default_rng(2)
    for _ in range(50):
        mask = (aug.occlude(ramp, rng) != ramp).any(-1)
        ys, xs = np.nonzero(mask)
        hgt, wid = ys.max() - ys.min() + 1, xs.max() - xs.min() + 1
        assert hgt <= 100 and wid <= 100
        assert hgt >= 50 or ys.max() == 399  # shorter only where the image edge clips it
        assert wid >= 50 or xs.max() == 399


def test_crop_is_consistent_and_sparse_safe() -> None:
    s = _sample()
    h, w = s["disp"].shape
    ys, xs = np.mgrid[0:h, 0:w]
    s["left"][..., 0], s["left"][..., 1] = ys % 256, xs % 256  # encode coordinates in the image
    out = Augment(crop=(64, 96), colour=False, occlusion=False)(s, np.random.default_rng(3))
    y0, x0 = int(out["left"][0, 0, 0]), int(out["left"][0, 0, 1])
    for key in ("right", "disp", "valid", "noc"):
        np.testing.assert_array_equal(out[key], s[key][y0 : y0 + 64, x0 : x0 + 96])
    assert out["disp"].shape == (64, 96) and out["name"] == "x"
    assert (out["disp"][~out["valid"]] == 0).all()  # invalid pixels stay invalid, nothing interpolated


def test_crop_larger_than_image_is_an_error() -> None:
    with pytest.raises(ValueError, match="smaller than the crop"):
        Augment(crop=(256, 512))(_sample(), np.random.default_rng(0))
