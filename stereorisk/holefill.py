"""Filling a sparse disparity map as the KITTI devkit does (``interpolateBackground``): what the
KITTI metrics score and what the SGBM baseline's rejected pixels become. A basic module (numpy only).
"""

from __future__ import annotations

import numpy as np


def is_valid_prediction(pred: np.ndarray) -> np.ndarray:
    """The devkit's notion of a valid estimate: finite and > 0 (a KITTI PNG's 0 means 'no value')."""
    return np.isfinite(pred) & (pred > 0)


def kitti_fill_holes(pred: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Fill invalid disparities like the KITTI devkit's ``interpolateBackground``.

    Per row: an interior gap (valid pixels on both sides) takes the *smaller* of its two bordering
    values (background is farther, so smaller); then the row's first/last valid value is
    extrapolated to the left/right border. Rows with no valid pixel are then filled per column from
    the first/last valid value above/below (only towards the top and bottom borders, as the devkit
    does; anything left is -1, the devkit's invalid value). Returns a float32 copy ``[H,W]``.
    """
    d = np.array(pred, dtype=np.float32, copy=True)
    ok = is_valid_prediction(d) if valid is None else np.array(valid, dtype=bool, copy=True)
    h, w = d.shape
    for v in range(h):
        row, vr = d[v], ok[v]
        idx = np.flatnonzero(vr)
        if idx.size == 0:
            continue
        gaps = np.flatnonzero(np.diff(idx) > 1)
        for g in gaps:  # interior gap between idx[g] and idx[g+1]
            a, b = idx[g], idx[g + 1]
            row[a + 1 : b] = min(row[a], row[b])
        row[: idx[0]] = row[idx[0]]
        row[idx[-1] + 1 :] = row[idx[-1]]
        vr[:] = True
    for u in range(w):
        col, vc = d[:, u], ok[:, u]
        idx = np.flatnonzero(vc)
        if idx.size == 0 or idx.size == h:
            continue
        col[: idx[0]] = col[idx[0]]
        col[idx[-1] + 1 :] = col[idx[-1]]
        vc[: idx[0]] = True
        vc[idx[-1] + 1 :] = True
    # What is still unfilled (an all-invalid row between valid rows, or an all-invalid map) stays
    # invalid in the devkit, which marks invalid disparities -1 and scores them as such.
    d[~ok] = -1.0
    return d
