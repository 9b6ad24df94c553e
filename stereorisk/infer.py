"""Batch inference: find stereo pairs, run a :class:`~stereorisk.predict.Predictor` over them with
image decoding and output encoding overlapped with compute, and write disparity maps.

Used by ``stereorisk infer`` and ``stereorisk submit``.
"""

from __future__ import annotations

import glob
import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from .colormap import disparity_to_color
from .io import read_image, write_image, write_kitti_disparity, write_npy, write_pfm

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff", ".webp")
FORMATS = ("png16", "pfm", "npy", "color", "risk")
# Output names derive from the left image's stem; the suffix keeps a disparity PNG from ever
# replacing an input image when --out is the input folder.
OUTPUT_NAMES = {"png16": "{stem}_disp.png", "pfm": "{stem}_disp.pfm", "npy": "{stem}_disp.npy",
                "color": "{stem}_color.png", "risk": "{stem}_risk.pfm"}


class PairError(ValueError):
    """Inputs that do not form stereo pairs (missing files, unmatched names, nothing found)."""


@dataclass(frozen=True)
class Pair:
    left: Path
    right: Path

    @property
    def stem(self) -> str:
        return self.left.stem


def _images(paths: Iterable[Path]) -> dict[str, Path]:
    return {p.name: p for p in sorted(paths) if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES}


def find_pairs(left: str, right: str) -> list[Pair]:
    """Stereo pairs from two files, two directories or two glob patterns (matched by file name).

    Raises :class:`PairError` naming what is missing or unmatched.
    """
    lp, rp = Path(left), Path(right)
    is_glob = lambda s: any(c in s for c in "*?[")  # noqa: E731
    if lp.is_dir() or rp.is_dir():
        if not (lp.is_dir() and rp.is_dir()):
            file_, dir_ = (rp, lp) if lp.is_dir() else (lp, rp)
            raise PairError(f"{dir_} is a folder but {file_} is not; pass two files or two folders")
        lefts, rights = _images(lp.iterdir()), _images(rp.iterdir())
        where = f"folders {lp} and {rp}"
    elif is_glob(left) or is_glob(right):
        lefts = _images(Path(p) for p in glob.glob(left))
        rights = _images(Path(p) for p in glob.glob(right))
        where = f"patterns {left!r} and {right!r}"
    else:
        for p in (lp, rp):
            if not p.exists():
                raise PairError(f"{p}: no such file")
        return [Pair(lp, rp)]
    if not lefts:
        raise PairError(f"no images ({', '.join(IMAGE_SUFFIXES)}) found for the left side of the {where}")
    unmatched = sorted(set(lefts) ^ set(rights))
    if unmatched:
        raise PairError(f"{len(unmatched)} image(s) of the {where} have no partner of the same name "
                        f"(e.g. {', '.join(unmatched[:3])}); pairs are matched by file name")
    return [Pair(lefts[n], rights[n]) for n in sorted(lefts)]


def output_paths(pair: Pair, out_dir: Path, formats: Iterable[str]) -> dict[str, Path]:
    """``{format: path}`` of the files written for ``pair``."""
    return {f: out_dir / OUTPUT_NAMES[f].format(stem=pair.stem) for f in formats}


def write_outputs(disp: np.ndarray, paths: dict[str, Path], color_max: float | None = None,
                  risk: np.ndarray | None = None) -> None:
    """Write ``disp`` ``[H,W]`` (px) in each requested format (each file atomically); the ``risk``
    format writes ``risk`` ``[H,W]`` (px, the minimum L1 risk) as float PFM."""
    if "risk" in paths and risk is None:
        raise ValueError("the risk format needs a predictor built with risk=True")
    writers: dict[str, Callable[[Path], None]] = {
        "png16": lambda p: write_kitti_disparity(p, disp),
        "pfm": lambda p: write_pfm(p, disp),
        "npy": lambda p: write_npy(p, disp),
        "color": lambda p: write_image(p, disparity_to_color(disp, color_max)),
        "risk": lambda p: write_pfm(p, risk),
    }
    for fmt, path in paths.items():
        writers[fmt](path)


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
              prefetch: int = 2) -> RunStats:
    """Predict every pair, calling ``sink(pair, predict(left, right))`` for each, in order.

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
                item = (pair, read_image(pair.left), read_image(pair.right))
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
    """The paths among ``paths`` that exist already."""
    for group in paths:
        for p in group.values():
            if p.exists():
                yield p
