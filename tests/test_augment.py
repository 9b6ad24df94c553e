"""Augmentation transforms, each on its contract."""

from __future__ import annotations

import numpy as np
import pytest

from stereorisk.train.augment import Augment, adjust_colour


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


def test_order_is_colour_then_occlusion_on_the_full_frame_then_crop() -> None:
    """The paper's (RAFT-Stereo's) order: occluders are placed on the full right image, so they may fall
    outside the crop, and their fill is the mean of the *jittered full* image, not of the crop."""
    h, w = 300, 400
    ys, xs = np.mgrid[0:h, 0:w]
    s = _sample(h, w)
    s["disp"] = (ys * 1000 + xs).astype(np.float32)  # coordinates, to locate the crop (exact in fp32)
    right = np.zeros((h, w, 3), np.uint8)
    right[:, : w // 2] = 200  # bright half clips under brightness 1.5; dark half is 40
    right[:, w // 2 :] = 40
    s["right"] = right
    # brightness 1.5 only (contrast, saturation 1, hue 0): the jitter is clip(1.5 x) per pixel
    aug = Augment(crop=(64, 96), brightness=(1.5, 1.5), contrast=(1.0, 1.0), saturation=(1.0, 1.0),
                  hue=(0.0, 0.0), occlusion_counts=(0, 0, 0, 1))
    jittered = np.clip(np.round(right.astype(np.float64) * 1.5), 0, 255)
    fill = np.round(jittered.reshape(-1, 3).mean(0))  # (255 + 60) / 2 = 157.5 -> 158
    assert fill[0] == 158 and fill[0] != np.round(1.5 * right.mean())  # jitter-then-fill differs from fill-then-jitter
    clean = hit = 0
    for seed in range(60):
        out = aug(s, np.random.default_rng(seed))
        y0, x0 = divmod(int(out["disp"][0, 0]), 1000)
        expect = jittered[y0 : y0 + 64, x0 : x0 + 96]
        changed = (out["right"] != expect).any(-1)
        assert (out["right"][changed] == fill).all()  # fill: the jittered full image's mean colour
        clean += not changed.any()
        hit += changed.any()
    # three 50-100 px rectangles in a 300x400 frame miss a 64x96 crop often; a crop-first transform
    # would always put them inside it
    assert clean >= 5 and hit >= 5


# --- the zero-shot additions (issue 34) ------------------------------------------------------

def test_gamma_is_the_power_law_computed_by_hand() -> None:
    img = np.arange(256, dtype=np.uint8).reshape(16, 16, 1).repeat(3, axis=2)
    want = np.round(255.0 * (np.arange(256) / 255.0) ** 1.5).astype(np.uint8).reshape(16, 16, 1).repeat(3, axis=2)
    np.testing.assert_array_equal(adjust_colour(img, 1.0, 1.0, 1.0, 0.0, gamma=1.5), want)


def test_zero_shot_ranges_and_the_paper_recipes_unchanged() -> None:
    z = Augment.zero_shot()
    assert z.gamma == (0.8, 1.2) and z.misalign_px == 1.5 and z.misalign_deg == 0.2 and z.spatial
    assert z.scale_log2 == (-0.2, 0.4) and z.stretch_log2 == 0.2 and z.stretch_prob == 0.8
    plain = Augment()
    assert plain.gamma == (1.0, 1.0) and not plain.spatial and plain.noise_prob == plain.blur_prob == plain.misalign_prob == 0
    # the paper's transform draws exactly what it drew before the additions: the same output
    s = _sample()
    old = dict(s)
    rng = np.random.default_rng(4)
    shared = (rng.uniform(0.6, 1.4), rng.uniform(0.6, 1.4), rng.uniform(0.0, 1.4), rng.uniform(-0.16, 0.16))
    rng.random()  # the asymmetry draw
    out = Augment(crop=None, occlusion=False, asymmetric_prob=0.0)(s, np.random.default_rng(4))
    np.testing.assert_array_equal(out["left"], adjust_colour(old["left"], *shared))


def test_misalignment_moves_the_right_view_vertically_within_its_bounds() -> None:
    """On a vertical ramp (value 2*y) the right view's change is -2 x its vertical displacement:
    at most 1.5 px plus the 0.2 deg rotation's reach across the image; the left is untouched."""
    h, w = 120, 200
    ramp = np.repeat((2 * np.arange(h)).astype(np.uint8)[:, None, None], w, 1).repeat(3, 2)
    aug = Augment(crop=None, colour=False, occlusion=False, misalign_prob=1.0)
    reach = 1.5 + np.hypot(h, w) * np.tan(np.radians(0.2)) + 0.5
    shifts = []
    for k in range(40):
        out = aug({"left": ramp, "right": ramp, "disp": np.zeros((h, w), np.float32), "valid": np.ones((h, w), bool)},
                  np.random.default_rng(k))
        np.testing.assert_array_equal(out["left"], ramp)
        dy = (ramp[10:-10, :, 0].astype(np.float64) - out["right"][10:-10, :, 0]) / 2.0
        assert np.abs(dy).max() <= reach
        shifts.append(float(np.median(dy)))
    assert max(shifts) > 0.7 and min(shifts) < -0.7  # both directions, sub-pixel to ~1.5 px


def test_sensor_noise_and_blur_are_drawn_per_view() -> None:
    img = np.full((64, 64, 3), 128, np.uint8)
    out = Augment(crop=None, colour=False, occlusion=False, noise_prob=1.0)(
        {"left": img, "right": img, "disp": np.zeros((64, 64), np.float32), "valid": np.ones((64, 64), bool)},
        np.random.default_rng(0))
    stds = [float((out[k].astype(float) - 128).std()) for k in ("left", "right")]
    assert all(0.3 < v < 4.5 for v in stds) and not np.array_equal(out["left"], out["right"])
    edge = np.zeros((32, 32, 3), np.uint8)
    edge[:, 16:] = 255
    blurred = Augment(crop=None, blur_prob=1.0).sensor(edge, np.random.default_rng(1))
    assert 0 < blurred[0, 15, 0] < 255 and blurred[0, 0, 0] == 0  # the step is smoothed, flat parts kept


def test_rescale_scales_disparity_with_x_and_never_interpolates_ground_truth() -> None:
    h, w = 100, 160
    disp = np.where(np.arange(w)[None, :] < 80, 10.0, 30.0).astype(np.float32).repeat(h, 0)
    s = {"left": np.zeros((h, w, 3), np.uint8), "right": np.zeros((h, w, 3), np.uint8), "disp": disp,
         "valid": np.ones((h, w), bool), "noc": np.ones((h, w), bool)}
    aug = Augment(crop=(64, 96), colour=False, occlusion=False, spatial=True, max_disp=36.0)
    seen = set()
    for k in range(30):
        out = aug.rescale(s, np.random.default_rng(k))
        oh, ow = out["disp"].shape
        sx = ow / w
        assert oh >= 64 + 8 - 1 and ow >= 96 + 8 - 1  # the crop still fits
        assert set(np.unique(out["disp"])) <= {np.float32(10.0) * np.float32(sx), np.float32(30.0) * np.float32(sx)}  # nearest, x sx
        np.testing.assert_array_equal(out["valid"], out["disp"] < 36.0)  # scaled beyond the range: invalid
        seen.add(round(sx, 2))
        assert out["left"].shape[:2] == (oh, ow)
    assert max(seen) > 1.15 and min(seen) < 0.95  # enlarged and shrunk
