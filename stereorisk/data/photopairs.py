"""Stereo pairs made from single real photographs, with exact ground truth (issue 34).

The construction of Watson et al. (ECCV 2020, "Learning Stereo from Single Images"), with
edge-aware segments in place of a monocular depth network:

1. **Left view**: a crop of a real photograph (never a view of a stereo or multi-view dataset),
   uniformly rescaled and sometimes mirrored; the crop is ``max_disp`` px wider than the image so
   that the right view has content to its right.
2. **Disparity**: piecewise planar, one plane per segment of the photograph. The segments are
   Felzenszwalb's graph-based segmentation of the photograph itself, so the disparity
   discontinuities follow the photograph's own edges, as real depth edges mostly do. Each plane is
   the least-squares fit, over its segment, of a smooth scene layout (a ground-like slant toward the
   bottom plus low-frequency relief, depth-like: most pixels far); some segments are pushed toward
   the camera as objects, up to the top of the range.
3. **Right view**: the photograph warped by that disparity with a z-buffer (the nearest surface
   wins), computed exactly per segment: right pixel ``x_r`` sees segment ``k``'s point at
   ``x_l = (x_r + a + c*y) / (1 - b)`` when the photograph's pixel there belongs to ``k`` (the same
   inverse warp as :mod:`.synthetic`, with the segment map as the shape), sampled bilinearly.
   Disoccluded right pixels (seen by no left pixel) take another photograph's texture, as Watson et
   al. fill them: a matcher must not learn that holes are smooth.
4. **Ground truth**: exact for every left pixel; ``noc``: the left point lands inside the right
   view and no other segment covers that right point with a larger disparity (the warp's own rule).
5. **Cameras**: each view gets the generator's photometric distortions (gain, gamma, vignetting,
   view-dependent shading, blur, sensor noise) from :func:`.synthetic._photometric`.

Photographs: scikit-image's bundled ones (the list of :data:`.synthetic.PHOTOS`: never its
``motorcycle`` stereo pair), plus, with ``photo_dir``, every JPEG/PNG/WebP under a folder (the
training run's larger set: ``training/install_photos.sh``). A scene is a pure function of
``(seed, index)`` and the photograph list, like :class:`.synthetic.SyntheticStereo`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from stereorisk.errors import StereoRiskError
from stereorisk.io import declared_image_size
from stereorisk.data.base import GeneratedStereo, Sample
from stereorisk.data.synthetic import PHOTOS, _noise, _photometric, _photos

PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp")
MAX_PHOTO_SIDE = 1600  # px: larger photographs are decoded reduced (a scene crop is far smaller)
MAX_PHOTO_FILES = 5000


@dataclass(frozen=True)
class PhotoPairConfig:
    """Photo-pair generator settings; sizes and disparities in pixels of the rendered image."""

    height: int = 256
    width: int = 512
    min_disp: float = 0.5
    max_disp: float = 192.0  # exclusive upper bound of every disparity
    segment_scale: tuple[float, float] = (150.0, 1500.0)  # Felzenszwalb's scale, log-uniform
    object_prob: float = 0.3  # share of segments pushed toward the camera (objects)
    noise: float = 3.0  # max sensor-noise std at mid-grey (0-255 units)
    photometric: bool = True
    photo_dir: str | None = None  # more photographs (a folder, searched recursively)

    def __post_init__(self) -> None:
        if self.height < 8 or self.width < 8:
            raise StereoRiskError(f"photo pairs must be at least 8x8, got {self.height}x{self.width}")
        if not 0 <= self.min_disp < self.max_disp:
            raise StereoRiskError(f"need 0 <= min_disp < max_disp, got {self.min_disp}, {self.max_disp}")
        if not 0 < self.segment_scale[0] <= self.segment_scale[1]:
            raise StereoRiskError(f"segment_scale must be 0 < lo <= hi, got {self.segment_scale}")
        if not 0.0 <= self.object_prob <= 1.0:
            raise StereoRiskError(f"object_prob must be in [0, 1], got {self.object_prob}")
        if self.photo_dir is not None and not Path(self.photo_dir).is_dir():
            raise StereoRiskError(f"photo_dir {self.photo_dir}: no such folder (training/install_photos.sh writes one)")


@functools.lru_cache(maxsize=4)
def photo_files(photo_dir: str) -> tuple[Path, ...]:
    """The photographs under ``photo_dir`` (sorted, so a scene's photograph is reproducible)."""
    files = sorted(p for p in Path(photo_dir).rglob("*") if p.suffix.lower() in PHOTO_SUFFIXES and p.is_file())
    if not files:
        raise StereoRiskError(f"photo_dir {photo_dir}: no .jpg/.png/.webp photograph in it")
    if len(files) > MAX_PHOTO_FILES:
        raise StereoRiskError(f"photo_dir {photo_dir}: {len(files)} files, more than {MAX_PHOTO_FILES}")
    return tuple(files)


@functools.lru_cache(maxsize=256)
def _read_photo(path: str) -> np.ndarray:
    """A photograph as uint8 RGB ``[H,W,3]``, its longer side at most :data:`MAX_PHOTO_SIDE` px."""
    declared_image_size(path)  # the size caps of every image read, before decoding
    img = cv2.imread(path, cv2.IMREAD_COLOR)  # (EXIF-rotated, as the campaign's data were made)
    if img is None:
        raise StereoRiskError(f"{path}: not a readable image")
    s = MAX_PHOTO_SIDE / max(img.shape[:2])
    if s < 1:
        img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(img[..., ::-1])


def photo_count(cfg: PhotoPairConfig) -> int:
    """How many photographs the generator draws from."""
    return len(PHOTOS) + (len(photo_files(cfg.photo_dir)) if cfg.photo_dir else 0)


def _photo(cfg: PhotoPairConfig, k: int) -> np.ndarray:
    """Photograph ``k`` of the generator's list (scikit-image's first) as float32 RGB 0-255."""
    if k < len(PHOTOS):
        return _photos()[k]
    return _read_photo(str(photo_files(cfg.photo_dir)[k - len(PHOTOS)])).astype(np.float32)


def _crop(rng: np.random.Generator, photo: np.ndarray, h: int, w: int) -> np.ndarray:
    """A uniformly rescaled (never rotated: gravity stays down), sometimes mirrored ``[h,w,3]`` crop."""
    ph, pw = photo.shape[:2]
    fit = max(h / ph, w / pw)  # the smallest scale that covers the canvas
    # from just covering the canvas up to the photograph's own resolution, and at least to 2.5x the
    # covering scale (a crop of 40 % of the photograph); small photographs (upscaled anyway) to 1.6x
    top = max(2.5, 1.0 / fit) if fit < 1 else 1.6
    scale = fit * math.exp(rng.uniform(0.0, math.log(top)))
    x0 = rng.uniform(0, max(pw * scale - w, 0.0))
    y0 = rng.uniform(0, max(ph * scale - h, 0.0))
    m = np.array([[scale, 0, -x0], [0, scale, -y0]], np.float64)
    out = cv2.warpAffine(photo, m, (w, h), flags=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REFLECT_101)
    return np.ascontiguousarray(out[:, ::-1]) if rng.random() < 0.5 else out


def segments(img: np.ndarray, scale: float) -> np.ndarray:
    """Felzenszwalb's segmentation of a ``[H,W,3]`` 0-255 image: int32 labels ``[H,W]``, 0..K-1."""
    from skimage.segmentation import felzenszwalb

    h, w = img.shape[:2]
    labels = felzenszwalb(img.astype(np.float64) / 255.0, scale=scale, sigma=0.8, min_size=max(16, h * w // 600))
    _, labels = np.unique(labels, return_inverse=True)
    return labels.reshape(h, w).astype(np.int32)


def _layout(rng: np.random.Generator, h: int, w: int, lo: float, span: float) -> np.ndarray:
    """The scene's smooth layout disparity ``[h,w]``: far at the top, a ground-like slant toward the
    bottom (sometimes none), low-frequency relief; depth-like, most of it in the lower half of the range."""
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    far = lo + span * 0.12 * rng.random()
    if rng.random() < 0.75:  # a ground: zero slope above a horizon row, linear below it
        y_h = h * rng.uniform(-0.1, 0.6)
        bottom = lo + span * rng.uniform(0.15, 0.8)
        d = far + np.clip(ys - y_h, 0, None) * (bottom - far) / max(h - 1 - y_h, 1.0)
        d += rng.uniform(-0.15, 0.15) * (bottom - far) * (xs / w - 0.5)  # a slight roll
    else:  # a frontal scene (a wall, a close-up) at one depth with a tilt
        d = lo + span * (0.05 + 0.45 * rng.random() ** 1.5) + rng.uniform(-0.1, 0.1) * span * (xs / w - 0.5)
    relief = _noise(rng, h // 4 + 1, w // 4 + 1, 2).astype(np.float64)
    d = d + span * rng.uniform(0.0, 0.12) * (cv2.resize(relief, (w, h), interpolation=cv2.INTER_CUBIC) - 0.5)
    return d


def _planes(rng: np.random.Generator, labels: np.ndarray, layout: np.ndarray, cfg: PhotoPairConfig) -> np.ndarray:
    """``[K, 3]`` planes ``(a, b, c)``, ``d = a + b*x + c*y``, one per segment, inside the range on it."""
    lo, hi = cfg.min_disp, cfg.max_disp
    span = hi - lo
    k = int(labels.max()) + 1
    ys, xs = np.mgrid[0:labels.shape[0], 0:labels.shape[1]].astype(np.float64)
    flat = labels.ravel()
    # Per-segment least squares of the layout on (1, x, y): the normal equations from bincounts.
    feats = (np.ones_like(xs).ravel(), xs.ravel(), ys.ravel())
    m = np.zeros((k, 3, 3))
    r = np.zeros((k, 3))
    for i in range(3):
        r[:, i] = np.bincount(flat, feats[i] * layout.ravel(), k)
        for j in range(i, 3):
            m[:, i, j] = m[:, j, i] = np.bincount(flat, feats[i] * feats[j], k)
    m += np.eye(3) * 1e-6 * m[:, :1, :1]  # a segment on one row or column: a tiny ridge, not a singular system
    planes = np.linalg.solve(m, r[..., None])[..., 0]
    planes[:, 1:] = np.clip(planes[:, 1:], -0.15, 0.15)  # 1 - b stays far from 0 (the warp's condition)
    # Objects: segments brought toward the camera, more often small ones (as real near objects are
    # often the compact segments), with their own gentle slant.
    size = np.bincount(flat, minlength=k) / flat.size
    push = rng.random(k) < cfg.object_prob * np.clip(1.5 - 8.0 * size, 0.3, 1.5)
    if push.any():
        n = int(push.sum())
        planes[push, 0] += span * rng.uniform(0.05, 0.7, n) ** rng.uniform(0.7, 1.3, n)
        planes[push, 1:] = planes[push, 1:] * rng.uniform(0, 1, (n, 1)) + rng.uniform(-0.03, 0.03, (n, 2))
    # Each plane inside [lo, hi) over its own pixels: shifted, then flattened where the slant alone spans more.
    for s in range(k):
        on = flat == s
        if not on.any():
            continue
        d = planes[s, 0] + planes[s, 1] * xs.ravel()[on] + planes[s, 2] * ys.ravel()[on]
        dmin, dmax = float(d.min()), float(d.max())
        if dmax - dmin > 0.95 * span:
            centre = float(d.mean())
            f = 0.95 * span / (dmax - dmin)
            planes[s, 1:] *= f
            planes[s, 0] = centre + (planes[s, 0] - centre) * f  # a rough recentring; shifted below
            d = planes[s, 0] + planes[s, 1] * xs.ravel()[on] + planes[s, 2] * ys.ravel()[on]
            dmin, dmax = float(d.min()), float(d.max())
        if dmin < lo + 1e-3:
            planes[s, 0] += lo + 1e-3 - dmin
        elif dmax > hi - 1e-3:
            planes[s, 0] -= dmax - (hi - 1e-3)
    return planes


def _lands_in(labels: np.ndarray, s: int, plane: np.ndarray, x_r: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where segment ``s``'s plane ``(a, b, c)`` puts right-view points ``(x_r, y)`` (arrays of one
    band of rows, px): the left-view ``x_l`` solving ``x_r = x_l - d(x_l, y)``, and whether the
    photograph's pixel there belongs to ``s`` (the segment covers the point)."""
    a, b, c = plane
    x_l = (x_r + a + c * y) / (1.0 - b)
    col = np.rint(x_l).astype(np.int64)
    inside = (col >= 0) & (col < labels.shape[1])
    hit = np.zeros_like(inside)
    hit[inside] = labels[np.broadcast_to(y, x_l.shape).astype(np.int64)[inside], col[inside]] == s
    return x_l, hit


def render_pair(cfg: PhotoPairConfig, rng: np.random.Generator) -> Sample:
    """One photo pair: ``left``/``right`` uint8 RGB ``[H,W,3]``, exact ``disp`` float32 ``[H,W]`` (px),
    ``valid`` (disparity inside ``[min_disp, max_disp)``) and exact ``noc`` bool ``[H,W]``."""
    h, w = cfg.height, cfg.width
    wc = w + int(math.ceil(cfg.max_disp)) + 2  # right pixels look up to x + max_disp
    n_photos = photo_count(cfg)
    first = int(rng.integers(n_photos))
    canvas = _crop(rng, _photo(cfg, first), h, wc)
    lo_s, hi_s = cfg.segment_scale
    labels = segments(canvas, math.exp(rng.uniform(math.log(lo_s), math.log(hi_s))))
    planes = _planes(rng, labels, _layout(rng, h, wc, cfg.min_disp, cfg.max_disp - cfg.min_disp), cfg)
    fill = _crop(rng, _photo(cfg, (first + 1 + int(rng.integers(n_photos - 1))) % n_photos), h, w)

    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    own = labels[:, :w]
    disp = planes[own, 0] + planes[own, 1] * xs + planes[own, 2] * ys

    # Right view: per segment, the right pixels its plane maps into it (rows and columns it can reach).
    right = fill.astype(np.float32).copy()
    zr = np.full((h, w), -np.inf)
    rows = [np.nonzero(np.any(labels == s, axis=1))[0] for s in range(len(planes))]
    for s, plane in enumerate(planes):
        if not len(rows[s]):
            continue
        y0, y1 = int(rows[s][0]), int(rows[s][-1]) + 1
        yy, xx = ys[y0:y1], xs[y0:y1]
        x_l, hit = _lands_in(labels, s, plane, xx, yy)
        d = x_l - xx
        win = hit & (d > zr[y0:y1])
        if not win.any():
            continue
        sampled = cv2.remap(canvas, x_l.astype(np.float32), yy.astype(np.float32), cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REFLECT)
        right[y0:y1][win] = sampled[win]
        zr[y0:y1][win] = d[win]

    # Non-occluded: the point lands in the right view and no other segment covers it nearer there.
    x_r = xs - disp
    noc = x_r >= 0
    for s, plane in enumerate(planes):
        if not len(rows[s]):
            continue
        y0, y1 = int(rows[s][0]), int(rows[s][-1]) + 1
        x_l, covers = _lands_in(labels, s, plane, x_r[y0:y1], ys[y0:y1])
        occ = covers & (own[y0:y1] != s) & (x_l - x_r[y0:y1] > disp[y0:y1] + 1e-6)
        noc[y0:y1] &= ~occ

    disp = disp.astype(np.float32)
    valid = (disp >= cfg.min_disp) & (disp < cfg.max_disp)
    return {
        "left": _photometric(rng, canvas[:, :w].copy(), cfg),
        "right": _photometric(rng, right, cfg),
        "disp": disp,
        "valid": valid,
        "noc": noc & valid,
    }


class PhotoStereo(GeneratedStereo):
    """``length`` photo pairs; item ``i`` is ``render_pair(cfg, default_rng([seed, i]))``
    (:class:`~.base.GeneratedStereo`), named ``photo_<seed>_<index>``."""

    name, prefix = "photopairs", "photo"
    config_class = PhotoPairConfig
    render = staticmethod(render_pair)
