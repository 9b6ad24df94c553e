"""The KITTI devkit's disparity colour map (``disp_to_color``): the colours the field knows.

Disparity is normalised by ``max_disp`` and mapped piecewise-linearly through black, blue, red,
magenta, green, cyan, yellow and white; each segment's share of the range is the devkit's weight
(114, 185, 114, 174, 114, 185, 114 of 1000). Far (small disparity) is dark blue, near is yellow/white.
"""

from __future__ import annotations

import numpy as np

# (r, g, b) anchors and the width of the segment that starts at each (the devkit's table).
_ANCHORS = np.array([[0, 0, 0], [0, 0, 1], [1, 0, 0], [1, 0, 1], [0, 1, 0], [0, 1, 1], [1, 1, 0], [1, 1, 1]],
                    np.float64)
_WEIGHTS = np.array([114, 185, 114, 174, 114, 185, 114], np.float64)
_STARTS = np.concatenate([[0.0], np.cumsum(_WEIGHTS)[:-1]]) / _WEIGHTS.sum()  # segment starts in [0, 1)


def disparity_to_color(disp: np.ndarray, max_disp: float | None = None) -> np.ndarray:
    """uint8 RGB ``[H,W,3]`` for a disparity map ``[H,W]`` (px).

    ``max_disp`` (px) maps to white; default: the map's own maximum, as the devkit does.
    Non-finite values are drawn black.
    """
    d = np.asarray(disp, np.float64)
    finite = np.isfinite(d)
    if max_disp is None:
        max_disp = float(d[finite].max()) if finite.any() else 1.0
    x = np.clip(np.where(finite, d, 0.0) / max(max_disp, 1e-6), 0.0, 1.0)
    seg = np.clip(np.searchsorted(_STARTS, x, side="left") - 1, 0, len(_WEIGHTS) - 1)
    t = ((x - _STARTS[seg]) / (_WEIGHTS[seg] / _WEIGHTS.sum()))[..., None]
    rgb = _ANCHORS[seg] * (1.0 - t) + _ANCHORS[seg + 1] * t
    rgb[~finite] = 0.0
    return np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)


COLOR_PERCENTILE = 99.0  # a frame's colour scale: its 99th percentile, so that < 1 % outliers cannot set it


def robust_max(disp: np.ndarray, percentile: float = COLOR_PERCENTILE) -> float:
    """The colour scale of a disparity map ``[H,W]`` (px): the ``percentile`` of its finite values
    (1 px at least; 1 where none is finite). The devkit's own maximum lets one phantom pixel (178 px
    on a scene that ends at 60) squeeze the whole scene into the darkest colours."""
    d = np.asarray(disp, np.float64)
    finite = d[np.isfinite(d)]
    return max(float(np.percentile(finite, percentile)), 1.0) if finite.size else 1.0


RISK_COLOR_MAX = 4.0  # px of minimum L1 risk drawn brightest: one scale for every frame, so maps compare


def risk_to_color(risk: np.ndarray, max_risk: float = RISK_COLOR_MAX) -> np.ndarray:
    """uint8 RGB ``[H,W,3]`` for a risk map ``[H,W]`` (px): OpenCV's inferno colormap from 0 px (black)
    to ``max_risk`` px and above (pale yellow); non-finite values are drawn white."""
    import cv2

    r = np.asarray(risk, np.float64)
    finite = np.isfinite(r)
    level = np.round(np.clip(np.where(finite, r, 0.0) / max_risk, 0.0, 1.0) * 255.0).astype(np.uint8)
    rgb = cv2.applyColorMap(level, cv2.COLORMAP_INFERNO)[..., ::-1].copy()  # OpenCV colours are BGR
    rgb[~finite] = 255
    return rgb
