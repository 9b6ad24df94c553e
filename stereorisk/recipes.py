"""Training recipes: everything that defines a run, as data (the paper's and the CPU-sized ones).

Every field can be overridden from the command line (``stereorisk train --set field=value``); a
checkpoint stores its recipe, so ``--resume`` continues with exactly the same one.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from .config import from_plain_dict, get_config, plain_dict
from .data import DATASETS


@dataclass(frozen=True)
class Recipe:
    """Everything that defines a training run. Every field can be overridden from the command line."""

    name: str = "custom"
    dataset: str = "synthetic"  # synthetic | sceneflow | kitti15 | kitti12 | middlebury | eth3d | folder
    data: str | None = None  # dataset root (not used by synthetic)
    preset: str = "small"
    head: str = "risk"
    # Optional changes to the preset's hypothesis grid (None: the preset's own).
    max_disp: float | None = None
    coarse_hypotheses: int | None = None
    # Train the first N steps with the expectation head, then switch to ``head`` (the expectation
    # head's gradient reaches every hypothesis, the L1 risk's only those near the median, so it
    # converges faster from scratch; the calibration run in the project notes).
    expectation_warmup: int = 0
    init: str | None = None  # checkpoint whose weights start the run (fine-tuning)
    steps: int = 200_000
    batch_size: int = 8  # per process
    crop: tuple[int, int] = (320, 736)
    lr: float = 2e-4  # OneCycle peak
    final_lr: float = 2e-8
    pct_start: float = 0.01  # warm-up share of the OneCycle schedule (RAFT-Stereo's)
    weight_decay: float = 1e-5
    clip: float = 1.0  # gradient-norm clipping
    coarse_weight: float = 0.1
    refined_weight: float = 1.0
    colour_aug: bool = True
    occlusion_aug: bool = True
    occlusion_size: tuple[int, int] = (50, 100)  # side range of the right-view occluders, pixels
    # The synthetic generator: disparity range of the scenes and the number of distinct scenes.
    synthetic_max_disp: float = 192.0
    synthetic_length: int = 100_000
    val_every: int = 1000
    val_samples: int = 16
    ckpt_every: int = 1000
    log_every: int = 10
    workers: int = 2
    seed: int = 0
    amp: str = "auto"  # auto (bf16/fp16 on CUDA, bf16 on CPUs with native bf16) | off | bf16 | fp16

    def __post_init__(self) -> None:
        if self.dataset not in DATASETS:
            raise ValueError(f"unknown dataset {self.dataset!r}; choose one of {', '.join(DATASETS)}")
        if self.dataset != "synthetic" and not self.data:
            raise ValueError(f"recipe '{self.name}' trains on {self.dataset}: give its root with --data")
        if self.expectation_warmup < 0:
            raise ValueError(f"expectation_warmup must be >= 0, got {self.expectation_warmup}")
        for f in ("steps", "batch_size", "val_every", "ckpt_every", "log_every", "val_samples"):
            if getattr(self, f) < 1:
                raise ValueError(f"{f} must be >= 1, got {getattr(self, f)}")
        if self.workers < 0:
            raise ValueError(f"workers must be >= 0, got {self.workers}")
        if self.amp not in ("auto", "off", "bf16", "fp16"):
            raise ValueError(f"amp must be auto, off, bf16 or fp16, got {self.amp!r}")
        if any(c % 32 for c in self.crop):
            raise ValueError(f"crop {self.crop[0]}x{self.crop[1]} must be a multiple of 32 in both sides")
        for f, lo, hi in (("lr", 0.0, 10.0), ("final_lr", 0.0, 10.0), ("clip", 0.0, 1e6), ("pct_start", 0.0, 1.0),
                          ("synthetic_max_disp", 0.0, 1024.0)):
            v = getattr(self, f)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or not lo < v <= hi:
                raise ValueError(f"{f} must be a number in ({lo:g}, {hi:g}], got {v!r}")
        for f in ("weight_decay", "coarse_weight", "refined_weight"):
            v = getattr(self, f)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{f} must be a finite number >= 0, got {v!r}")
        if not 0 < self.final_lr < self.lr:
            raise ValueError("need 0 < final_lr < lr")
        if any(c <= 0 for c in self.crop) or not 0 < self.occlusion_size[0] <= self.occlusion_size[1]:
            raise ValueError(f"crop and occlusion_size must be positive sizes, got {self.crop} and {self.occlusion_size}")
        get_config(self.preset, head=self.head, **self.model_overrides())  # validates preset, head and grid

    def model_overrides(self) -> dict[str, Any]:
        """Config fields this recipe changes in its preset."""
        return {k: v for k, v in (("max_disp", self.max_disp), ("coarse_hypotheses", self.coarse_hypotheses))
                if v is not None}

    def to_dict(self) -> dict[str, Any]:
        return plain_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Recipe":
        return from_plain_dict(cls, d, strict=False)  # fields dropped since are ignored on resume

    def override(self, **changes: Any) -> "Recipe":
        """A copy with ``changes`` applied (unknown names are an error)."""
        names = {f.name for f in dataclasses.fields(self)}
        bad = sorted(set(changes) - names)
        if bad:
            raise ValueError(f"unknown recipe field(s): {', '.join(bad)}; known: {', '.join(sorted(names))}")
        return dataclasses.replace(self, **changes)


# The paper's recipes (appendix A) and CPU-sized ones. Fine-tunes need --init (a SceneFlow model).
RECIPES: dict[str, Recipe] = {
    "sceneflow": Recipe(name="sceneflow", dataset="sceneflow", data="datasets/SceneFlow", preset="paper",
                        steps=200_000, batch_size=8, crop=(320, 736), lr=2e-4, final_lr=2e-8),
    "kitti15": Recipe(name="kitti15", dataset="kitti15", data="datasets/KITTI2015", preset="paper",
                      steps=2_500, batch_size=8, crop=(320, 736), lr=5e-5, final_lr=5e-9, val_every=500,
                      ckpt_every=500),
    "kitti12": Recipe(name="kitti12", dataset="kitti12", data="datasets/KITTI2012", preset="paper",
                      steps=2_500, batch_size=8, crop=(320, 736), lr=5e-5, final_lr=5e-9, val_every=500,
                      ckpt_every=500),
    # A quick CPU demo on the procedural generator.
    "synthetic": Recipe(name="synthetic", dataset="synthetic", preset="small", steps=2_000, batch_size=2,
                        crop=(256, 512), lr=1e-3, final_lr=1e-7, val_every=200, ckpt_every=200, val_samples=8),
    # The model that ships inside the package: the small preset's full 0-192 px grid (48 coarse
    # hypotheses 4 px apart, one 1/4-resolution pixel: PSMNet's spacing) on photograph-textured
    # synthetic scenes whose disparities cover 0-192 px (most pixels below ~100 px), bf16 autocast
    # on this project's AMX CPUs, many CPU-hours in --stop-after segments. Why these choices:
    # - 192x384 scenes rendered at crop size: wide enough that a 190 px near object still has a
    #   match in the right view; on this CPU pixels per second are about the same at any crop size;
    # - batch 4 (batch-norm statistics of batch 2 were noisy in the first shipped model's trials);
    # - expectation head first, then L1 risk: from scratch the expectation head converges faster
    #   (its gradient reaches every hypothesis, docs/calibration); the rest trains the L1-risk head
    #   the model ships with (the paper's ablation: L1 risk at test time is better on either head);
    # - occluders scaled to the crop (appendix A's 50-100 px would cover half a 192-px crop);
    # - OneCycle over the whole budget (24k steps, ~12 h at ~1.8 s/step): the schedule must be fixed
    #   up front, and a run can still ship early from a checkpoint if the curve flattens.
    "default-model": Recipe(name="default-model", dataset="synthetic", preset="small", head="risk",
                            expectation_warmup=3000, steps=24_000, batch_size=4, crop=(192, 384), lr=1e-3,
                            final_lr=1e-7, pct_start=0.02, occlusion_size=(24, 80), synthetic_max_disp=192.0,
                            val_every=500, ckpt_every=250, val_samples=32, workers=1, seed=2024, amp="auto"),
    # Fine-tuning on a user's own data (stereorisk.data.folder: ROOT/left, right, disp; sparse
    # ground truth such as projected LiDAR works): start from a model with --init (the shipped one
    # is the small preset: --init stereorisk/models/default.pt; pass --preset paper for a paper
    # model) at a tenth of the from-scratch learning rate, as the KITTI fine-tunes do; the last
    # val_samples pairs (in sorted order) are held out for validation.
    "custom": Recipe(name="custom", dataset="folder", data="datasets/custom", preset="small", head="risk",
                     steps=4_000, batch_size=2, crop=(256, 512), lr=1e-4, final_lr=1e-8, pct_start=0.05,
                     occlusion_size=(24, 80), val_every=500, ckpt_every=500, val_samples=8),
}


def get_recipe(name: str, **overrides: Any) -> Recipe:
    """A named recipe with ``overrides`` applied."""
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; choose one of {', '.join(RECIPES)}")
    base = RECIPES[name]
    if "data" not in overrides and base.dataset != "synthetic":
        overrides["data"] = base.data
    return base.override(**overrides) if overrides else base
