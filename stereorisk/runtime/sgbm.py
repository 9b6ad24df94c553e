"""The classical baseline: OpenCV's StereoSGBM behind the prediction interface (``--model sgbm``).

So that any model can be compared with the method everyone knows, on the same data and with the
same metrics, ``eval``, ``infer`` and ``submit`` accept ``--model sgbm``. It is the baseline a user
would tune in five minutes, not a strawman (issue 34):

- ``numDisparities`` **fitted to the pair**: the disparity range that ``doctor`` estimates from
  sparse ORB feature matches (their 99th percentile), times 1.15 plus 8 px of margin, rounded up to a
  multiple of 16 (:func:`fitted_range`); with too few matches the model range (192 px). A fixed
  ``max_disp`` (``--sgbm-range``) overrides. Either way capped to the largest multiple of 16 that
  leaves at least 32 columns to match. Searching 192 px on a scene that ends at 60 px leaves the left
  192 columns without a match, to be filled, and admits 3x more wrong minima everywhere else;
- mode and block size chosen on held-out synthetic scenes and photo pairs (docs/sgbm.md, ``python
  training/sgbm_sweep.py``): ``MODE`` and ``BLOCK`` below, the best bad-2 of MODE_SGBM / MODE_HH /
  MODE_SGBM_3WAY x blocks 3, 5, 7;
- ``P1 = 8 * 3 * block^2``, ``P2 = 32 * 3 * block^2`` (OpenCV's recommended smoothness terms for
  3-channel input), ``uniquenessRatio`` 10, ``speckleWindowSize`` 100, ``speckleRange`` 2,
  ``disp12MaxDiff`` 1 (left-right check), ``preFilterCap`` 63 (OpenCV's ``stereo_match`` sample);
- holes (pixels the left-right and uniqueness checks rejected, and the left border where no match
  exists) are filled as the KITTI devkit fills a sparse submission (:func:`stereorisk.holefill.kitti_fill_holes`:
  the smaller, i.e. farther, neighbour of each gap along the row), so the output is dense.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from stereorisk.errors import StereoRiskError
from stereorisk.holefill import kitti_fill_holes
from stereorisk.matching import MAX_DY, MIN_MATCHES, matches
from stereorisk.runtime.bounds import available_memory_bytes
from stereorisk.runtime.info import ModelInfo
from stereorisk.runtime.inputs import MIN_SIZE, check_pair

NAME = "sgbm"
MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "hh": cv2.STEREO_SGBM_MODE_HH, "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY}
MODE = "hh"  # the sweep's best mean bad-2 (docs/sgbm.md)
BLOCK = 5
MIN_WIDTH = 48  # px: numDisparities (>= 16) plus the 32 columns left to match
RANGE_MARGIN = (1.15, 8.0)  # fitted range = 99th percentile of the matches x 1.15 + 8 px


def fitted_range(left: np.ndarray, right: np.ndarray, fallback: float = 192.0) -> tuple[float, int]:
    """``(max_disp px, matches used)``: the pair's disparity range from ``doctor``'s sparse feature
    matches on the rows (99th percentile, times 1.15 plus 8 px); ``(fallback, n)`` with fewer than
    ``matching.MIN_MATCHES`` matches."""
    m = matches(left, right)
    rows = m[np.abs(m[:, 1]) <= MAX_DY] if len(m) else m
    dx = rows[rows[:, 0] > 0, 0] if len(rows) else rows
    if len(dx) < MIN_MATCHES:
        return float(fallback), int(len(dx))
    return float(np.percentile(dx, 99)) * RANGE_MARGIN[0] + RANGE_MARGIN[1], int(len(dx))


def num_disparities(width: int, max_disp: float = 192.0) -> int:
    """SGBM's ``numDisparities`` for an image ``width`` px wide: a multiple of 16, at most
    ``max_disp`` rounded up, leaving at least 32 columns to match (never below 16)."""
    want = 16 * math.ceil(max_disp / 16)
    fits = 16 * ((width - 32) // 16)
    return max(16, min(want, fits))


def sgbm_memory_bytes(mode: str, height: int, width: int, num_disp: int) -> int:
    """OpenCV's StereoSGBM buffers (bytes) for one pair: ``hh`` (full-image dynamic programming) keeps
    int16 costs and sums for every pixel and disparity, the one-pass modes a few rows of them (the
    images themselves and the int16 result are added either way). Measured peak resident memory of
    an hh match (OpenCV 5.1): 4.0-4.1 bytes per row x matched column x disparity at 512-2048 px; 6
    bytes per pixel x (disparities + 16) here leaves room for other builds and allocators."""
    images = height * width * (3 * 2 + 2 * 2)
    rows = height if mode == "hh" else 8 * 3  # hh: the whole image; sgbm / 3way: a band of rows per pass
    return images + 6 * rows * width * (num_disp + 16)


class SGBM:
    """``sgbm(left, right)`` with uint8 RGB ``[H,W,3]`` arrays of equal size returns float32 disparity
    ``[H,W]`` (px, dense after hole filling); ``predict`` returns ``(disparity, None)`` like
    :class:`~stereorisk.runtime.predict.Predictor` (SGBM has no risk map)."""

    risk = False
    interval = None  # no interval maps either
    # The raw matches of the last ``predict`` (bool [H,W], before hole filling): eval reports their
    # density and accuracy beside the dense score (metrics.own_matches).
    last_matched: np.ndarray | None = None

    def __init__(self, *, max_disp: float | None = None, threads: int | None = None, mode: str = MODE,
                 block: int = BLOCK) -> None:
        if max_disp is not None and not 0 < max_disp <= 1024:
            raise StereoRiskError(f"max_disp must be in (0, 1024], got {max_disp}")
        if mode not in MODES or block not in (1, 3, 5, 7, 9, 11):
            raise StereoRiskError(f"mode must be one of {', '.join(MODES)} and block an odd size 1-11, got {mode!r}, {block}")
        self.max_disp, self.mode, self.block = max_disp, mode, block
        self.ranges: list[int] = []  # numDisparities of every pair predicted, in order
        if threads:
            cv2.setNumThreads(int(threads))
        self.info = ModelInfo(model=NAME, format="opencv", provider=f"OpenCV {cv2.__version__} StereoSGBM",
                              max_disp=max_disp or 192.0, sgbm_mode=mode, sgbm_block=block,
                              fitted_range=max_disp is None)  # the range is found per pair

    def matcher(self, width: int, max_disp: float = 192.0) -> cv2.StereoSGBM:
        """The configured ``cv2.StereoSGBM`` for an image ``width`` px wide searching ``max_disp`` px."""
        channels, b = 3, self.block
        return cv2.StereoSGBM_create(
            minDisparity=0, numDisparities=num_disparities(width, max_disp), blockSize=b,
            P1=8 * channels * b**2, P2=32 * channels * b**2, disp12MaxDiff=1, preFilterCap=63,
            uniquenessRatio=10, speckleWindowSize=100, speckleRange=2, mode=MODES[self.mode])

    def check_size(self, height: int, width: int) -> None:
        """A StereoRiskError (one line) unless a ``height`` x ``width`` px pair can be matched: at least
        ``MIN_WIDTH`` px wide, and the cost buffers of the configured mode (``hh`` keeps the full
        ``H x W x numDisparities`` volume) within the memory this process can get."""
        if height < MIN_SIZE or width < max(MIN_SIZE, MIN_WIDTH):
            raise StereoRiskError(f"image {width}x{height} is smaller than the minimum {max(MIN_SIZE, MIN_WIDTH)}x{MIN_SIZE} "
                                  "SGBM matches; pass a larger rectified pair")
        free = available_memory_bytes()
        need = sgbm_memory_bytes(self.mode, height, width, num_disparities(width, self.max_disp or 192.0))
        if free is not None and need > free:
            raise StereoRiskError(f"SGBM ({self.mode}) needs about {need / 1e9:.1f} GB for a {width}x{height} pair and "
                                  f"{free / 1e9:.1f} GB is free: downscale the pair (infer --scale 0.5 halves each side)")

    def describe(self) -> str:
        """:meth:`describe_ranges` (the :class:`~stereorisk.runtime.protocol.StereoModel` line)."""
        return self.describe_ranges()

    def describe_ranges(self) -> str:
        """One line on the ranges searched (fitted per pair, or the fixed ``max_disp``)."""
        if not self.ranges:
            return ""
        lo, hi = min(self.ranges), max(self.ranges)
        span = f"0-{hi} px" if lo == hi else f"0-{lo} to 0-{hi} px (median 0-{int(np.median(self.ranges))})"
        how = f"`sgbm_range` {self.max_disp:g}" if self.max_disp else "fitted to each pair's feature matches; `sgbm_range` fixes it"
        return f"sgbm ({self.mode}, block {self.block}) searched {span} ({how})"

    def __call__(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        return self.predict(left, right)[0]

    def predict(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, None]:
        """``(disparity, None)``: float32 ``[H,W]`` px at the input resolution, holes filled."""
        check_pair(left, right, min_width=MIN_WIDTH)
        h, w = left.shape[:2]
        search = self.max_disp if self.max_disp else fitted_range(left, right)[0]
        self.ranges.append(num_disparities(w, search))
        raw = self.matcher(w, search).compute(np.ascontiguousarray(left), np.ascontiguousarray(right))  # int16, 1/16 px
        disp = raw.astype(np.float32) / 16.0
        valid = raw > 0  # invalid is (minDisparity - 1) * 16 = -16; 0 would be a 0-px match, not valid in KITTI terms
        self.last_matched = valid
        if not valid.any():
            return np.zeros((h, w), np.float32), None
        filled = kitti_fill_holes(disp, valid)
        return np.where(filled < 0, 0.0, filled).astype(np.float32), None
