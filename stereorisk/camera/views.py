"""The views a rig calibration reads (:func:`calibration_views`): paired as cameras name them
(``left01.jpg`` / ``right01.jpg``, ``cam0/...`` / ``cam1/...``), checked from their files' headers
before anything is decoded, then decoded one pair at a time, so that a calibration holds one pair
and the corners found so far, never every view."""

from __future__ import annotations

import glob
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from stereorisk.pairs import GLOB_MAGIC, PairError, Pair, declared_pair_size, find_pairs, is_image, read_pair
from stereorisk.camera.rig import RigError

MAX_VIEWS = 300  # pairs per calibration: the corner search takes seconds each, and 20-50 varied views are plenty
# Bytes per pixel of one pair while its corners are found: two RGB views, their gray copies, and
# OpenCV's binarised and dilated working images of one view (measured: 10-12 on a 12 MP pair).
BYTES_PER_PAIR_PIXEL = 16
# The words that tell a rig's two cameras apart in file names, tried in this order; each must stand
# on its own (not inside a longer word or number): "left01.jpg", "img_l.png", "cam0/0001.png".
SIDE_TOKENS = (("left", "right"), ("cam0", "cam1"), ("l", "r"), ("0", "1"))


@dataclass(frozen=True)
class CalibrationViews:
    """``(name, left, right)`` RGB uint8 views, decoded one pair at a time as they are iterated;
    ``len()`` is how many will come, ``pairing`` says how the files were paired, ``pairs`` lists
    the ``(left, right)`` file names (for a video: its frame numbers)."""

    count: int
    pairing: str
    pairs: tuple[tuple[str, str], ...]
    read: Callable[[], Iterator[tuple[str, np.ndarray, np.ndarray]]]

    def __len__(self) -> int:
        return self.count

    def __iter__(self) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
        return self.read()


def calibration_views(left: str, right: str, every: int = 15, free_bytes: int | None = None) -> CalibrationViews:
    """The views of two folders, two globs, two files or two videos (every ``every``-th frame pair).

    Image files are paired by name as ``infer`` pairs them, else by name with the side's word
    (:data:`SIDE_TOKENS`) removed, else in sorted order where the counts match (``pairing`` says
    which). Before anything is decoded: at most :data:`MAX_VIEWS` pairs, one size for all (from the
    headers), and one pair's working memory within ``free_bytes`` (default: what this process can
    get). A one-line :class:`PairError` / :class:`RigError` otherwise."""
    from stereorisk.pairs.video import is_video

    if is_video(left):
        return _video_views(Path(left), Path(right), every)
    pairs, pairing = pair_views(left, right)
    if len(pairs) > MAX_VIEWS:
        raise RigError(f"{len(pairs)} pairs; calibrate from at most {MAX_VIEWS} (20-50 varied views are plenty)")
    sizes = [declared_pair_size(pair) for pair in pairs]
    odd = next((i for i, s in enumerate(sizes) if s != sizes[0]), None)
    if odd is not None:
        h0, w0 = sizes[0]
        raise RigError(f"{pairs[odd].left.name}: {sizes[odd][1]}x{sizes[odd][0]} px, the first pair {w0}x{h0}; every "
                       "view must come from the rig at one resolution")
    check_view_memory(*sizes[0], free_bytes)

    def read() -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
        for pair in pairs:
            yield (pair.key, *read_pair(pair))

    return CalibrationViews(len(pairs), pairing, tuple((p.left.name, p.right.name) for p in pairs), read)


def check_view_memory(height: int, width: int, free_bytes: int | None = None) -> None:
    """A one-line RigError when finding the corners of one ``height`` x ``width`` pair would not fit
    in ``free_bytes`` (default: the memory this process can get)."""
    from stereorisk.runtime.bounds import available_memory_bytes

    free = available_memory_bytes() if free_bytes is None else free_bytes
    need = height * width * BYTES_PER_PAIR_PIXEL
    if free is not None and need > free:
        side = math.sqrt(free / need) * 0.9
        raise RigError(f"a {width}x{height} view pair needs about {need / 1e9:.1f} GB to search for the board and "
                       f"{free / 1e9:.1f} GB is free: downscale the views (about {int(width * side)}x{int(height * side)} "
                       "fits) or calibrate on a machine with more memory")


def pair_views(left: str, right: str) -> tuple[list[Pair], str]:
    """``(pairs, how)``: the pairs of two folders, globs or files and how they were paired."""
    try:
        return find_pairs(left, right), "by name"
    except PairError as exc:
        if "no partner" not in str(exc):
            raise
    lefts, rights = _side_files(left), _side_files(right)
    for a, b in SIDE_TOKENS:
        keyed_l, keyed_r = _without_token(lefts, a), _without_token(rights, b)
        if keyed_l is not None and keyed_r is not None and set(keyed_l) == set(keyed_r):
            pairs = [Pair(keyed_l[k], keyed_r[k], keyed_l[k].name) for k in sorted(keyed_l)]
            return pairs, f"by name with {a!r} / {b!r} removed"
    if len(lefts) == len(rights):
        pairs = [Pair(lp, rp, lp.name) for lp, rp in zip(lefts, rights)]
        return pairs, "in sorted order (the names share no side word such as left/right: check the pairs listed)"
    raise PairError(f"{len(lefts)} left and {len(rights)} right views pair neither by name (also with left/right, "
                    "cam0/cam1, l/r or 0/1 removed) nor in order; pass the same views of both cameras")


def _side_files(side: str) -> list[Path]:
    """One side's images, sorted: a folder's, a glob's matches, or the one file."""
    p = Path(side)
    if p.is_dir():
        return sorted(q for q in p.iterdir() if is_image(q))
    if not p.exists() and GLOB_MAGIC.search(side):
        return sorted(q for q in map(Path, glob.glob(side)) if is_image(q))
    return [p] if is_image(p) else []


def _without_token(files: list[Path], token: str) -> dict[str, Path] | None:
    """``{name with token removed: file}`` when every file name holds ``token`` exactly once as a word
    of its own (and the stripped names stay distinct); else None."""
    word = re.compile(rf"(?<![A-Za-z0-9]){re.escape(token)}(?![A-Za-z])" if token.isalpha() or token.startswith("cam")
                      else rf"(?<![A-Za-z0-9]){re.escape(token)}(?![A-Za-z0-9])", re.IGNORECASE)
    keyed: dict[str, Path] = {}
    for f in files:
        rel = f"{f.parent.name}/{f.name}"  # cam0/0001.png: the folder may carry the word
        hits = word.findall(rel)
        if len(hits) != 1:
            return None
        keyed[word.sub("", rel, count=1)] = f
    return keyed if len(keyed) == len(files) and files else None


def _video_views(left: Path, right: Path, every: int) -> CalibrationViews:
    """Every ``every``-th frame pair of two videos, decoded in order (frames between are read and
    dropped: a seek lands on key frames only in some codecs)."""
    from stereorisk.pairs.video import video_pairs

    pairs, load, _ = video_pairs(left, right)
    kept = range(0, len(pairs), every)
    if len(kept) > MAX_VIEWS:
        raise RigError(f"{len(kept)} frame pairs to calibrate from (every {every}th of {len(pairs)}); at most {MAX_VIEWS}: "
                       "pass a larger `every`")

    def read() -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
        for i, pair in enumerate(pairs):
            frames = load(pair)
            if i % every == 0:
                yield (pair.key, *frames)

    names = tuple((f"{left.name}#{i}", f"{right.name}#{i}") for i in kept)
    return CalibrationViews(len(kept), f"frame by frame, one frame pair in {every}", names, read)
