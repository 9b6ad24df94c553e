"""SceneFlow (FlyingThings3D, Monkaa, Driving) in the official extracted layout.

``ROOT/<subset>/frames_{cleanpass,finalpass}/.../left/NNNN.png`` with disparity at the same relative
path under ``ROOT/<subset>/disparity/`` as ``.pfm`` (as RAFT-Stereo and most codebases expect):

- FlyingThings3D: ``frames_*/{TRAIN,TEST}/{A,B,C}/NNNN/{left,right}/NNNN.png``
- Monkaa: ``frames_*/<scene>/{left,right}/NNNN.png``
- Driving: ``frames_*/<focal>/<direction>/<speed>/{left,right}/NNNN.png``

Passes: ``cleanpass`` (``clean``), ``finalpass`` (``final``: motion blur, defocus and noise; what
most published comparisons report) or ``both`` (every frame of both, as twice the pairs).

Splits (the common practice): ``train`` = FlyingThings3D TRAIN + Monkaa + Driving; ``test`` =
FlyingThings3D TEST (4370 pairs in the full release). Pixels with disparity >= ``max_disp`` are
invalid for training and evaluation.
"""

from __future__ import annotations

from pathlib import Path

from stereorisk.io import read_image, read_pfm
from stereorisk.data.base import Sample, StereoDataset, check_choice, finite_mask

# The passes a user names (train --set sceneflow_pass, eval --pass) and the frame folders each reads;
# the folder names themselves are accepted by the dataset too.
PASS_FOLDERS = {"clean": ("cleanpass",), "final": ("finalpass",), "both": ("cleanpass", "finalpass")}
SCENEFLOW_PASSES = (*PASS_FOLDERS, "cleanpass", "finalpass")

_GLOBS = {
    "FlyingThings3D": "{split}/*/*/left/*.png",
    "Monkaa": "*/left/*.png",
    "Driving": "*/*/*/left/*.png",
}


class SceneFlow(StereoDataset):
    """SceneFlow stereo; ``subsets`` defaults to all three for ``train`` and FlyingThings3D for ``test``."""

    name = "SceneFlow"
    layout = "ROOT/{FlyingThings3D,Monkaa,Driving}/{frames_cleanpass|frames_finalpass,disparity}/..."

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        *,
        pass_: str = "cleanpass",
        subsets: tuple[str, ...] | None = None,
        max_disp: float = 192.0,
        transform=None,
    ) -> None:
        check_choice("SceneFlow split", split, ("train", "test"))
        check_choice("SceneFlow pass", pass_, SCENEFLOW_PASSES)
        self.split, self.max_disp = split, max_disp
        self.passes = PASS_FOLDERS.get(pass_, (pass_,))
        self.subsets = subsets or (("FlyingThings3D", "Monkaa", "Driving") if split == "train" else ("FlyingThings3D",))
        super().__init__(root, transform)

    def index(self) -> list[dict[str, Path]]:
        files = []
        for subset, pass_ in ((s, p) for s in self.subsets for p in self.passes):
            frames = self.root / subset / f"frames_{pass_}"
            if not frames.is_dir():
                if self.split == "test" or subset == "FlyingThings3D":
                    self.fail(f"missing folder {frames.relative_to(self.root)}")
                continue  # Monkaa / Driving are optional extras for training
            pattern = _GLOBS[subset].format(split="TRAIN" if self.split == "train" else "TEST")
            for left in sorted(frames.glob(pattern)):
                rel = left.relative_to(frames)
                files.append({
                    "left": left,
                    "right": frames / rel.parent.parent / "right" / rel.name,
                    "disp": (self.root / subset / "disparity" / rel).with_suffix(".pfm"),
                })
        return files

    def load(self, files: dict[str, Path]) -> Sample:
        disp = read_pfm(files["disp"])
        rel = files["left"].relative_to(self.root)
        return {
            "left": read_image(files["left"]),
            "right": read_image(files["right"]),
            "disp": disp,
            "valid": finite_mask(disp, self.max_disp),
            "name": str(rel.with_suffix("")).replace("/", "_"),
        }
