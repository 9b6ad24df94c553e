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

By default there is no spatial rescaling, so sparse ground truth (KITTI) is never interpolated: a
crop keeps every valid pixel's value exactly, and invalid pixels stay invalid.

The augmentations of the zero-shot recipes (:meth:`Augment.zero_shot`, issue 34; off by default,
so the paper's recipes are unchanged), for what differs between a real rig's two views:

- gamma in [0.8, 1.2] with the colour jitter (CREStereo's chromatic augmentation draws brightness,
  contrast and gamma in [0.8, 1.2] per view; here gamma joins the paper's jitter, asymmetric with
  the jitter's probability);
- per view, sensor noise (std up to 4 grey levels, p 0.3) and blur (sigma 0.3-1.2 px, p 0.2)
  (CREStereo blurs one view with p 0.5; the synthetic scenes' own camera model already adds
  some noise and blur to every view);
- a small vertical misalignment of the right view, sub-pixel up to 1.5 px, and a rotation up to
  0.2 deg about a random centre, p 0.5 (CREStereo: 2 px, 0.1 deg, p 0.5; real rigs are never
  perfectly rectified; the ground truth stays that of the ideal pair);
- scale and stretch of the frame before the crop (RAFT-Stereo's SceneFlow spatial transform: scale
  2^U(-0.2, 0.4), with p 0.8 a stretch 2^U(-0.2, 0.2) of x against y, clipped so the crop fits):
  disparity scales with x; the ground truth is resampled nearest-neighbour, so no value is
  interpolated across a depth edge (RAFT-Stereo interpolates dense flow linearly). Only for dense
  ground truth (the generators): sparse KITTI points would be moved off their pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from stereorisk.errors import StereoRiskError
from stereorisk.data.base import Sample

_PIXEL_KEYS = ("left", "right", "disp", "valid", "noc", "obj_map")


def adjust_colour(img: np.ndarray, brightness: float, contrast: float, saturation: float, hue: float,
                  gamma: float = 1.0) -> np.ndarray:
    """torchvision-style colour adjustments of a uint8 RGB image ``[H,W,3]``; returns uint8 RGB.

    brightness: multiply; contrast: blend with the mean grey level; saturation: blend with the
    greyscale image; hue: rotate the hue by ``hue`` turns (-0.5..0.5); gamma: ``255 (x/255)^gamma``
    first (a camera's response curve).
    """
    x = img.astype(np.float32)
    if gamma != 1.0:
        x = 255.0 * (x / 255.0) ** gamma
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
    # The zero-shot additions (module docstring; zero_shot() turns them on). (1, 1) / 0: off.
    gamma: tuple[float, float] = (1.0, 1.0)
    noise_prob: float = 0.0
    noise_std: tuple[float, float] = (0.5, 4.0)  # grey levels
    blur_prob: float = 0.0
    blur_sigma: tuple[float, float] = (0.3, 1.2)  # px
    misalign_prob: float = 0.0
    misalign_px: float = 1.5  # largest vertical offset of the right view, px
    misalign_deg: float = 0.2  # largest rotation of the right view, degrees
    spatial: bool = False
    scale_log2: tuple[float, float] = (-0.2, 0.4)
    stretch_prob: float = 0.8
    stretch_log2: float = 0.2
    max_disp: float | None = None  # with spatial: a scaled disparity at or beyond it is invalid

    @classmethod
    def zero_shot(cls, **overrides) -> "Augment":
        """The zero-shot recipes' transform: the paper's plus gamma, noise, blur, misalignment and
        scale/stretch (module docstring), for dense ground truth."""
        return cls(**{"gamma": (0.8, 1.2), "noise_prob": 0.3, "blur_prob": 0.2, "misalign_prob": 0.5,
                      "spatial": True, **overrides})

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        s = dict(sample)
        if self.spatial:
            s = self.rescale(s, rng)
        if self.crop is not None:  # fail on a too-small image before spending time on colour
            self._check_size(s)
        if self.colour:
            with_gamma = self.gamma != (1.0, 1.0)  # drawn only when on: the paper's recipes draw as before
            draw = lambda: (rng.uniform(*self.brightness), rng.uniform(*self.contrast),  # noqa: E731
                            rng.uniform(*self.saturation), rng.uniform(*self.hue),
                            *((rng.uniform(*self.gamma),) if with_gamma else ()))
            shared = draw()
            asymmetric = rng.random() < self.asymmetric_prob
            for key in ("left", "right"):
                s[key] = adjust_colour(s[key], *(draw() if asymmetric else shared))
        if self.misalign_prob and rng.random() < self.misalign_prob:
            s["right"] = self.misalign(s["right"], rng)
        if self.occlusion:
            s["right"] = self.occlude(s["right"], rng)
        for key in ("left", "right"):  # each camera its own sensor
            s[key] = self.sensor(s[key], rng)
        if self.crop is not None:
            s = self.random_crop(s, rng)
        return s

    def sensor(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One view's blur (p ``blur_prob``) then noise (p ``noise_prob``); uint8 RGB in and out."""
        blur = self.blur_prob and rng.random() < self.blur_prob
        noise = self.noise_prob and rng.random() < self.noise_prob
        if not (blur or noise):
            return img
        x = img.astype(np.float32)
        if blur:
            x = cv2.GaussianBlur(x, (0, 0), rng.uniform(*self.blur_sigma))
        if noise:
            x = x + rng.normal(0.0, rng.uniform(*self.noise_std), x.shape).astype(np.float32)
        return np.clip(np.round(x), 0, 255).astype(np.uint8)

    def misalign(self, right: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The right view rotated by up to ``misalign_deg`` about a random point and shifted
        vertically by up to ``misalign_px`` (sub-pixel, bilinear); edges replicated."""
        h, w = right.shape[:2]
        m = cv2.getRotationMatrix2D((rng.uniform(0, w), rng.uniform(0, h)), rng.uniform(-self.misalign_deg, self.misalign_deg), 1.0)
        m[1, 2] += rng.uniform(-self.misalign_px, self.misalign_px)
        return cv2.warpAffine(right, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def rescale(self, s: Sample, rng: np.random.Generator) -> Sample:
        """Scale (and stretch) every per-pixel array: images bilinear (area when shrinking), ground
        truth nearest-neighbour with the disparity times the x scale; a disparity scaled to
        ``max_disp`` or beyond becomes invalid. Scales are clipped so that the crop still fits."""
        h, w = s["left"].shape[:2]
        scale = 2.0 ** rng.uniform(*self.scale_log2)
        sx = sy = scale
        if rng.random() < self.stretch_prob:
            sx *= 2.0 ** rng.uniform(-self.stretch_log2, self.stretch_log2)
            sy *= 2.0 ** rng.uniform(-self.stretch_log2, self.stretch_log2)
        if self.crop is not None:  # RAFT-Stereo's clip: 8 px of slack beyond the crop
            floor = max((self.crop[0] + 8) / h, (self.crop[1] + 8) / w)
            sx, sy = max(sx, floor), max(sy, floor)
        size = (max(1, round(w * sx)), max(1, round(h * sy)))
        out = dict(s)
        for key in ("left", "right"):
            out[key] = cv2.resize(s[key], size, interpolation=cv2.INTER_AREA if sx * sy < 1 else cv2.INTER_LINEAR)
        sx = size[0] / w  # the realised scale of x (rounding)
        out["disp"] = cv2.resize(s["disp"], size, interpolation=cv2.INTER_NEAREST) * np.float32(sx)
        for key in ("valid", "noc", "obj_map"):
            if key in s:
                a = np.asarray(s[key])
                src = a.astype(np.uint8) if a.dtype == bool else a
                out[key] = cv2.resize(src, size, interpolation=cv2.INTER_NEAREST).astype(a.dtype)
        if self.max_disp is not None:
            inside = out["disp"] < self.max_disp
            out["valid"] = out["valid"] & inside
            if "noc" in out:
                out["noc"] = out["noc"] & inside
        return out

    def _check_size(self, s: Sample) -> None:
        ch, cw = self.crop
        h, w = s["left"].shape[:2]
        if h < ch or w < cw:
            raise StereoRiskError(f"image {h}x{w} is smaller than the crop {ch}x{cw}; choose a smaller `crop`")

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
