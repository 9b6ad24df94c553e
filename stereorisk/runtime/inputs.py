"""What a pair must be before a network sees it, and the padding that feeds it: images are
replicate-padded on the right and bottom to a multiple of 32 and the prediction is cropped back,
never resized (RAFT's InputPadder pattern, in numpy). Imports only numpy and the config.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stereorisk.errors import StereoRiskError
from stereorisk.config import PAD_MULTIPLE


MIN_SIZE = 16  # px per side: smaller images carry too few pixels to match (they would be mostly padding)


def check_pair(left: np.ndarray, right: np.ndarray, min_width: int = MIN_SIZE) -> None:
    """A ``StereoRiskError`` unless ``left``/``right`` ``[H,W,3]`` have one size of at least
    ``MIN_SIZE`` x ``min_width`` px (shared by every predictor, networks and SGBM alike)."""
    if left.shape != right.shape:
        raise StereoRiskError(f"left image {left.shape[1]}x{left.shape[0]} and right image "
                              f"{right.shape[1]}x{right.shape[0]} differ in size; pass a rectified pair of equal size")
    h, w = left.shape[:2]
    if h < MIN_SIZE or w < max(MIN_SIZE, min_width):
        raise StereoRiskError(f"image {w}x{h} is smaller than the minimum {max(MIN_SIZE, min_width)}x{MIN_SIZE}; "
                              "pass a larger rectified pair")


@dataclass(frozen=True)
class Padding:
    """Replicate padding on the right and bottom to a multiple (default 32); never resizes.

    Right/bottom padding keeps the top-left origin, so pixel coordinates (and disparities) of the
    original image are unchanged.
    """

    height: int
    width: int
    multiple: int = PAD_MULTIPLE

    @property
    def padded(self) -> tuple[int, int]:
        """``(H_pad, W_pad)``, the smallest multiples of ``multiple`` that hold the image."""
        return self.height + (-self.height) % self.multiple, self.width + (-self.width) % self.multiple

    def pad(self, image: np.ndarray) -> np.ndarray:
        """``[H,W,3]`` uint8 (or any dtype) -> float32 ``[1,3,H_pad,W_pad]``, edges replicated."""
        hp, wp = self.padded
        x = np.pad(np.asarray(image, np.float32), ((0, hp - self.height), (0, wp - self.width), (0, 0)), mode="edge")
        return np.ascontiguousarray(x.transpose(2, 0, 1)[None])

    def crop(self, x: np.ndarray) -> np.ndarray:
        """``[..., H_pad, W_pad]`` -> ``[..., H, W]`` (explicit slices: padding 0 is safe)."""
        return x[..., : self.height, : self.width]
