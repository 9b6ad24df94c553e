"""Batch inference: find stereo pairs, run a :class:`~stereorisk.runtime.predict.Predictor` over them with
image decoding and output encoding overlapped with compute, and write disparity maps.

Used by ``stereorisk infer`` and ``stereorisk submit``.
"""

from __future__ import annotations

import glob
import queue
import re
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from stereorisk.errors import StereoRiskError
from stereorisk.colormap import disparity_to_color, risk_to_color, robust_max
from stereorisk.io import atomic_path, declared_pair_size as io_declared_pair_size, read_image, write_depth_png, write_image, write_kitti_disparity, write_npy, write_pfm

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff", ".webp")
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

    calib: Any  # stereorisk.camera.calibration.StereoCalibration
    max_depth: float = 100.0
    left: np.ndarray | None = None
    # a point cloud with an interval: drop points whose depth interval is wider than this times their depth
    max_uncertainty: float | None = None


class PairError(StereoRiskError):
    """Inputs that do not form stereo pairs (missing files, unmatched names, nothing found)."""


class NoMorePairs(StereoRiskError):
    """Raised by a ``load`` of :func:`run_pairs` when its source ends before the pairs it listed
    (a video whose header declared more frames than it holds): the run ends there, cleanly."""


@dataclass(frozen=True)
class Pair:
    """A left and a right image; ``key`` is the pair's relative path (``seqA/0001.png``), which
    names its outputs (``OUT/seqA/0001_disp.png``) and matches it with its partner."""

    left: Path
    right: Path
    key: str = ""

    @property
    def stem(self) -> str:
        return str(Path(self.key).with_suffix("")) if self.key else self.left.stem


_MAGIC = re.compile(r"[*?[]")


def _is_image(p: Path) -> bool:
    return p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES


def _glob_keyed(pattern: str) -> tuple[dict[str, Path], int]:
    """Images matching ``pattern``, keyed by what its wildcard components matched (``seq*/left/*.png``
    keys ``seqA/left/0001.png`` as ``seqA/0001.png``: the literal ``left`` is not part of the key)."""
    parts = Path(pattern).parts
    magic = [i for i, part in enumerate(parts) if _MAGIC.search(part)]
    found: dict[str, Path] = {}
    for match in sorted(glob.glob(pattern)):
        p = Path(match)
        if not _is_image(p):
            continue
        mp = p.parts
        if len(mp) != len(parts):  # cannot happen without recursive globbing; refuse rather than guess
            raise PairError(f"cannot key {p} by the components of {pattern!r}")
        found["/".join(mp[i] for i in magic)] = p
    return found, len(magic)


def find_pairs(left: str, right: str) -> list[Pair]:
    """Stereo pairs from two files, two folders (matched by file name) or two glob patterns
    (matched by relative path: what the wildcards matched, so frames of one name in several
    sequence folders stay apart). A path that exists is never read as a pattern.

    Raises :class:`PairError` naming what is missing, unmatched or ambiguous.
    """
    lp, rp = Path(left), Path(right)
    if lp.is_dir() or rp.is_dir():
        if not (lp.is_dir() and rp.is_dir()):
            file_, dir_ = (rp, lp) if lp.is_dir() else (lp, rp)
            raise PairError(f"{dir_} is a folder but {file_} is not; pass two files or two folders")
        lefts = {p.name: p for p in sorted(lp.iterdir()) if _is_image(p)}
        rights = {p.name: p for p in sorted(rp.iterdir()) if _is_image(p)}
        where, how = f"folders {lp} and {rp}", "name"
    elif (not lp.exists() and _MAGIC.search(left)) or (not rp.exists() and _MAGIC.search(right)):
        (lefts, nl), (rights, nr) = _glob_keyed(left), _glob_keyed(right)
        if nl != nr:
            raise PairError(f"patterns {left!r} and {right!r} have different numbers of wildcard components; "
                            "give both sides the same structure, e.g. 'seq*/left/*.png' and 'seq*/right/*.png'")
        where, how = f"patterns {left!r} and {right!r}", "relative path"
    else:
        for p in (lp, rp):
            if not p.exists():
                raise PairError(f"{p}: no such file")
        return [Pair(lp, rp, lp.name)]
    if not lefts:
        raise PairError(f"no images ({', '.join(IMAGE_SUFFIXES)}) found for the left side of the {where}")
    unmatched = sorted(set(lefts) ^ set(rights))
    if unmatched:
        raise PairError(f"{len(unmatched)} image(s) of the {where} have no partner of the same {how} "
                        f"(e.g. {', '.join(unmatched[:3])}); pairs are matched by {how}")
    pairs = [Pair(lefts[k], rights[k], k) for k in sorted(lefts)]
    stems: dict[str, str] = {}
    for pair in pairs:  # a.png and a.jpg would write the same a_disp.png
        other = stems.setdefault(pair.stem, pair.key)
        if other != pair.key:
            raise PairError(f"{other} and {pair.key} would write the same outputs ({pair.stem}_disp.*); "
                            "rename one or run them separately")
    return pairs


def output_paths(pair: Pair, out_dir: Path, formats: Iterable[str]) -> dict[str, Path]:
    """``{format: path}`` of the files written for ``pair`` (its key's folders kept under ``out_dir``)."""
    formats = list(formats)
    names = [g for f in formats for g in (f, *COMPANIONS.get(f, ()))]
    if "depth" in formats and "interval" in formats:  # depth with error bars: the interval in metres
        names += ["depth_lower", "depth_upper"]
    return {f: out_dir / OUTPUT_NAMES[f].format(stem=pair.stem) for f in names}


def sparsify(disp: np.ndarray, risk: np.ndarray, max_risk: float) -> tuple[np.ndarray, float]:
    """``disp`` ``[H,W]`` with pixels whose risk exceeds ``max_risk`` (px) set to NaN (written as 0 in
    KITTI PNGs, NaN in PFM/NPY, black in colour maps), and the density (% of pixels kept)."""
    keep = np.isfinite(risk) & (risk <= max_risk)
    return np.where(keep, disp, np.float32(np.nan)).astype(np.float32), 100.0 * float(keep.mean())


def check_targets(pairs: list[Pair], targets: dict[Pair, dict[str, Path]], force: bool) -> None:
    """Refuse outputs that would replace an input image (always) or an existing file (without ``force``)."""
    inputs = {p.resolve() for pair in pairs for p in (pair.left, pair.right)}
    for group in targets.values():
        for path in group.values():
            if path.resolve() in inputs:
                raise PairError(f"{path} is one of the input images and would be overwritten; choose another --out")
    if not force:
        existing = list(iter_existing(targets.values()))
        if existing:
            raise PairError(f"{len(existing)} output file(s) exist already (e.g. {existing[0]}); "
                            "pass --force to overwrite or choose another --out")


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
    # the depth interval (m): the near end from the disparity's upper end, the far end from its
    # lower end (NaN where that reaches infinity: no finite far bound)
    near, far = (geometry.calib.depth(interval[1]), geometry.calib.depth(interval[0])) \
        if geometry is not None and interval is not None else (None, None)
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
    from stereorisk.camera.calibration import point_cloud, write_ply

    if geometry.left is None or geometry.left.shape[:2] != depth.shape:
        raise StereoRiskError("the ply format needs the left image of the pair for its colours")
    points, colors, width = point_cloud(geometry.calib, depth, geometry.left, geometry.max_depth, uncertainty,
                                        geometry.max_uncertainty)
    with atomic_path(path, exclusive=exclusive) as tmp:
        write_ply(tmp, points, colors, width)


def scaled_size(height: int, width: int, scale: float) -> tuple[int, int]:
    """``(height, width)`` px the model runs at for an input of that size under ``--scale``."""
    return (height, width) if scale == 1.0 else (max(16, round(height * scale)), max(16, round(width * scale)))


def read_pair(pair: "Pair", check: Callable[[int, int], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The pair's images (uint8 RGB ``[H,W,3]``), after what their headers declare: the two sizes
    equal and ``check(height, width)`` passed (e.g. the model's memory check), so that a pair that
    cannot run is refused before either file is decoded."""
    lh, lw = declared_pair_size(pair)
    if check is not None:
        check(lh, lw)
    return read_image(pair.left), read_image(pair.right)


def declared_pair_size(pair: "Pair") -> tuple[int, int]:
    """``(height, width)`` px of a pair from its files' headers (nothing decoded); a ``StereoRiskError``
    when the two differ (the same words as :func:`~stereorisk.runtime.check_pair`)."""
    return io_declared_pair_size(pair.left, pair.right)


def adapted(predict: Callable[[np.ndarray, np.ndarray], tuple], *, swap: bool = False, scale: float = 1.0):
    """``predict`` for pairs that need it (``stereorisk doctor`` says which): ``swap`` exchanges the
    views (the files given as left are the right camera's); ``scale`` < 1 runs the model on the pair
    downscaled by ``scale`` (area filter) and returns maps at the input size in input-resolution
    pixels (disparity and risk divided by ``scale``), for disparities beyond the model's range."""
    import cv2

    def run(left: np.ndarray, right: np.ndarray):
        if swap:
            left, right = right, left
        if scale == 1.0:
            return predict(left, right)
        h, w = left.shape[:2]
        sh, sw = scaled_size(h, w, scale)
        small = [cv2.resize(im, (sw, sh), interpolation=cv2.INTER_AREA) for im in (left, right)]
        out = predict(*small)
        return tuple(None if m is None else cv2.resize(m, (w, h), interpolation=cv2.INTER_LINEAR) / np.float32(scale)
                     for m in out)

    return run


@dataclass
class RunStats:
    frames: int = 0
    compute_s: float = 0.0  # time inside the model only
    wall_s: float = 0.0

    @property
    def ms_per_frame(self) -> float:
        return 1000.0 * self.compute_s / max(self.frames, 1)


def run_pairs(predict: Callable[[np.ndarray, np.ndarray], Any], pairs: list[Pair],
              sink: Callable[[Pair, Any], None], progress: Callable[[int], None] | None = None,
              prefetch: int = 2, load: Callable[[Pair], tuple[np.ndarray, np.ndarray]] | None = None,
              check: Callable[[int, int], None] | None = None) -> RunStats:
    """Predict every pair, calling ``sink(pair, predict(left, right))`` for each, in order.

    ``load(pair)`` reads a pair's images (default: its two files, :func:`read_pair` with ``check``;
    videos: the next frames, called in order, :func:`stereorisk.camera.video.video_pairs`).

    Reading the next pairs and running ``sink`` happen on helper threads while the model computes
    (OpenCV and onnxruntime release the GIL), so a run costs about its pure inference time.
    An exception anywhere stops the run and is re-raised here.
    """
    stats = RunStats()
    t_start = time.perf_counter()
    loaded: queue.Queue = queue.Queue(maxsize=prefetch)
    stop = threading.Event()

    def reader() -> None:
        try:
            for pair in pairs:
                if stop.is_set():
                    return
                try:
                    item = (pair, *(load(pair) if load is not None else read_pair(pair, check)))
                except NoMorePairs:
                    break
                while not stop.is_set():
                    try:
                        loaded.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
        except BaseException as exc:  # noqa: BLE001 - handed to the main thread
            loaded.put(exc)
            return
        loaded.put(None)

    thread = threading.Thread(target=reader, daemon=True)
    thread.start()
    pending = None
    with ThreadPoolExecutor(max_workers=1) as writer:
        try:
            while True:
                item = loaded.get()
                if item is None:
                    break
                if isinstance(item, BaseException):
                    raise item
                pair, left, right = item
                t0 = time.perf_counter()
                disp = predict(left, right)
                stats.compute_s += time.perf_counter() - t0
                if pending is not None:
                    pending.result()  # one write in flight at a time; surfaces write errors
                pending = writer.submit(sink, pair, disp)
                stats.frames += 1
                if progress is not None:
                    progress(stats.frames)
            if pending is not None:
                pending.result()
        finally:
            stop.set()
    stats.wall_s = time.perf_counter() - t_start
    return stats


def iter_existing(paths: Iterable[dict[str, Path]]) -> Iterator[Path]:
    """The paths among ``paths`` that exist already (a dangling symbolic link counts: it is in the way)."""
    for group in paths:
        for p in group.values():
            if p.exists() or p.is_symlink():
                yield p
