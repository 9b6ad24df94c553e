"""A procedural stereo dataset with exact ground truth: layered, textured planar shapes.

A scene is a slanted background plane plus ``K`` shapes (ellipses, convex polygons, thin bars and
smooth star-shaped blobs), each a plane ``d = a + b*x + c*y`` in *left-image* pixel coordinates,
with a texture painted in the left image's frame. Layers are drawn back to front in ascending
order of disparity (closer surfaces are in front).

- Left view: at each integer pixel, the front-most layer whose (analytic) shape covers it.
- Right view, by exact inverse warping: right pixel ``x_r`` sees layer ``k``'s point at
  ``x_l = (x_r + a + c*y) / (1 - b)`` (solving ``x_r = x_l - d(x_l, y)``); the front-most layer whose
  shape covers ``x_l`` wins and its texture is sampled there (bilinear).
- Ground truth: the disparity of the left pixel's front-most layer (exact), and the non-occluded mask:
  the left point is visible in the right view iff ``x - d >= 0`` and no layer in front of it covers
  the corresponding right pixel — evaluated on the analytic shapes, so it is exact too.
- Photometric differences between the views (gain, bias, gamma, blur, sensor noise) are drawn
  independently per view; textures mix multi-scale (1/f-like) noise, stripes, flat colour,
  gradients, checkerboards and dot clutter, so a model sees textureless, repetitive and natural-ish
  regions.

Everything is drawn from ``numpy.random.default_rng([seed, index])``: a scene depends only on its
seed and index (reproducible, independent of workers and of the order of access).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import cv2
import numpy as np
from torch.utils.data import Dataset

from .base import Sample


@dataclass(frozen=True)
class SyntheticConfig:
    """Scene generator settings. Sizes in pixels; disparities in pixels of the rendered image."""

    height: int = 256
    width: int = 512
    min_disp: float = 0.5
    max_disp: float = 64.0  # exclusive upper bound of every disparity in the scene
    min_layers: int = 3
    max_layers: int = 10
    noise: float = 3.0  # max sensor-noise std, in 0-255 units
    photometric: bool = True  # view-dependent gain / bias / gamma / blur

    def __post_init__(self) -> None:
        if self.height < 8 or self.width < 8:
            raise ValueError(f"synthetic images must be at least 8x8, got {self.height}x{self.width}")
        if not 0 <= self.min_disp < self.max_disp:
            raise ValueError(f"need 0 <= min_disp < max_disp, got {self.min_disp}, {self.max_disp}")
        if not 0 <= self.min_layers <= self.max_layers:
            raise ValueError("need 0 <= min_layers <= max_layers")


# --- textures -------------------------------------------------------------------------------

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


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """One layer's texture ``[h,w,3]`` float32 in 0-255."""
    kind = rng.choice(["noise", "noise", "stripes", "flat", "gradient", "checker", "dots"])
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    c1, c2 = _colour(rng), _colour(rng)
    if kind == "noise":
        t = _noise(rng, h, w, int(rng.integers(3, 7)))
        t = (t - t.min()) / max(float(t.max() - t.min()), 1e-6)
        if rng.random() < 0.5:  # per-channel noise: colourful texture
            t = np.stack([t, _noise(rng, h, w, 4), _noise(rng, h, w, 4)], -1)
            return 255.0 * np.clip(t, 0, 1) * rng.uniform(0.5, 1.0) + rng.uniform(0, 60)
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


def _photometric(rng: np.random.Generator, img: np.ndarray, cfg: SyntheticConfig) -> np.ndarray:
    if cfg.photometric:
        img = img * rng.uniform(0.85, 1.15, 3) + rng.uniform(-12, 12)
        img = 255.0 * (np.clip(img, 0, 255) / 255.0) ** rng.uniform(0.8, 1.25)
        if rng.random() < 0.3:
            img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.3, 0.9))
    if cfg.noise > 0:
        img = img + rng.normal(0, rng.uniform(0, cfg.noise), img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def render_scene(cfg: SyntheticConfig, rng: np.random.Generator) -> Sample:
    """Render one scene: ``left``/``right`` uint8 RGB ``[H,W,3]``, exact ``disp`` float32 ``[H,W]`` (px),
    ``valid`` (all True) and exact ``noc`` bool ``[H,W]``."""
    h, w = cfg.height, cfg.width
    lo, hi = cfg.min_disp, cfg.max_disp
    wc = w + int(math.ceil(hi)) + 2  # texture canvas: right pixels look up to x + max_disp
    span = hi - lo

    # Background: a plane through three corner values in the far half of the range.
    d00, d10, d01 = rng.uniform(lo, lo + 0.5 * span, 3)
    d11 = d10 + d01 - d00
    if not lo <= d11 < hi:
        d10 = d01 = d11 = d00
    b_bg, c_bg = (d10 - d00) / w, (d01 - d00) / h
    layers = [{"plane": (d00, b_bg, c_bg), "shape": None, "tex": _texture(rng, h, wc)}]

    k = int(rng.integers(cfg.min_layers, cfg.max_layers + 1))
    base = np.sort(rng.uniform(lo + 0.15 * span, hi, k))  # ascending: later layers are closer
    for d0 in base:
        r = rng.uniform(0.04, 0.4) * min(h, w)
        cx, cy = rng.uniform(-0.1 * w, wc), rng.uniform(-0.1 * h, 1.1 * h)
        layers.append({
            "plane": _plane(rng, float(d0), cx, cy, 2.5 * r, lo, hi),
            "shape": _shape(rng, cx, cy, r),
            "tex": _texture(rng, h, wc),
        })

    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    # Left view: painter's algorithm at integer pixels.
    top = np.zeros((h, w), np.int32)
    for i, layer in enumerate(layers[1:], start=1):
        top[_inside(layer["shape"], xs, ys)] = i
    planes = np.array([layer["plane"] for layer in layers])  # [L, 3]
    a, b, c = (planes[:, j][top] for j in range(3))
    disp = (a + b * xs + c * ys).astype(np.float32)
    left = np.zeros((h, w, 3), np.float32)
    for i, layer in enumerate(layers):
        m = top == i
        left[m] = layer["tex"][:, :w][m]

    # Right view: exact inverse warp of every layer, front-most covering layer wins.
    right = np.zeros((h, w, 3), np.float32)
    for layer in layers:
        a_k, b_k, c_k = layer["plane"]
        x_l = (xs + a_k + c_k * ys) / (1.0 - b_k)
        cover = np.ones((h, w), bool) if layer["shape"] is None else _inside(layer["shape"], x_l, ys)
        sampled = cv2.remap(layer["tex"], x_l.astype(np.float32), ys.astype(np.float32), cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REFLECT)
        right[cover] = sampled[cover]

    # Non-occluded: the left point lands inside the right image and no closer layer covers it there.
    x_r = xs - disp
    noc = x_r >= 0
    for i, layer in enumerate(layers[1:], start=1):
        a_k, b_k, c_k = layer["plane"]
        in_front = top < i
        if not in_front.any():
            continue
        covers = _inside(layer["shape"], (x_r + a_k + c_k * ys) / (1.0 - b_k), ys)
        noc &= ~(in_front & covers)

    return {
        "left": _photometric(rng, left, cfg),
        "right": _photometric(rng, right, cfg),
        "disp": disp,
        "valid": disp < hi,
        "noc": noc & (disp < hi),
    }


class SyntheticStereo(Dataset):
    """``length`` procedurally generated scenes; item ``i`` is ``render_scene(cfg, default_rng([seed, i]))``.

    Any integer index is accepted (taken modulo ``length``), so samplers may use a running counter.
    """

    name = "synthetic"

    def __init__(self, length: int = 10_000, *, seed: int = 0, config: SyntheticConfig | None = None,
                 transform=None, **overrides: Any) -> None:
        if length < 1:
            raise ValueError(f"length must be >= 1, got {length}")
        base = config or SyntheticConfig()
        self.config = SyntheticConfig(**{**asdict(base), **overrides}) if overrides else base
        self.length, self.seed, self.transform = length, seed, transform

    def __len__(self) -> int:
        return self.length

    def __iter__(self):
        # Explicit, since __getitem__ accepts every integer: the default protocol would never stop.
        return (self[i] for i in range(self.length))

    def __getitem__(self, i: int) -> Sample:
        i = int(i) % self.length
        sample = render_scene(self.config, np.random.default_rng([self.seed, i]))
        sample["name"] = f"synthetic_{self.seed}_{i:06d}"
        return self.transform(sample) if self.transform else sample
