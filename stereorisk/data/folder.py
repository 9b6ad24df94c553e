"""A user's own stereo data: ``ROOT/left``, ``ROOT/right``, ``ROOT/disp`` and optionally ``ROOT/noc``.

Files are paired by their path relative to each folder, without the extension
(``left/seqA/0001.png`` with ``right/seqA/0001.jpg``, ``disp/seqA/0001.pfm``), so sequences in
sub-folders stay apart. Ground truth is a float PFM, a KITTI 16-bit PNG (value / 256 px) or a
float ``.npy`` (refused if it holds objects); 0, inf and NaN mean "no ground truth", so sparse
LiDAR projections work as they are. ``noc`` (optional): a PNG, non-zero where the pixel is visible
in the right view. ``stereorisk synthetic --out ROOT`` writes exactly this layout.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from stereorisk.errors import StereoRiskError
from stereorisk.io import _imread, read_image, read_kitti_disparity, read_npy_disparity, read_pfm
from stereorisk.data.base import Sample, StereoDataset, finite_mask

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".tif", ".tiff", ".webp")
DISP_SUFFIXES = (".pfm", ".png", ".npy")  # preferred in this order (stereorisk synthetic writes .pfm and .png)


class AmbiguousPair(StereoRiskError):
    """Two files of one name in different formats, where the tree cannot say which is meant."""


def _by_key(folder: Path, suffixes: tuple[str, ...], unique: bool = False) -> dict[str, Path]:
    """Files under ``folder`` keyed by relative path without extension; the first suffix of
    ``suffixes`` wins where one key has several files (ground truth: ``stereorisk synthetic``
    writes each map as .pfm and .png). ``unique`` (images): several files of one key are an
    :class:`AmbiguousPair`: ``a.png`` and ``a.jpg`` may be different scenes, as ``infer`` says too."""
    found: dict[str, Path] = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.suffix.lower() in suffixes:
            key = p.relative_to(folder).with_suffix("").as_posix()
            if unique and key in found:
                raise AmbiguousPair(f"{found[key]} and {p} have one name: which is the pair's image? keep one of them")
            if key not in found or suffixes.index(p.suffix.lower()) < suffixes.index(found[key].suffix.lower()):
                found[key] = p
    return found


def read_disparity(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(disp float32 [H,W] px, valid bool [H,W])`` of a PFM, KITTI PNG or ``.npy`` ground truth."""
    suffix = path.suffix.lower()
    if suffix == ".png":
        disp, valid = read_kitti_disparity(path)
        return disp, valid
    if suffix == ".pfm":
        disp = read_pfm(path)
    else:
        disp = read_npy_disparity(path)
    return disp, finite_mask(disp)


class FolderStereo(StereoDataset):
    """``ROOT/{left,right,disp}`` (and optional ``noc``) paired by relative path; see the module docstring.

    ``max_disp``: ground truth at or above it is not scored (as the SceneFlow cut-off), None keeps all.
    """

    name = "folder"
    layout = ("ROOT/left/NAME.<image>, ROOT/right/NAME.<image>, ROOT/disp/NAME.{pfm,png,npy} (0/inf/NaN = "
              "no ground truth), optional ROOT/noc/NAME.png; NAME may hold sub-folders")

    def __init__(self, root: str | Path, transform=None, max_disp: float | None = None) -> None:
        self.max_disp = max_disp
        super().__init__(root, transform)

    def index(self) -> list[dict[str, Path]]:
        for sub in ("left", "right", "disp"):
            if not (self.root / sub).is_dir():
                self.fail(f"no {sub}/ folder in {self.root}")
        try:
            lefts = _by_key(self.root / "left", IMAGE_SUFFIXES, unique=True)
            rights = _by_key(self.root / "right", IMAGE_SUFFIXES, unique=True)
        except AmbiguousPair as exc:
            self.fail(str(exc))
        disps = _by_key(self.root / "disp", DISP_SUFFIXES)
        nocs = _by_key(self.root / "noc", (".png",)) if (self.root / "noc").is_dir() else None
        files = []
        for key, left in lefts.items():
            for what, table in (("right", rights), ("disp", disps), *((("noc", nocs),) if nocs is not None else ())):
                if key not in table:
                    self.fail(f"{left.relative_to(self.root)} has no {what}/{key}.* partner")
            f = {"left": left, "right": rights[key], "disp": disps[key], **({"noc": nocs[key]} if nocs is not None else {})}
            files.append(f)
        return files

    def load(self, files: dict[str, Path]) -> Sample:
        s: Sample = {"left": read_image(files["left"]), "right": read_image(files["right"]),
                     "name": files["left"].relative_to(self.root / "left").with_suffix("").as_posix()}
        if s["left"].shape != s["right"].shape:
            raise StereoRiskError(f"{files['left']} and {files['right']} differ in size; the pair must be rectified and of one size")
        disp, valid = read_disparity(files["disp"])
        if disp.shape != s["left"].shape[:2]:
            raise StereoRiskError(f"{files['disp']} is {disp.shape[1]}x{disp.shape[0]}, its image "
                                  f"{s['left'].shape[1]}x{s['left'].shape[0]}")
        if self.max_disp is not None:
            valid &= disp < self.max_disp
        s["disp"], s["valid"] = np.where(valid, disp, 0.0).astype(np.float32), valid
        if "noc" in files:
            noc = _imread(files["noc"], cv2.IMREAD_GRAYSCALE)
            if noc.shape != disp.shape:
                raise StereoRiskError(f"{files['noc']} is {noc.shape[1]}x{noc.shape[0]}, its image {disp.shape[1]}x{disp.shape[0]}")
            s["noc"] = (noc > 0) & valid
        else:
            s["noc"] = valid.copy()  # no occlusion mask: every pixel with ground truth counts as visible
        return s
