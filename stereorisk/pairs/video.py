"""Stereo frames from two video files or one side-by-side file (``infer``, ``calibrate``).

Frames are read in order by :func:`~stereorisk.infer.loop.run_pairs`'s reader thread, so the model
never waits on decoding (OpenCV releases the GIL); the colour video of the disparity is written by
its writer thread (:class:`~stereorisk.infer.outputs.ColourVideo`). Video files are untrusted like images: the frame size and count are checked before
anything is decoded.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from stereorisk.errors import StereoRiskError
from stereorisk.io import MAX_IMAGE_PIXELS
from stereorisk.pairs.files import NoMorePairs, Pair

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")
MAX_FRAMES = 1_000_000
# The fewest bytes a frame takes in any container (an index entry alone is 4-16 bytes, and frame
# data follows): a header that declares more frames than its file could hold is lying (a 17 KB
# AVI declaring 999,999 frames cost 103 s and 961 MB before its first frame failed).
MIN_FRAME_BYTES = 8


class VideoError(StereoRiskError):
    """A video that cannot be read as stereo frames; the message says why."""


def is_video(path: str | Path) -> bool:
    return Path(path).suffix.lower() in VIDEO_SUFFIXES and Path(path).is_file()


def frame_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` px a video declares (checked as :func:`video_pairs` checks it)."""
    reader = _Reader(Path(path))
    reader.cap.release()
    return reader.size


class _Reader:
    """Sequential RGB frames of one video file, after checking its declared size and length."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.cap = cv2.VideoCapture(str(path))
        if not self.cap.isOpened():
            raise VideoError(f"{path}: OpenCV cannot open it as a video")
        w, h = int(self.cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(self.cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self.count = int(self.cap.get(cv2.CAP_PROP_FRAME_COUNT))
        self.fps = float(self.cap.get(cv2.CAP_PROP_FPS)) or 10.0
        if not (0 < w * h <= MAX_IMAGE_PIXELS) or not 0 < self.count <= MAX_FRAMES:
            raise VideoError(f"{path}: declares {w}x{h} px and {self.count} frames; not a video stereorisk reads "
                             f"(at most {MAX_IMAGE_PIXELS / 1e6:.0f} MP and {MAX_FRAMES:,} frames)")
        size = path.stat().st_size
        if self.count * MIN_FRAME_BYTES > size:
            raise VideoError(f"{path}: declares {self.count:,} frames in {size:,} bytes, more than the file can hold; "
                             "the header is broken: re-encode the video")
        self.size = (w, h)
        self.index = 0
        self.short = False

    def next(self) -> np.ndarray:
        ok, frame = self.cap.read()
        if not ok or frame is None:
            if self.index == 0:
                raise VideoError(f"{self.path}: OpenCV decodes no frame of it; re-encode the video")
            self.short = True  # fewer frames than declared: the run ends with the last one (infer says so)
            raise NoMorePairs(f"{self.path}: ended after {self.index} of the {self.count} frames its header declares")
        self.index += 1
        return cv2.cvtColor(frame, cv2.COLOR_BGR2RGB) if frame.ndim == 3 else cv2.cvtColor(frame, cv2.COLOR_GRAY2RGB)


def _open(left: Path, right: Path | None, sbs: bool) -> list[_Reader]:
    """The checked readers of one stereo recording: two files, or one side-by-side file (``sbs``)."""
    if sbs and right is not None:
        raise VideoError("`sbs` reads both views from one side-by-side video: pass only that file")
    if not sbs and right is None:
        raise VideoError(f"{left} is a video: pass the right view's video too, or `sbs` for one side-by-side file")
    if right is not None and not is_video(right):  # OpenCV would open an image as a "video" of -2^63 frames
        raise VideoError(f"{left} is a video and {right} is not ({', '.join(VIDEO_SUFFIXES)}); pass the right view's video")
    readers = [_Reader(left)] + ([_Reader(right)] if right is not None else [])
    if len(readers) == 2:
        (a, b) = readers
        if a.size != b.size or a.count != b.count:
            raise VideoError(f"{left} ({a.size[0]}x{a.size[1]}, {a.count} frames) and {right} ({b.size[0]}x{b.size[1]}, "
                             f"{b.count} frames) differ; pass the two views of one recording")
    elif readers[0].size[0] % 2:
        raise VideoError(f"{left}: a side-by-side video needs an even width, got {readers[0].size[0]}")
    return readers


def _next_pair(readers: list[_Reader]) -> tuple[np.ndarray, np.ndarray]:
    if len(readers) == 2:
        return readers[0].next(), readers[1].next()
    frame = readers[0].next()
    half = frame.shape[1] // 2
    return np.ascontiguousarray(frame[:, :half]), np.ascontiguousarray(frame[:, half:])


def video_pairs(left: Path, right: Path | None, sbs: bool = False) -> tuple[list[Pair], Callable[[Pair], tuple], float]:
    """``(pairs, load, fps)`` for :func:`~stereorisk.camera.infer.run_pairs`: one pair per frame, keyed
    ``STEM/NNNNNN`` (outputs ``OUT/STEM/NNNNNN_disp.png``), ``load(pair)`` returning the next frame's
    ``(left, right)`` (call in order). ``sbs``: ``left`` holds both views side by side (left half =
    left view) and ``right`` is None."""
    readers = _open(left, right, sbs)
    n = readers[0].count
    # outputs go to OUT/STEM/: a stem such as ".." (the file "...mp4") must not climb out of OUT
    stem = left.stem if left.stem.strip(". ") else "video"
    pairs = [Pair(left, right or left, key=f"{stem}/{i:06d}.png") for i in range(n)]
    return pairs, lambda pair: _next_pair(readers), readers[0].fps


def first_frame(left: Path, right: Path | None, sbs: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The first stereo frame ``(left, right)`` (RGB uint8) of what :func:`video_pairs` reads, from
    readers of its own (a run's readers stay at their frame): what ``infer`` checks before a run."""
    readers = _open(left, right, sbs)
    try:
        return _next_pair(readers)
    finally:
        for reader in readers:
            reader.cap.release()


class FrameRange:
    """Stereo frames of a recording from frame ``start`` on (:func:`open_range`): what a Ray actor
    decodes for its share of a video. Frames before ``start`` are grabbed, not converted, so frame
    ``start + i`` is the frame a sequential read (:func:`video_pairs`) gives, bit for bit."""

    def __init__(self, readers: list[_Reader], start: int) -> None:
        self.readers = readers
        for _ in range(start):  # decoding in order: a seek lands on a key frame in some codecs
            for reader in readers:
                if not reader.cap.grab():
                    raise NoMorePairs(f"{reader.path}: ended before frame {start}")
                reader.index += 1

    def next_pair(self) -> tuple[np.ndarray, np.ndarray]:
        return _next_pair(self.readers)

    def close(self) -> None:
        for reader in self.readers:
            reader.cap.release()


def open_range(left: Path, right: Path | None, sbs: bool, start: int) -> FrameRange:
    """The checked readers of a recording (as :func:`video_pairs` opens it) at frame ``start``."""
    return FrameRange(_open(left, right, sbs), start)
