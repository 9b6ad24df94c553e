"""Middlebury 2014 in the MiddEval3 layout (training F/H/Q).

``ROOT/training{F,H,Q}/<scene>/im0.png, im1.png, calib.txt, disp0GT.pfm, mask0nocc.png``;
GT ``+inf`` = unknown; ``mask0nocc`` 255 = non-occluded; ``ndisp`` read from ``calib.txt``.
"""

from __future__ import annotations

from pathlib import Path

from stereorisk.io import read_image
from stereorisk.data.base import Sample, StereoDataset, check_choice, load_pfm_ground_truth


def read_calib(path: Path) -> dict[str, str]:
    """``key=value`` lines of a Middlebury ``calib.txt``."""
    out = {}
    for line in path.read_text().splitlines():
        if "=" in line:
            k, v = line.split("=", 1)
            out[k.strip()] = v.strip()
    return out


class Middlebury(StereoDataset):
    """MiddEval3 training (or test, without GT) at resolution ``F``, ``H`` or ``Q``."""

    name = "Middlebury"
    layout = "ROOT/training{F,H,Q}/<scene>/{im0.png,im1.png,calib.txt,disp0GT.pfm,mask0nocc.png}"

    def __init__(self, root: str | Path, split: str = "training", *, resolution: str = "Q", transform=None) -> None:
        check_choice("Middlebury resolution", resolution, ("F", "H", "Q"))
        check_choice("Middlebury split", split, ("training", "test"))
        self.split, self.resolution = split, resolution
        super().__init__(root, transform)

    def index(self) -> list[dict[str, Path]]:
        base = self.root / f"{self.split}{self.resolution}"
        scenes = sorted(p for p in base.glob("*") if p.is_dir())
        if not scenes:
            self.fail(f"no scenes in {base.relative_to(self.root)}")
        names = ["im0.png", "im1.png", "calib.txt"] + (["disp0GT.pfm", "mask0nocc.png"] if self.split == "training" else [])
        keys = ["left", "right", "calib", "disp", "nocc"]
        return [{k: s / n for k, n in zip(keys, names)} for s in scenes]

    def load(self, files: dict[str, Path]) -> Sample:
        s: Sample = {
            "left": read_image(files["left"]),
            "right": read_image(files["right"]),
            "name": files["left"].parent.name,
            "ndisp": int(read_calib(files["calib"]).get("ndisp", 0)),
        }
        if "disp" in files:
            load_pfm_ground_truth(s, files["disp"], files["nocc"])
        return s
