"""Stereo pairs from image files: two files, two folders matched by file name, or two glob patterns
matched by relative path; their sizes from the headers and their pixels, decoded only after a check.

Used by ``infer``, ``submit`` and ``calibrate`` alike (untrusted inputs: nothing is decoded before the
headers' sizes were checked).
"""

from __future__ import annotations

import glob
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from stereorisk.errors import StereoRiskError
from stereorisk.io import declared_pair_size as io_declared_pair_size, read_image

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff", ".webp")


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


# the characters that make an argument a glob pattern (a path that exists is never read as one)
GLOB_MAGIC = re.compile(r"[*?[]")


def is_image(p: Path) -> bool:
    """Whether ``p`` is a file with an image suffix (:data:`IMAGE_SUFFIXES`)."""
    return p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES


def _glob_keyed(pattern: str) -> tuple[dict[str, Path], int]:
    """Images matching ``pattern``, keyed by what its wildcard components matched (``seq*/left/*.png``
    keys ``seqA/left/0001.png`` as ``seqA/0001.png``: the literal ``left`` is not part of the key)."""
    parts = Path(pattern).parts
    magic = [i for i, part in enumerate(parts) if GLOB_MAGIC.search(part)]
    found: dict[str, Path] = {}
    for match in sorted(glob.glob(pattern)):
        p = Path(match)
        if not is_image(p):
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
        lefts = {p.name: p for p in sorted(lp.iterdir()) if is_image(p)}
        rights = {p.name: p for p in sorted(rp.iterdir()) if is_image(p)}
        where, how = f"folders {lp} and {rp}", "name"
    elif (not lp.exists() and GLOB_MAGIC.search(left)) or (not rp.exists() and GLOB_MAGIC.search(right)):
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

