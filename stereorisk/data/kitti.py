"""KITTI 2015 and KITTI 2012 stereo in their official layouts (16-bit PNG disparity, value/256)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from stereorisk.io import _imread, read_image, read_kitti_disparity
from stereorisk.data.base import Sample, StereoDataset, check_choice


class _KITTI(StereoDataset):
    left_dir = right_dir = occ_dir = noc_dir = ""
    extra: dict[str, str] = {}

    def __init__(self, root: str | Path, split: str = "training", transform=None) -> None:
        check_choice("KITTI split", split, ("training", "testing"))
        root = Path(root)
        if root.name == split:  # ROOT may point at the split folder itself
            root = root.parent
        self.split = split
        super().__init__(root, transform)

    def index(self) -> list[dict[str, Path]]:
        base = self.root / self.split
        lefts = sorted((base / self.left_dir).glob("*_10.png"))
        files = []
        for left in lefts:
            f = {"left": left, "right": base / self.right_dir / left.name}
            if self.split == "training":
                f["occ"] = base / self.occ_dir / left.name
                f["noc"] = base / self.noc_dir / left.name
                f.update({k: base / d / left.name for k, d in self.extra.items()})
            files.append(f)
        if not lefts:
            self.fail(f"no {self.split}/{self.left_dir}/*_10.png under {self.root}")
        return files

    def load(self, files: dict[str, Path]) -> Sample:
        s: Sample = {"left": read_image(files["left"]), "right": read_image(files["right"])}
        if "occ" in files:
            s["disp"], s["valid"] = read_kitti_disparity(files["occ"])
            _, s["noc"] = read_kitti_disparity(files["noc"])
            s["noc"] &= s["valid"]
        if "obj_map" in files:
            s["obj_map"] = _imread(files["obj_map"], cv2.IMREAD_UNCHANGED).astype(np.int32)
        return s


class KITTI2015(_KITTI):
    """KITTI 2015: ``{training,testing}/image_2|image_3/NNNNNN_10.png``; training also ``disp_occ_0``,
    ``disp_noc_0`` and ``obj_map`` (0 = background, > 0 = foreground object). 200 + 200 pairs."""

    name = "KITTI 2015"
    layout = "ROOT/{training,testing}/{image_2,image_3}/NNNNNN_10.png and training/{disp_occ_0,disp_noc_0,obj_map}/NNNNNN_10.png"
    left_dir, right_dir, occ_dir, noc_dir = "image_2", "image_3", "disp_occ_0", "disp_noc_0"
    extra = {"obj_map": "obj_map"}


class KITTI2012(_KITTI):
    """KITTI 2012: ``{training,testing}/colored_0|colored_1/NNNNNN_10.png``; training also ``disp_occ``
    and ``disp_noc``. 194 training, 195 testing pairs."""

    name = "KITTI 2012"
    layout = "ROOT/{training,testing}/{colored_0,colored_1}/NNNNNN_10.png and training/{disp_occ,disp_noc}/NNNNNN_10.png"
    left_dir, right_dir, occ_dir, noc_dir = "colored_0", "colored_1", "disp_occ", "disp_noc"
