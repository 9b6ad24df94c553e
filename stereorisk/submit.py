"""KITTI benchmark submissions: the test set's pairs in, a ready-to-upload zip out.

Layouts (the benchmarks' stereo devkits):

- KITTI 2015: ``testing/image_2|image_3/NNNNNN_10.png``, 200 pairs; the zip holds
  ``disp_0/NNNNNN_10.png`` (16-bit PNG, disparity * 256, the input image's size).
- KITTI 2012: ``testing/colored_0|colored_1/NNNNNN_10.png``, 195 pairs; the zip holds the PNGs at its
  root (KITTI 2012 has no ``disp_0/`` folder).
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .infer import Pair
from .io import encode_kitti_disparity


@dataclass(frozen=True)
class Benchmark:
    name: str
    left: str
    right: str
    count: int
    member: str  # zip member name for one frame, from its file name
    upload: str


BENCHMARKS = {
    "kitti15": Benchmark("KITTI 2015", "image_2", "image_3", 200, "disp_0/{name}",
                         "https://www.cvlibs.net/datasets/kitti/user_submit.php (Stereo 2015 benchmark)"),
    "kitti12": Benchmark("KITTI 2012", "colored_0", "colored_1", 195, "{name}",
                         "https://www.cvlibs.net/datasets/kitti/user_submit.php (Stereo 2012 benchmark)"),
}


class SubmissionError(ValueError):
    """A KITTI test folder that is missing, or incomplete for a submission."""


def find_test_folder(bench: Benchmark, root: Path) -> Path:
    """The folder holding the left/right image folders: ``ROOT/testing`` or ``ROOT`` itself."""
    for cand in (root / "testing", root):
        if (cand / bench.left).is_dir() or (cand / bench.right).is_dir():
            return cand
    if not root.exists():
        raise SubmissionError(f"{root}: no such folder; pass the {bench.name} root (holding testing/{bench.left})")
    raise SubmissionError(f"{root}: no {bench.left}/ or {bench.right}/ here or in {root / 'testing'}; "
                       f"pass the {bench.name} root or its testing/ folder")


def list_test_pairs(bench: Benchmark, root: Path, limit: int | None = None) -> list[Pair]:
    """The test pairs ``000000_10.png ...``, after checking the set is complete.

    With ``limit`` (a dry run) only the first ``limit`` pairs must exist.
    """
    folder = find_test_folder(bench, root)
    names = [f"{i:06d}_10.png" for i in range(bench.count)][: limit or None]
    missing = [f"{side}/{n}" for side in (bench.left, bench.right) for n in names
               if not (folder / side / n).is_file()]
    if missing:
        raise SubmissionError(f"{bench.name} test set in {folder} is incomplete: {len(missing)} of {2 * len(names)} "
                           f"images missing (e.g. {', '.join(missing[:3])}); restore them, or pass --limit N for a dry run")
    return [Pair(folder / bench.left / n, folder / bench.right / n) for n in names]


class SubmissionZip:
    """Collects one 16-bit PNG per frame into an open zip (the caller makes the file atomic)."""

    def __init__(self, bench: Benchmark, path: Path) -> None:
        self.bench = bench
        # PNGs are already deflate-compressed: storing them is as small and much faster.
        self.zip = zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED)

    def add(self, pair: Pair, disp: np.ndarray) -> None:
        ok, buf = cv2.imencode(".png", encode_kitti_disparity(disp))
        if not ok:
            raise OSError(f"could not encode the disparity of {pair.left.name} as PNG")
        self.zip.writestr(self.bench.member.format(name=pair.left.name), buf.tobytes())

    def close(self) -> None:
        self.zip.close()
