"""``stereorisk doctor``: is this pair something a stereo network can match?

Most "garbage output" reports come from the input, not the model: unrectified pairs, left and right
swapped, gray / IR images, very different exposures, or disparities beyond the model's range. Each
check here measures one of those on the pair itself and says what to do. The geometric checks use
sparse feature matches (OpenCV ORB with Lowe's ratio test): on a rectified pair a match's vertical
offset is ~0 everywhere in the frame (its median, and a smooth fit of it over the frame:
``matching.row_offset_across``) and its horizontal offset ``x_left - x_right`` is the disparity, positive.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stereorisk.matching import MAX_DY, MIN_MATCHES, gray as _gray, matches, row_offset_across  # also doctor's API
from stereorisk.runtime import MIN_SIZE

EXPOSURE = 0.15  # relative difference of the views' mean brightness that starts to hurt matching


@dataclass
class Check:
    """One row of the report: ``status`` ``ok``, ``warn`` (works, worse), ``fail`` (fix it first) or
    ``unchecked`` (too little evidence to tell: not a pass, so ``doctor`` exits 1 as for a failure)."""

    name: str
    value: str
    status: str
    fix: str = ""


def is_gray(img: np.ndarray) -> bool:
    """True for one channel, or three channels that are (nearly) equal: a gray or IR camera."""
    if img.ndim == 2 or img.shape[2] == 1:
        return True
    x = img[::4, ::4].astype(np.int16)
    return bool(np.abs(x[..., 0] - x[..., 1]).max() <= 2 and np.abs(x[..., 1] - x[..., 2]).max() <= 2)


def diagnose(left: np.ndarray, right: np.ndarray, max_disp: float = 192.0) -> list[Check]:
    """Every check on a pair (uint8 ``[H,W,3]`` or ``[H,W]`` arrays as read, before any conversion);
    ``max_disp``: the model's largest disparity (px at the input resolution)."""
    checks = []
    if left.shape[:2] != right.shape[:2]:
        checks.append(Check("size", f"{left.shape[1]}x{left.shape[0]} vs {right.shape[1]}x{right.shape[0]}", "fail",
                            "the views must have one size: use the rectified pair from one calibration"))
        return checks
    if min(left.shape[:2]) < MIN_SIZE:  # below what any predictor runs on (and ORB's pyramid)
        checks.append(Check("size", f"{left.shape[1]}x{left.shape[0]}", "fail",
                            f"pass a pair of at least {MIN_SIZE}x{MIN_SIZE} px"))
        return checks
    checks.append(Check("size", f"{left.shape[1]}x{left.shape[0]}", "ok"))
    if np.array_equal(left, right):  # one file given twice, or a camera driver that copies one view
        checks.append(Check("views", "identical views", "fail", "LEFT and RIGHT are the same image: pass the right camera's view"))
        return checks
    channels = [1 if im.ndim == 2 else im.shape[2] for im in (left, right)]
    if channels[0] != channels[1]:
        checks.append(Check("channels", f"{channels[0]} vs {channels[1]}", "warn",
                            "one view is colour and one gray: use the same camera type, or pass both as gray"))
    gray = [is_gray(im) for im in (left, right)]
    checks.append(Check("colour", "gray / IR" if all(gray) else ("mixed" if any(gray) else "colour"),
                        "warn" if any(gray) else "ok",
                        "gray is replicated to RGB; networks trained on colour lose some accuracy on it" if any(gray) else ""))
    ml, mr = (float(_gray(im).mean()) for im in (left, right))
    rel = abs(ml - mr) / max(ml, mr, 1.0)
    checks.append(Check("exposure", f"mean {ml:.0f} vs {mr:.0f} ({100 * rel:.0f} % apart)", "warn" if rel > EXPOSURE else "ok",
                        "lock or match the cameras' exposure and gain" if rel > EXPOSURE else ""))
    m = matches(left, right)
    if len(m) < MIN_MATCHES:
        # unchecked is not fine: nothing says the pair is sound (a swapped low-texture pair would pass)
        checks.append(Check("matches", f"could not check: {len(m)} feature matches (at least {MIN_MATCHES} needed)", "unchecked",
                            "too few to check rectification, order and range: a low-texture or very different pair; "
                            "check the rig on a textured scene"))
        return checks
    checks.append(Check("matches", f"{len(m)} feature matches", "ok"))
    dy = float(np.median(np.abs(m[:, 1])))
    drift = row_offset_across(m, left.shape[1], left.shape[0])
    bad = dy > MAX_DY or drift > MAX_DY
    checks.append(Check("rectified", f"median vertical offset {dy:.2f} px, {drift:.2f} px across the frame", "fail" if bad else "ok",
                        ("rectify first: calibrate the rig (stereorisk calibrate), then `rectify` rig.yaml; rows must match"
                         + ("" if dy > MAX_DY else " across the whole frame (a turned camera or distortion left in)")) if bad else ""))
    rows = np.abs(m[:, 1]) <= max(MAX_DY, 2 * dy)  # the matches consistent with the rows
    if rows.sum() < MIN_MATCHES:  # too few on the rows to tell the views' order or the range
        checks += [Check(name, f"could not check: {int(rows.sum())} matches on the rows (at least {MIN_MATCHES} needed)",
                         "unchecked", "rectify first, then check again") for name in ("order", "range")]
        return checks
    dx = m[rows, 0]
    negative = float((dx < -0.5).mean())
    swapped = negative > 0.5
    checks.append(Check("order", f"{100 * negative:.0f} % of matches with negative disparity", "fail" if swapped else "ok",
                        "the views are swapped: pass `swap` (or exchange LEFT and RIGHT)" if swapped else ""))
    d = -dx if swapped else dx
    lo, mid, hi = (float(np.percentile(d, q)) for q in (1, 50, 99))
    value = f"disparities {lo:.0f}-{hi:.0f} px (1-99 %, median {mid:.0f}), model up to {max_disp:g}"
    if hi > max_disp:
        scale = 2 ** int(np.ceil(np.log2(hi / max_disp)))
        checks.append(Check("range", value, "fail", f"downscale the pair: `scale` {1 / scale:g} brings them to {hi / scale:.0f} px"))
    else:
        checks.append(Check("range", value, "ok"))
    return checks


# The checks infer runs on a run's first pair (``infer --no-check`` skips them): what turns a run's
# every map wrong, with the flag that fixes it.
FIRST_PAIR_CHECKS = ("views", "colour", "rectified", "order", "range")


def first_pair_warnings(left: np.ndarray, right: np.ndarray, max_disp: float = 192.0) -> list[str]:
    """One line per check of :data:`FIRST_PAIR_CHECKS` that a pair (as the model will see it) fails or
    warns on, with its fix: ``"order: 100 % of matches with negative disparity; the views are swapped:
    pass --swap ..."``. Under a second on a megapixel pair (ORB matches)."""
    return [f"{c.name}: {c.value}; {c.fix}" for c in diagnose(left, right, max_disp=max_disp)
            if c.name in FIRST_PAIR_CHECKS and c.status != "ok"]
