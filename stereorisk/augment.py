"""Training augmentation of the paper's appendix A (after RAFT-Stereo), on numpy sample dicts.

Applied in the paper's (and RAFT-Stereo's) order, on the full frame first and then cropped:

1. Colour: brightness and contrast in [0.6, 1.4], saturation in [0, 1.4], hue in [-0.16, 0.16]
   (fraction of the colour circle). As in RAFT-Stereo, one jitter is drawn for both views and, with
   probability ``asymmetric_prob`` (0.2), each view gets its own. The operations run in a fixed order
   (brightness, contrast, saturation, hue); torchvision's ColorJitter shuffles it per call, the paper
   does not say, and the order only changes how the ranges compose (our choice: fixed, reproducible).
2. Occlusion: 0-3 rectangles (p = 0.5, 1/6, 1/6, 1/6) with sides uniform in [50, 100] px, anywhere in
   the full right image (so they may fall outside the crop), filled with the jittered full right
   image's mean colour; right image only.
3. Random crop (default 320x736) of all per-pixel arrays at the same offset.

There is no spatial rescaling, so sparse ground truth (KITTI) is never interpolated: a crop keeps
every valid pixel's value exactly, and invalid pixels stay invalid.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .data.base import Sample

_PIXEL_KEYS = ("left", "right", "disp", "valid", "noc", "obj_map")


def adjust_colour(img: np.ndarray, brightness: float, contrast: float, saturation: float, hue: float) -> np.ndarray:
    """torchvision-style colour adjustments of a uint8 RGB image ``[H,W,3]``; returns uint8 RGB.

    brightness: multiply; contrast: blend with the mean grey level; saturation: blend with the
    greyscale image; hue: rotate the hue by ``hue`` turns (-0.5..0.5).
    """
    x = img.astype(np.float32)
    x = np.clip(x * brightness, 0, 255)
    grey = cv2.cvtColor(x, cv2.COLOR_RGB2GRAY)
    x = np.clip(grey.mean() + contrast * (x - grey.mean()), 0, 255)
    grey = cv2.cvtColor(x, cv2.COLOR_RGB2GRAY)[..., None]
    x = np.clip(grey + saturation * (x - grey), 0, 255)
    if hue != 0.0:
        hsv = cv2.cvtColor(x / 255.0, cv2.COLOR_RGB2HSV)  # float input: H in degrees [0, 360)
        hsv[..., 0] = np.mod(hsv[..., 0] + 360.0 * hue, 360.0)
        x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB) * 255.0
    return np.clip(np.round(x), 0, 255).astype(np.uint8)


@dataclass
class Augment:
    """The training transform; ``rng`` makes it reproducible (the trainer passes one per sample).

    ``crop`` is ``(height, width)``; images smaller than the crop are an error, never resized.
    """

    crop: tuple[int, int] | None = (320, 736)
    brightness: tuple[float, float] = (0.6, 1.4)
    contrast: tuple[float, float] = (0.6, 1.4)
    saturation: tuple[float, float] = (0.0, 1.4)
    hue: tuple[float, float] = (-0.16, 0.16)
    colour: bool = True
    # RAFT-Stereo's scheme: one colour jitter for both views, independent jitters with this
    # probability (always-independent jitter makes matching needlessly hard early in training).
    asymmetric_prob: float = 0.2
    occlusion: bool = True
    occlusion_counts: tuple[float, float, float, float] = (0.5, 1 / 6, 1 / 6, 1 / 6)
    occlusion_size: tuple[int, int] = (50, 100)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        s = dict(sample)
        if self.crop is not None:  # fail on a too-small image before spending time on colour
            self._check_size(s)
        if self.colour:
            draw = lambda: (rng.uniform(*self.brightness), rng.uniform(*self.contrast),  # noqa: E731
                            rng.uniform(*self.saturation), rng.uniform(*self.hue))
            shared = draw()
            asymmetric = rng.random() < self.asymmetric_prob
            for key in ("left", "right"):
                s[key] = adjust_colour(s[key], *(draw() if asymmetric else shared))
        if self.occlusion:
            s["right"] = self.occlude(s["right"], rng)
        if self.crop is not None:
            s = self.random_crop(s, rng)
        return s

    def _check_size(self, s: Sample) -> None:
        ch, cw = self.crop
        h, w = s["left"].shape[:2]
        if h < ch or w < cw:
            raise ValueError(f"image {h}x{w} is smaller than the crop {ch}x{cw}; choose a smaller --crop")

    def random_crop(self, s: Sample, rng: np.random.Generator) -> Sample:
        """Crop every per-pixel array at one random offset to ``self.crop``."""
        self._check_size(s)
        ch, cw = self.crop
        h, w = s["left"].shape[:2]
        y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        return {k: (v[y0 : y0 + ch, x0 : x0 + cw] if k in _PIXEL_KEYS else v) for k, v in s.items()}

    def occlude(self, right: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Fill 0-3 random rectangles of the right image with its mean colour."""
        n = int(rng.choice(len(self.occlusion_counts), p=np.asarray(self.occlusion_counts) / sum(self.occlusion_counts)))
        if n == 0:
            return right
        out = right.copy()
        mean = right.reshape(-1, 3).mean(0)
        h, w = right.shape[:2]
        for _ in range(n):
            x0, y0 = int(rng.integers(0, w)), int(rng.integers(0, h))
            dx, dy = (int(rng.integers(self.occlusion_size[0], self.occlusion_size[1] + 1)) for _ in range(2))
            out[y0 : y0 + dy, x0 : x0 + dx] = mean.round().astype(np.uint8)
        return out
