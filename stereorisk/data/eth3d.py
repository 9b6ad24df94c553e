"""ETH3D two-view stereo: ``ROOT/two_view_training/<scene>/im0.png, im1.png`` and
``ROOT/two_view_training_gt/<scene>/disp0GT.pfm, mask0nocc.png`` (inf = unknown, 255 = non-occluded)."""

from __future__ import annotations

from pathlib import Path

from stereorisk.io import read_image
from stereorisk.data.base import Sample, StereoDataset, check_choice, load_pfm_ground_truth


class ETH3D(StereoDataset):
    """ETH3D two-view training (with GT) or test (images only)."""

    name = "ETH3D"
    layout = "ROOT/two_view_training/<scene>/{im0.png,im1.png} and ROOT/two_view_training_gt/<scene>/{disp0GT.pfm,mask0nocc.png}"

    def __init__(self, root: str | Path, split: str = "training", transform=None) -> None:
        check_choice("ETH3D split", split, ("training", "test"))
        self.split = split
        super().__init__(root, transform)

    def index(self) -> list[dict[str, Path]]:
        base = self.root / f"two_view_{self.split}"
        scenes = sorted(p for p in base.glob("*") if p.is_dir())
        if not scenes:
            self.fail(f"no scenes in two_view_{self.split}")
        files = []
        for s in scenes:
            f = {"left": s / "im0.png", "right": s / "im1.png"}
            if self.split == "training":
                gt = self.root / "two_view_training_gt" / s.name
                f.update(disp=gt / "disp0GT.pfm", nocc=gt / "mask0nocc.png")
            files.append(f)
        return files

    def load(self, files: dict[str, Path]) -> Sample:
        s: Sample = {"left": read_image(files["left"]), "right": read_image(files["right"]),
                     "name": files["left"].parent.name}
        if "disp" in files:
            load_pfm_ground_truth(s, files["disp"], files["nocc"])
        return s
