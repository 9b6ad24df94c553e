"""What ``stereorisk infer`` writes: the output formats and their file names, the writers (each file
atomic, never replacing an input or, without ``--force``, an existing file), the ``--max-risk``
sparsification and the colour video of a run.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator

import cv2
import numpy as np

from stereorisk.camera.calibration import StereoCalibration, point_cloud, write_ply
from stereorisk.colormap import disparity_to_color, risk_to_color, robust_max
from stereorisk.errors import StereoRiskError
from stereorisk.io import atomic_path, write_depth_png, write_image, write_kitti_disparity, write_npy, write_pfm
from stereorisk.pairs import Pair, PairError, VideoError

FORMATS = ("png16", "pfm", "npy", "color", "risk", "interval", "depth", "ply")


GEOMETRY_FORMATS = ("depth", "ply")  # need a calibration (infer --calib)


# Output names derive from the left image's stem; the suffix keeps a disparity PNG from ever
# replacing an input image when --out is the input folder.
OUTPUT_NAMES = {"png16": "{stem}_disp.png", "pfm": "{stem}_disp.pfm", "npy": "{stem}_disp.npy",
                "color": "{stem}_color.png", "risk": "{stem}_risk.pfm", "risk_color": "{stem}_risk_color.png",
                "interval": "{stem}_lower.pfm", "interval_upper": "{stem}_upper.pfm",
                "depth": "{stem}_depth.pfm", "depth_png": "{stem}_depth.png", "ply": "{stem}.ply",
                "depth_lower": "{stem}_depth_lower.pfm", "depth_upper": "{stem}_depth_upper.pfm"}


# Files a format brings along: the risk map's colour picture comes with the risk PFM, the
# interval's upper end with its lower end, the millimetre PNG with the metre PFM.
COMPANIONS = {"risk": ("risk_color",), "interval": ("interval_upper",), "depth": ("depth_png",)}


@dataclass(frozen=True)
class Geometry:
    """What the depth and point-cloud formats need: the pair's calibration, the farthest point kept
    in a point cloud (m), for its colours the left image ``[H,W,3]`` uint8 and, with an interval,
    the widest relative depth interval a point may have (``infer --max-depth-uncertainty``)."""

    calib: StereoCalibration
    max_depth: float = 100.0
    left: np.ndarray | None = None
    # a point cloud with an interval: drop points whose depth interval is wider than this times their depth
    max_uncertainty: float | None = None


def output_paths(pair: Pair, out_dir: Path, formats: Iterable[str]) -> dict[str, Path]:
    """``{format: path}`` of the files written for ``pair`` (its key's folders kept under ``out_dir``)."""
    formats = list(formats)
    names = [g for f in formats for g in (f, *COMPANIONS.get(f, ()))]
    if "depth" in formats and "interval" in formats:  # depth with error bars: the interval in metres
        names += ["depth_lower", "depth_upper"]
    return {f: out_dir / OUTPUT_NAMES[f].format(stem=pair.stem) for f in names}


def check_targets(pairs: list[Pair], targets: dict[Pair, dict[str, Path]], force: bool) -> None:
    """Refuse outputs that would replace an input image (always) or an existing file (without ``force``)."""
    inputs = {p.resolve() for pair in pairs for p in (pair.left, pair.right)}
    for group in targets.values():
        for path in group.values():
            if path.resolve() in inputs:
                raise PairError(f"{path} is one of the input images and would be overwritten; choose another `out`")
    if not force:
        existing = list(iter_existing(targets.values()))
        if existing:
            raise PairError(f"{len(existing)} output file(s) exist already (e.g. {existing[0]}); "
                            "pass `force` to overwrite or choose another `out`")


def iter_existing(paths: Iterable[dict[str, Path]]) -> Iterator[Path]:
    """The paths among ``paths`` that exist already (a dangling symbolic link counts: it is in the way)."""
    for group in paths:
        for p in group.values():
            if p.exists() or p.is_symlink():
                yield p


def sparsify(disp: np.ndarray, risk: np.ndarray, max_risk: float) -> tuple[np.ndarray, float]:
    """``disp`` ``[H,W]`` with pixels whose risk exceeds ``max_risk`` (px) set to NaN (written as 0 in
    KITTI PNGs, NaN in PFM/NPY, black in colour maps), and the density (% of pixels kept)."""
    keep = np.isfinite(risk) & (risk <= max_risk)
    return np.where(keep, disp, np.float32(np.nan)).astype(np.float32), 100.0 * float(keep.mean())


def write_outputs(disp: np.ndarray, paths: dict[str, Path], color_max: float | None = None,
                  risk: np.ndarray | None = None, exclusive: bool = False, geometry: Geometry | None = None,
                  interval: tuple[np.ndarray, np.ndarray] | None = None) -> None:
    """Write ``disp`` ``[H,W]`` (px) in each requested format (each file atomically; ``exclusive``:
    fail if a file appeared meanwhile, see :func:`~stereorisk.io.atomic_path`); the ``risk``
    format writes ``risk`` ``[H,W]`` (px, the minimum L1 risk) as float PFM and, as ``risk_color``,
    a colour picture of it (:func:`~stereorisk.colormap.risk_to_color`); the ``interval`` format
    writes ``interval`` = ``(lower, upper)`` ``[H,W]`` (px, the density's central interval) as two
    float PFMs. With ``geometry``:
    ``depth`` (PFM, m, NaN where none) and ``depth_png`` (16-bit mm, 0 where none), and ``ply`` (a
    binary coloured point cloud in metres, invalid and far points dropped); with ``interval`` too,
    ``depth_lower``/``depth_upper`` (PFM, m: the depth interval; NaN where none, or where the far end
    reaches infinity) and a per-point ``uncertainty`` (the interval's width, m) in the ``ply``.""" 
    if ("risk" in paths or "risk_color" in paths) and risk is None:
        raise StereoRiskError("the risk format needs a predictor built with risk=True")
    if ("interval" in paths or "interval_upper" in paths) and interval is None:
        raise StereoRiskError("the interval format needs a predictor built with an interval")
    if any(f in paths for f in (*GEOMETRY_FORMATS, "depth_png")) and geometry is None:
        raise StereoRiskError("the depth and ply formats need the pair's calibration (infer --calib FILE)")
    depth = geometry.calib.depth(disp) if geometry is not None else None
    near, far = geometry.calib.depth_interval(*interval) if geometry is not None and interval is not None else (None, None)
    writers: dict[str, Callable[[Path], None]] = {
        "png16": lambda p: write_kitti_disparity(p, disp, exclusive),
        "pfm": lambda p: write_pfm(p, disp, exclusive),
        "npy": lambda p: write_npy(p, disp, exclusive),
        "color": lambda p: write_image(p, disparity_to_color(disp, color_max if color_max is not None else robust_max(disp)),
                                       exclusive),
        "risk": lambda p: write_pfm(p, risk, exclusive),
        "risk_color": lambda p: write_image(p, risk_to_color(risk), exclusive),
        "interval": lambda p: write_pfm(p, interval[0], exclusive),
        "interval_upper": lambda p: write_pfm(p, interval[1], exclusive),
        "depth": lambda p: write_pfm(p, depth, exclusive),
        "depth_png": lambda p: write_depth_png(p, depth, exclusive),
        "ply": lambda p: _write_ply(p, geometry, depth, exclusive, None if near is None else far - near),
        "depth_lower": lambda p: write_pfm(p, near, exclusive),
        "depth_upper": lambda p: write_pfm(p, far, exclusive),
    }
    for fmt, path in paths.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        writers[fmt](path)


def _write_ply(path: Path, geometry: Geometry, depth: np.ndarray, exclusive: bool,
               uncertainty: np.ndarray | None = None) -> None:
    if geometry.left is None or geometry.left.shape[:2] != depth.shape:
        raise StereoRiskError("the ply format needs the left image of the pair for its colours")
    points, colors, width = point_cloud(geometry.calib, depth, geometry.left, geometry.max_depth, uncertainty,
                                        geometry.max_uncertainty)
    with atomic_path(path, exclusive=exclusive) as tmp:
        write_ply(tmp, points, colors, width)



class ColourVideo:
    """A colour video of disparity maps (KITTI devkit colours, ``color_max`` px drawn white in every
    frame), written under a temporary name and renamed by :meth:`close` (``ok``) so an interrupted
    run leaves no video that looks complete."""

    def __init__(self, path: Path, fps: float, color_max: float, exclusive: bool = True) -> None:
        self.path, self.fps, self.color_max = Path(path), fps, color_max
        # exclusive (no --force): a video another run created meanwhile is an error, never replaced
        self._atomic = atomic_path(self.path, exclusive=exclusive)
        self._tmp = self._atomic.__enter__()
        self._writer: cv2.VideoWriter | None = None
        self.frames = 0

    def add(self, disp: np.ndarray) -> None:
        if self._writer is not None and disp.shape != self._shape:  # OpenCV would drop the frame silently
            raise VideoError(f"`video` {self.path}: pair {self.frames + 1} is {disp.shape[1]}x{disp.shape[0]} and the "
                             f"video {self._shape[1]}x{self._shape[0]}; a video holds pairs of one size")
        bgr = cv2.cvtColor(disparity_to_color(disp, self.color_max), cv2.COLOR_RGB2BGR)
        if self._writer is None:
            h, w = self._shape = disp.shape
            self._writer = cv2.VideoWriter(str(self._tmp), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (w, h))
            if not self._writer.isOpened():
                raise OSError(f"OpenCV cannot write an mp4v video to {self.path}")
        self._writer.write(bgr)
        self.frames += 1

    def close(self, ok: bool = True) -> None:
        if self._writer is not None:
            self._writer.release()
        if ok and self.frames:
            self._atomic.__exit__(None, None, None)
        else:  # nothing or an error: the temporary file goes, no video appears
            self._atomic.__exit__(RuntimeError, RuntimeError("aborted"), None)
