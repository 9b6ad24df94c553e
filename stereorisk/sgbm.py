"""The classical baseline: OpenCV's StereoSGBM behind the prediction interface (``--model sgbm``).

So that any model can be compared with the method everyone knows, on the same data and with the
same metrics, ``eval``, ``infer`` and ``submit`` accept ``--model sgbm``. Parameters (fixed, so the
baseline is one well-defined method; they are OpenCV's ``stereo_match`` sample's choices scaled to
a 5 px block, as in common KITTI SGBM baselines):

- ``numDisparities``: the model range (192 px, rounded up to a multiple of 16) capped to the largest
  multiple of 16 that leaves at least 32 columns to match (a narrow image gets a smaller range);
- ``blockSize`` 5, ``P1 = 8 * 3 * 5^2``, ``P2 = 32 * 3 * 5^2`` (OpenCV's recommended smoothness terms
  for 3-channel input), ``uniquenessRatio`` 10, ``speckleWindowSize`` 100, ``speckleRange`` 2,
  ``disp12MaxDiff`` 1 (left-right check), ``preFilterCap`` 63, mode ``MODE_SGBM`` (5 paths);
- holes (pixels the left-right and uniqueness checks rejected, and the left border where no match
  exists) are filled as the KITTI devkit fills a sparse submission (:func:`metrics.kitti_fill_holes`:
  the smaller, i.e. farther, neighbour of each gap along the row), so the output is dense.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

from .metrics import kitti_fill_holes
from .runtime import check_pair

NAME = "sgbm"
BLOCK = 5
MIN_WIDTH = 48  # px: numDisparities (>= 16) plus the 32 columns left to match


def num_disparities(width: int, max_disp: float = 192.0) -> int:
    """SGBM's ``numDisparities`` for an image ``width`` px wide: a multiple of 16, at most
    ``max_disp`` rounded up, leaving at least 32 columns to match (never below 16)."""
    want = 16 * math.ceil(max_disp / 16)
    fits = 16 * ((width - 32) // 16)
    return max(16, min(want, fits))


class SGBM:
    """``sgbm(left, right)`` with uint8 RGB ``[H,W,3]`` arrays of equal size returns float32 disparity
    ``[H,W]`` (px, dense after hole filling); ``predict`` returns ``(disparity, None)`` like
    :class:`~stereorisk.predict.Predictor` (SGBM has no risk map)."""

    risk = False
    # The raw matches of the last ``predict`` (bool [H,W], before hole filling): eval reports their
    # density and accuracy beside the dense score (metrics.own_matches).
    last_matched: np.ndarray | None = None

    def __init__(self, *, max_disp: float = 192.0, threads: int | None = None) -> None:
        if max_disp <= 0:
            raise ValueError(f"max_disp must be > 0, got {max_disp}")
        self.max_disp = float(max_disp)
        if threads:
            cv2.setNumThreads(int(threads))
        self.info: dict[str, Any] = {"model": NAME, "format": "opencv", "provider": f"OpenCV {cv2.__version__} StereoSGBM",
                                     "head": None, "iters": None, "solver": None, "max_disp": self.max_disp,
                                     "preset": None, "recipe": None, "step": None}

    def matcher(self, width: int) -> cv2.StereoSGBM:
        """The configured ``cv2.StereoSGBM`` for an image ``width`` px wide (parameters: module docstring)."""
        channels = 3
        return cv2.StereoSGBM_create(
            minDisparity=0, numDisparities=num_disparities(width, self.max_disp), blockSize=BLOCK,
            P1=8 * channels * BLOCK**2, P2=32 * channels * BLOCK**2, disp12MaxDiff=1, preFilterCap=63,
            uniquenessRatio=10, speckleWindowSize=100, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM)

    def __call__(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        return self.predict(left, right)[0]

    def predict(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, None]:
        """``(disparity, None)``: float32 ``[H,W]`` px at the input resolution, holes filled."""
        check_pair(left, right, min_width=MIN_WIDTH)
        h, w = left.shape[:2]
        raw = self.matcher(w).compute(np.ascontiguousarray(left), np.ascontiguousarray(right))  # int16, 1/16 px
        disp = raw.astype(np.float32) / 16.0
        valid = raw > 0  # invalid is (minDisparity - 1) * 16 = -16; 0 would be a 0-px match, not valid in KITTI terms
        self.last_matched = valid
        if not valid.any():
            return np.zeros((h, w), np.float32), None
        filled = kitti_fill_holes(disp, valid)
        return np.where(filled < 0, 0.0, filled).astype(np.float32), None
