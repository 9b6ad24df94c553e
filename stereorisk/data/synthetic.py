"""A procedural stereo dataset with exact ground truth: photograph-textured planar scenes.

A scene is a set of planar layers, each ``d = a + b*x + c*y`` in *left-image* pixel coordinates with
a texture painted in the left image's frame, and a shape (or none: an unbounded plane):

- a far background plane (sky-like low texture or a photograph);
- often a ground plane slanted toward the camera (a floor or a road: disparity growing linearly
  toward the bottom of the image, zero-crossing above the horizon so the background shows there);
- sometimes a side wall (disparity growing toward one image side);
- objects (ellipses, convex polygons, bars, star-shaped blobs), some standing on the ground at the
  row where the ground has their disparity, some near the camera (large and with large disparity);
- thin structures (poles and wires, 1-6 px wide).

Visibility is a z-buffer on the exact planes (the layer with the largest disparity wins), so layers
may intersect and slanted planes occlude correctly:

- Left view: at each integer pixel, the covering layer with the largest disparity.
- Right view, by exact inverse warping: right pixel ``x_r`` sees layer ``k``'s point at
  ``x_l = (x_r + a + c*y) / (1 - b)`` (solving ``x_r = x_l - d(x_l, y)``); among the layers whose
  shape covers ``x_l`` the one with the largest disparity there wins, its texture sampled (bilinear).
- Ground truth: the winning layer's disparity (exact), and the non-occluded mask: the left point is
  visible in the right view iff ``x - d >= 0`` and no other layer covers the same right-view point
  with a larger disparity, evaluated on the analytic shapes and planes, so it is exact too.

Disparities follow a depth-like distribution: most pixels lie in the lower half of the range (far
background, the ground's upper part, most objects), a minority of near objects and the ground's
bottom rows reach the top of the range (with the default 0-192 px, most pixels below ~100 px, some
up to 190). Textures mix photographs bundled with scikit-image (random crop, scale, rotation, tint
and contrast; never its stereo pair, which is kept for independent evaluation), multi-scale
(1/f-like) noise, flat and gradient regions (low texture), tiled patches, stripes and checkerboards
(repeated texture) and dot clutter. Each view gets its own photometric distortions: gain, bias,
gamma, vignetting, a low-frequency brightness field (view-dependent shading), blur and
signal-dependent sensor noise.

Everything is drawn from ``numpy.random.default_rng([seed, index])``: a scene depends only on its
seed and index (reproducible, independent of workers and of the order of access; the photographs
are fixed files of the installed scikit-image).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from stereorisk.errors import StereoRiskError
from stereorisk.data.base import GeneratedStereo, Sample

# scikit-image's bundled photographs (public domain / CC0, see skimage/data/README.txt) used as
# textures. Deliberately absent: motorcycle_left/right (a real stereo pair with ground truth: real
# pairs are for independent evaluation only) and synthetic drawings.
PHOTOS = ("astronaut", "brick", "camera", "cell", "chelsea", "clock", "coffee", "coins", "grass", "gravel",
          "hubble_deep_field", "immunohistochemistry", "moon", "page", "retina", "rocket", "text")


@dataclass(frozen=True)
class SyntheticConfig:
    """Scene generator settings. Sizes in pixels; disparities in pixels of the rendered image."""

    height: int = 256
    width: int = 512
    min_disp: float = 0.5
    max_disp: float = 192.0  # exclusive upper bound of every disparity in the scene
    min_layers: int = 3  # objects (besides background, ground, wall and thin structures)
    max_layers: int = 10
    max_thin: int = 4  # thin structures (poles, wires) per scene: 0..max_thin
    noise: float = 3.0  # max sensor-noise std at mid-grey, in 0-255 units
    photometric: bool = True  # view-dependent gain / bias / gamma / vignetting / shading / blur
    photos: bool = True  # photograph textures (needs scikit-image); False: procedural only
    ground_prob: float = 0.7  # probability of a ground plane
    wall_prob: float = 0.25  # probability of a side wall
    near_prob: float = 0.3  # share of objects near the camera (upper half of the range)

    def __post_init__(self) -> None:
        if self.height < 8 or self.width < 8:
            raise StereoRiskError(f"synthetic images must be at least 8x8, got {self.height}x{self.width}")
        if not 0 <= self.min_disp < self.max_disp:
            raise StereoRiskError(f"need 0 <= min_disp < max_disp, got {self.min_disp}, {self.max_disp}")
        if not 0 <= self.min_layers <= self.max_layers or self.max_thin < 0:
            raise StereoRiskError("need 0 <= min_layers <= max_layers and max_thin >= 0")
        for f in ("ground_prob", "wall_prob", "near_prob"):
            if not 0.0 <= getattr(self, f) <= 1.0:
                raise StereoRiskError(f"{f} must be in [0, 1], got {getattr(self, f)}")


# --- textures -------------------------------------------------------------------------------

@functools.lru_cache(maxsize=1)
def _photos() -> tuple[np.ndarray, ...]:
    """scikit-image's bundled photographs as float32 RGB ``[H,W,3]`` 0-255 (read once per process)."""
    try:
        import skimage.data
    except ImportError:
        raise StereoRiskError("the synthetic scenes' photograph textures need scikit-image (no PyTorch): pip install "
                              "scikit-image, or pass `textures` procedural (SyntheticConfig(photos=False))") from None
    out = []
    for name in PHOTOS:
        img = np.asarray(getattr(skimage.data, name)())  # files inside the wheel: nothing is downloaded
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=-1)
        out.append(np.ascontiguousarray(img[..., :3], dtype=np.float32))
    return tuple(out)


def _colour(rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(0, 255, 3).astype(np.float32)


def _noise(rng: np.random.Generator, h: int, w: int, octaves: int) -> np.ndarray:
    """Multi-scale value noise ``[h,w]`` in ~[0,1], amplitude ~ scale (a 1/f-like spectrum)."""
    out = np.zeros((h, w), np.float32)
    total = 0.0
    for o in range(octaves):
        s = 2 ** (o + rng.integers(0, 2))
        amp = s ** rng.uniform(0.5, 1.2)
        small = rng.random((h // s + 2, w // s + 2)).astype(np.float32)
        out += amp * cv2.resize(small, (w + 2 * s, h + 2 * s), interpolation=cv2.INTER_CUBIC)[s : s + h, s : s + w]
        total += amp
    return out / total


def _photo(rng: np.random.Generator, h: int, w: int, min_contrast: float = 0.25) -> np.ndarray:
    """A random similarity-warped crop of a bundled photograph, re-coloured: ``[h,w,3]`` 0-255."""
    src = _photos()[int(rng.integers(len(PHOTOS)))]
    sh, sw = src.shape[:2]
    scale = math.exp(rng.uniform(math.log(0.3), math.log(2.5)))  # output px per photo px
    angle = rng.uniform(-180, 180) if rng.random() < 0.4 else rng.uniform(-15, 15)
    m = cv2.getRotationMatrix2D((rng.uniform(0, sw), rng.uniform(0, sh)), angle, scale)
    m[:, 2] += (w / 2 - rng.uniform(0, sw), h / 2 - rng.uniform(0, sh))  # random part of the photo
    img = cv2.warpAffine(src, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
    if rng.random() < 0.3:
        img = img[..., rng.permutation(3)]
    grey = img.mean(-1, keepdims=True)
    if rng.random() < 0.3:  # grey photograph tinted with a random colour
        img = grey * (_colour(rng) / 255.0 * 1.5 + 0.25)
    mean = float(img.mean())
    contrast = rng.uniform(min_contrast, 1.3)  # low contrast gives weakly textured regions
    img = mean + contrast * (img - mean)
    img = img * rng.uniform(0.7, 1.3, 3) + rng.uniform(-40, 40)
    return img.astype(np.float32)


def _texture(rng: np.random.Generator, h: int, w: int, photos: bool = True, large: bool = False) -> np.ndarray:
    """One layer's texture ``[h,w,3]`` float32 in 0-255.

    ``large``: for surfaces that fill much of the image (ground, walls): mostly textured, as real
    floors and roads are; a textureless plane over the whole image would teach nothing but guessing.
    """
    kinds = ["noise", "stripes", "flat", "gradient", "checker", "dots", "tiled"]
    weights = np.array([0.25, 0.03, 0.01, 0.01, 0.02, 0.0, 0.1] if large else [0.2, 0.08, 0.1, 0.1, 0.05, 0.05, 0.07])
    if photos:
        kinds.append("photo")
        weights = np.append(weights, 0.55 if large else 0.5)
    kind = kinds[int(rng.choice(len(kinds), p=weights / weights.sum()))]
    if kind == "photo":
        tex = _photo(rng, h, w, min_contrast=0.5 if large else 0.25)
        if rng.random() < 0.3:
            tex = tex + rng.normal(0, rng.uniform(0, 4), (h, w, 1))
        return np.clip(tex, 0, 255).astype(np.float32)
    if kind == "tiled":  # a small patch repeated: the ambiguity of brick walls and fences
        ph, pw = (int(v) for v in rng.integers(6, 40, 2))
        patch = _photo(rng, ph, pw) if photos and rng.random() < 0.7 else _texture(rng, ph, pw, photos=False)
        reps = (h // ph + 1, w // pw + 1, 1)
        tex = np.tile(patch, reps)[:h, :w]
        return np.clip(tex + rng.normal(0, rng.uniform(0, 4), (h, w, 1)), 0, 255).astype(np.float32)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    c1, c2 = _colour(rng), _colour(rng)
    if kind == "noise":
        t = _noise(rng, h, w, int(rng.integers(3, 7)))
        t = (t - t.min()) / max(float(t.max() - t.min()), 1e-6)
        if rng.random() < 0.5:  # per-channel noise: colourful texture
            t = np.stack([t, _noise(rng, h, w, 4), _noise(rng, h, w, 4)], -1)
            return (255.0 * np.clip(t, 0, 1) * rng.uniform(0.5, 1.0) + rng.uniform(0, 60)).astype(np.float32)
        t = t[..., None]
    elif kind == "stripes":
        theta, period = rng.uniform(0, math.pi), rng.uniform(3, 40)
        t = 0.5 + 0.5 * np.sin(2 * math.pi * (xx * math.cos(theta) + yy * math.sin(theta)) / period + rng.uniform(0, 6.3))
        t = (t > 0.5).astype(np.float32)[..., None] if rng.random() < 0.5 else t[..., None]
    elif kind == "flat":
        t = np.zeros((h, w, 1), np.float32)
    elif kind == "gradient":
        theta = rng.uniform(0, 2 * math.pi)
        t = xx * math.cos(theta) + yy * math.sin(theta)
        t = ((t - t.min()) / max(float(t.max() - t.min()), 1e-6))[..., None]
    elif kind == "checker":
        s = rng.uniform(4, 32)
        t = (((xx // s) + (yy // s)) % 2).astype(np.float32)[..., None]
    else:  # dots: clutter of small discs
        img = np.zeros((h, w), np.float32)
        for _ in range(int(rng.integers(20, 200))):
            cv2.circle(img, (int(rng.integers(0, w)), int(rng.integers(0, h))), int(rng.integers(1, 8)),
                       float(rng.random()), -1)
        t = img[..., None]
    tex = c1 + (c2 - c1) * t
    if rng.random() < 0.7:  # low-frequency shading + fine grain, so few regions are perfectly flat
        tex = tex * (0.6 + 0.8 * _noise(rng, h, w, 3)[..., None]) + rng.normal(0, rng.uniform(0, 6), (h, w, 1))
    return np.clip(tex, 0, 255).astype(np.float32)


# --- shapes: analytic masks evaluated at arbitrary (x, y) -------------------------------------

def _shape(rng: np.random.Generator, cx: float, cy: float, r: float) -> dict[str, Any]:
    kind = rng.choice(["ellipse", "polygon", "bar", "blob"])
    theta = rng.uniform(0, math.pi)
    if kind == "ellipse":
        return {"kind": kind, "c": (cx, cy), "theta": theta, "axes": (r, r * rng.uniform(0.3, 1.0))}
    if kind == "bar":
        return {"kind": "ellipse_box", "c": (cx, cy), "theta": theta, "axes": (r * rng.uniform(1, 2.5), r * rng.uniform(0.03, 0.15))}
    if kind == "polygon":  # vertices on an ellipse in angular order: always convex
        k = int(rng.integers(3, 9))
        ang = np.sort(rng.uniform(0, 2 * math.pi, k))
        a, b = r, r * rng.uniform(0.4, 1.0)
        px = a * np.cos(ang) * math.cos(theta) - b * np.sin(ang) * math.sin(theta) + cx
        py = a * np.cos(ang) * math.sin(theta) + b * np.sin(ang) * math.cos(theta) + cy
        return {"kind": kind, "pts": np.stack([px, py], 1)}
    n = int(rng.integers(2, 6))  # blob: radius r(phi) = r (1 + sum a_k cos(k phi + p_k)) > 0
    amps = rng.uniform(0, 0.5 / n, n)
    return {"kind": kind, "c": (cx, cy), "r": r, "amps": amps, "phases": rng.uniform(0, 2 * math.pi, n)}


def _inside(shape: dict[str, Any], x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Boolean mask of points ``(x, y)`` (any shape of arrays) inside the shape."""
    kind = shape["kind"]
    if kind in ("ellipse", "ellipse_box"):
        (cx, cy), t, (a, b) = shape["c"], shape["theta"], shape["axes"]
        u = (x - cx) * math.cos(t) + (y - cy) * math.sin(t)
        v = -(x - cx) * math.sin(t) + (y - cy) * math.cos(t)
        if kind == "ellipse_box":
            return (np.abs(u) <= a) & (np.abs(v) <= b)
        return (u / a) ** 2 + (v / b) ** 2 <= 1.0
    if kind == "polygon":
        pts = shape["pts"]
        inside = np.ones(np.shape(x), bool)
        for i in range(len(pts)):  # counter-clockwise convex polygon: left of every edge
            (x0, y0), (x1, y1) = pts[i], pts[(i + 1) % len(pts)]
            inside &= (x1 - x0) * (y - y0) - (y1 - y0) * (x - x0) >= 0
        return inside
    cx, cy = shape["c"]
    rho = np.hypot(x - cx, y - cy)
    phi = np.arctan2(y - cy, x - cx)
    rad = np.ones_like(phi)
    for k, (a, p) in enumerate(zip(shape["amps"], shape["phases"]), start=1):
        rad += a * np.cos(k * phi + p)
    return rho <= shape["r"] * rad


# --- planes -------------------------------------------------------------------------------------

def _plane(rng: np.random.Generator, d0: float, cx: float, cy: float, extent: float, lo: float, hi: float):
    """Plane ``(a, b, c)`` with ``d(cx, cy) = d0`` that stays inside ``[lo, hi)`` within ``extent`` px."""
    margin = max(min(d0 - lo, hi - d0) - 1e-3, 0.0)
    s = min(0.15, margin / max(2.0 * extent, 1.0))
    b, c = rng.uniform(-s, s, 2)
    return d0 - b * cx - c * cy, b, c


def _object_disparity(rng: np.random.Generator, lo: float, span: float, near_prob: float) -> float:
    """Depth-like: most objects in the lower half of the range (denser toward far), some near."""
    if rng.random() < near_prob:
        return lo + span * rng.uniform(0.45, 0.99)
    return lo + span * (0.04 + 0.5 * rng.random() ** 1.5)


def _plane_disp(plane: tuple[float, float, float], x: np.ndarray, y: np.ndarray) -> np.ndarray:
    a, b, c = plane
    return a + b * x + c * y


def _photometric(rng: np.random.Generator, img: np.ndarray, cfg: SyntheticConfig) -> np.ndarray:
    """One view's camera: gain/bias/gamma, vignetting, view-dependent shading, blur, sensor noise."""
    h, w = img.shape[:2]
    if cfg.photometric:
        # Exposure differs more between two cameras than white balance does.
        img = img * (rng.uniform(0.85, 1.15) * rng.uniform(0.96, 1.04, 3)) + rng.uniform(-12, 12)
        img = 255.0 * (np.clip(img, 0, 255) / 255.0) ** rng.uniform(0.8, 1.25)
        if rng.random() < 0.5:  # vignetting around a slightly off-centre point
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
            cx, cy = w * rng.uniform(0.4, 0.6), h * rng.uniform(0.4, 0.6)
            r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / (0.25 * (h * h + w * w))
            img = img * (1.0 - rng.uniform(0.05, 0.4) * r2)[..., None]
        if rng.random() < 0.4:  # non-Lambertian: a smooth brightness field differing between the views
            img = img * (1.0 + rng.uniform(0.03, 0.15) * (2.0 * _noise(rng, h, w, 2) - 1.0))[..., None]
        if rng.random() < 0.3:
            img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), rng.uniform(0.3, 0.9))
    if cfg.noise > 0:  # shot + read noise: std grows with brightness, cfg.noise at mid-grey
        std = rng.uniform(0, cfg.noise) * np.sqrt(np.clip(img, 0, 255) / 128.0 + 0.1)
        img = img + rng.normal(0, 1, img.shape) * std
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _scene_layers(cfg: SyntheticConfig, rng: np.random.Generator, wc: int) -> list[dict[str, Any]]:
    """The scene's layers: ``{"plane": (a, b, c), "shape": dict | None, "tex": [h, wc, 3]}``."""
    h, w = cfg.height, cfg.width
    lo, hi = cfg.min_disp, cfg.max_disp
    span = hi - lo

    def tex(large: bool = False) -> np.ndarray:
        return _texture(rng, h, wc, cfg.photos, large)

    # Far background: nearly fronto-parallel, in the range's lowest tenth; sometimes a sky-like
    # low-texture gradient (at low disparity, where real scenes have their textureless regions).
    d_bg = lo + 0.1 * span * rng.random()
    bg = _plane(rng, d_bg, w / 2, h / 2, max(w, h), lo, lo + 0.1 * span + 1e-3)
    layers = [{"plane": bg, "shape": None, "tex": tex(large=rng.random() < 0.8)}]

    ground = None
    if rng.random() < cfg.ground_prob:
        # d = d_h at the horizon row, growing linearly to d_bottom at the last row; a slight roll.
        y_h = h * rng.uniform(-0.1, 0.6)
        d_bottom = lo + span * rng.uniform(0.15, 0.9)
        c = (d_bottom - d_bg) / (h - 1 - y_h)
        b = float(np.clip(rng.uniform(-0.3, 0.3) * c, -0.15, 0.15))  # 1 - b stays far from 0
        a = d_bg - c * y_h - b * w / 2
        worst = a + max(0.0, b * (w - 1)) + c * (h - 1)  # largest disparity in the image
        if worst >= hi:
            a -= worst - hi + 1e-3
        ground = (a, b, c)
        layers.append({"plane": ground, "shape": None, "tex": tex(large=True)})
    if rng.random() < cfg.wall_prob:
        # A side wall: disparity grows toward the left or the right image border.
        side = rng.choice([-1.0, 1.0])
        d_edge = lo + span * rng.uniform(0.1, 0.7)
        b = side * rng.uniform(0.05, 0.4) * (d_edge - d_bg) / (0.5 * w)
        x_edge = 0.0 if side < 0 else w - 1.0
        layers.append({"plane": (d_edge - b * x_edge, b, 0.0), "shape": None, "tex": tex(large=True)})

    for _ in range(int(rng.integers(cfg.min_layers, cfg.max_layers + 1))):
        d0 = _object_disparity(rng, lo, span, cfg.near_prob)
        r = min(h, w) * rng.uniform(0.04, 0.25) * (0.6 + 1.2 * (d0 - lo) / span)  # near objects are larger
        cx = rng.uniform(-0.1 * w, w + 0.5 * d0)  # right-view content comes from x up to w + d
        cy = rng.uniform(-0.1 * h, 1.1 * h)
        if ground is not None and rng.random() < 0.5:  # stand on the ground where it has this disparity
            a, b, c = ground
            y_base = (d0 - a - b * cx) / c
            if 0 <= y_base < 1.3 * h:
                cy = y_base - 0.8 * r
        layers.append({"plane": _plane(rng, d0, cx, cy, 2.5 * r, lo, hi), "shape": _shape(rng, cx, cy, r),
                       "tex": tex()})

    for _ in range(int(rng.integers(0, cfg.max_thin + 1))):  # thin structures: poles (near vertical) and wires
        d0 = _object_disparity(rng, lo, span, cfg.near_prob)
        pole = rng.random() < 0.6
        theta = math.pi / 2 + rng.uniform(-0.15, 0.15) if pole else rng.uniform(-0.3, 0.3)
        length, width = rng.uniform(0.3, 1.2) * (h if pole else w), rng.uniform(0.7, 3.0)
        cx, cy = rng.uniform(0, w + 0.5 * d0), rng.uniform(0, h)
        layers.append({"plane": _plane(rng, d0, cx, cy, length, lo, hi),
                       "shape": {"kind": "ellipse_box", "c": (cx, cy), "theta": theta, "axes": (length, width)},
                       "tex": tex()})
    return layers


def render_scene(cfg: SyntheticConfig, rng: np.random.Generator) -> Sample:
    """Render one scene: ``left``/``right`` uint8 RGB ``[H,W,3]``, exact ``disp`` float32 ``[H,W]`` (px),
    ``valid`` (disparity inside ``[min_disp, max_disp)``) and exact ``noc`` bool ``[H,W]``."""
    h, w = cfg.height, cfg.width
    wc = w + int(math.ceil(cfg.max_disp)) + 2  # texture canvas: right pixels look up to x + max_disp
    layers = _scene_layers(cfg, rng, wc)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)

    # Left view: z-buffer at integer pixels (largest disparity = closest surface wins).
    disp = np.full((h, w), -np.inf)
    top = np.zeros((h, w), np.int32)
    for i, layer in enumerate(layers):
        d = _plane_disp(layer["plane"], xs, ys)
        win = d > disp
        if layer["shape"] is not None:
            win &= _inside(layer["shape"], xs, ys)
        top[win], disp[win] = i, d[win]
    left = np.zeros((h, w, 3), np.float32)
    for i, layer in enumerate(layers):
        m = top == i
        left[m] = layer["tex"][:, :w][m]

    # Right view: exact inverse warp of every layer, z-buffered on the disparity at the warped point.
    right = np.zeros((h, w, 3), np.float32)
    zr = np.full((h, w), -np.inf)
    for layer in layers:
        a_k, b_k, c_k = layer["plane"]
        x_l = (xs + a_k + c_k * ys) / (1.0 - b_k)
        d = x_l - xs  # the layer's disparity at the point that lands on this right pixel
        win = d > zr
        if layer["shape"] is not None:
            win &= _inside(layer["shape"], x_l, ys)
        sampled = cv2.remap(layer["tex"], x_l.astype(np.float32), ys.astype(np.float32), cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REFLECT)
        right[win], zr[win] = sampled[win], d[win]

    # Non-occluded: the left point lands inside the right image and no other layer covers that
    # right-view point with a larger disparity (1e-6 px: a plane never occludes itself).
    x_r = xs - disp
    noc = x_r >= 0
    for i, layer in enumerate(layers):
        a_k, b_k, c_k = layer["plane"]
        x_l = (x_r + a_k + c_k * ys) / (1.0 - b_k)
        occ = (top != i) & (x_l - x_r > disp + 1e-6)
        if layer["shape"] is not None:
            occ &= _inside(layer["shape"], x_l, ys)
        noc &= ~occ

    disp = disp.astype(np.float32)
    valid = (disp >= cfg.min_disp) & (disp < cfg.max_disp)
    return {
        "left": _photometric(rng, left, cfg),
        "right": _photometric(rng, right, cfg),
        "disp": disp,
        "valid": valid,
        "noc": noc & valid,
    }


class SyntheticStereo(GeneratedStereo):
    """``length`` procedurally generated scenes; item ``i`` is ``render_scene(cfg, default_rng([seed, i]))``
    (:class:`~.base.GeneratedStereo`), named ``synthetic_<seed>_<index>``."""

    name = prefix = "synthetic"
    config_class = SyntheticConfig
    render = staticmethod(render_scene)
