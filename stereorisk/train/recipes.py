"""Training recipes: everything that defines a run, as data (the paper's and the CPU-sized ones).

Every field can be overridden from the command line (``stereorisk train --set field=value``); a
checkpoint stores its recipe, so ``--resume`` continues with exactly the same one.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from stereorisk.errors import StereoRiskError
from stereorisk.config import from_plain_dict, get_config, plain_dict
from stereorisk.data import DATASETS
from stereorisk.data.sceneflow import PASS_FOLDERS

# What a recipe can train on: the datasets, and KITTI 2012 + 2015 together (ROOT holding KITTI2012/
# and KITTI2015/, as datasets/ does in the recipes' defaults).
TRAIN_DATASETS = (*DATASETS, "kitti-mix")


@dataclass(frozen=True)
class Recipe:
    """Everything that defines a training run. Every field can be overridden from the command line."""

    name: str = "custom"
    dataset: str = "synthetic"  # synthetic | sceneflow | kitti15 | kitti12 | kitti-mix | middlebury | eth3d | folder
    data: str | None = None  # dataset root (not used by synthetic)
    sceneflow_pass: str = "clean"  # clean | final | both (SceneFlow's rendering passes)
    preset: str = "small"
    head: str = "risk"  # risk | huber | expectation
    # The head's settings (None: the preset's, i.e. the paper's Laplacian kernel, sigma 1.1 px);
    # beta is the Huber threshold (px) of head "huber".
    kernel: str | None = None
    sigma: float | None = None
    beta: float | None = None
    # Optional changes to the preset's hypothesis grid (None: the preset's own).
    max_disp: float | None = None
    coarse_hypotheses: int | None = None
    # The matching features (None: the preset's, "resnet"; stereorisk.config.FEATURES). With an
    # ``init`` of other features, the network is grafted (stereorisk.nn.model.with_features).
    features: str | None = None
    # Train the first N steps with the expectation head, then switch to ``head`` (the expectation
    # head's gradient reaches every hypothesis, the L1 risk's only those near the median, so it
    # converges faster from scratch; the calibration run in the project notes).
    expectation_warmup: int = 0
    init: str | None = None  # checkpoint whose weights start the run (fine-tuning)
    # Distillation (stereorisk.train.distill; the fast presets only): a cascade checkpoint whose
    # frozen coarse distribution is a soft target, and the weight of its KL term (nats) in the loss.
    teacher: str | None = None
    distill_weight: float = 1.0
    teacher_sha256: str | None = None  # set when the run begins: a resume refuses another teacher file
    steps: int = 200_000
    # The global batch of one optimizer step: processes x per-device batch x grad_accum. Each
    # process runs batch_size / (processes * grad_accum) samples per forward pass; batch-norm
    # statistics are those of that per-device batch.
    batch_size: int = 8
    grad_accum: int = 1
    # Recompute the 3-D hourglasses in the backward pass instead of storing their activations
    # (torch.utils.checkpoint): most of a step's memory for ~30 % more compute.
    activation_checkpointing: bool = False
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
    # Photo pairs (stereorisk.data.photopairs) mixed into the synthetic scenes: their share of the
    # training set and of the validation set, and a folder of more photographs than scikit-image's
    # (training/install_photos.sh). Dataset synthetic only.
    photo_share: float = 0.0
    photo_dir: str | None = None
    # The augmentations of the zero-shot recipes (Augment.zero_shot: gamma, per-view noise and
    # blur, a vertical misalignment, scale and stretch); generators only (dense ground truth).
    zero_shot_aug: bool = False
    val_every: int = 1000
    val_samples: int = 16  # held-out pairs (0: train on every pair and validate on none)
    ckpt_every: int = 1000
    log_every: int = 10
    workers: int = 2
    seed: int = 0
    amp: str = "auto"  # auto (bf16/fp16 on CUDA, bf16 on CPUs with native bf16 and a right backward) | off | bf16 | fp16

    def __post_init__(self) -> None:
        if self.dataset not in TRAIN_DATASETS:
            raise StereoRiskError(f"unknown dataset {self.dataset!r}; choose one of {', '.join(TRAIN_DATASETS)}")
        if self.sceneflow_pass not in PASS_FOLDERS:
            raise StereoRiskError(f"sceneflow_pass must be {', '.join(PASS_FOLDERS)}, got {self.sceneflow_pass!r}")
        if self.dataset != "synthetic" and not self.data:
            raise StereoRiskError(f"recipe '{self.name}' trains on {self.dataset}: give its root with `data`")
        if self.expectation_warmup < 0:
            raise StereoRiskError(f"expectation_warmup must be >= 0, got {self.expectation_warmup}")
        for f in ("steps", "batch_size", "grad_accum", "val_every", "ckpt_every", "log_every"):
            if getattr(self, f) < 1:
                raise StereoRiskError(f"{f} must be >= 1, got {getattr(self, f)}")
        if self.val_samples < 0:
            raise StereoRiskError(f"val_samples must be >= 0, got {self.val_samples}")
        if self.batch_size % self.grad_accum:
            raise StereoRiskError(f"batch_size {self.batch_size} (global) is not a multiple of grad_accum {self.grad_accum}")
        if not 0.0 <= self.photo_share <= 1.0:
            raise StereoRiskError(f"photo_share must be in [0, 1], got {self.photo_share}")
        if (self.photo_share or self.zero_shot_aug) and self.dataset != "synthetic":
            raise StereoRiskError("photo_share and zero_shot_aug apply to the generators (dataset synthetic) only")
        if self.workers < 0:
            raise StereoRiskError(f"workers must be >= 0, got {self.workers}")
        if self.amp not in ("auto", "off", "bf16", "fp16"):
            raise StereoRiskError(f"amp must be auto, off, bf16 or fp16, got {self.amp!r}")
        if any(c % 32 for c in self.crop):
            raise StereoRiskError(f"crop {self.crop[0]}x{self.crop[1]} must be a multiple of 32 in both sides")
        for f, lo, hi in (("lr", 0.0, 10.0), ("final_lr", 0.0, 10.0), ("clip", 0.0, 1e6), ("pct_start", 0.0, 1.0),
                          ("synthetic_max_disp", 0.0, 1024.0)):
            v = getattr(self, f)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or not lo < v <= hi:
                raise StereoRiskError(f"{f} must be a number in ({lo:g}, {hi:g}], got {v!r}")
        for f in ("weight_decay", "coarse_weight", "refined_weight", "distill_weight"):
            v = getattr(self, f)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise StereoRiskError(f"{f} must be a finite number >= 0, got {v!r}")
        if not 0 < self.final_lr < self.lr:
            raise StereoRiskError("need 0 < final_lr < lr")
        if any(c <= 0 for c in self.crop) or not 0 < self.occlusion_size[0] <= self.occlusion_size[1]:
            raise StereoRiskError(f"crop and occlusion_size must be positive sizes, got {self.crop} and {self.occlusion_size}")
        self.model_config()  # validates preset, head and grid

    def model_config(self):
        """The network this recipe trains: its preset's config with the recipe's head and grid
        (a :class:`~stereorisk.config.ModelConfig`, or an ``ArchConfig`` for ``fast``)."""
        return get_config(self.preset, **self.head_settings(), **self.model_overrides())

    def model_overrides(self) -> dict[str, Any]:
        """Architecture fields this recipe changes in its preset (the hypothesis grid)."""
        return {k: v for k, v in (("max_disp", self.max_disp), ("coarse_hypotheses", self.coarse_hypotheses),
                                  ("features", self.features)) if v is not None}

    def head_settings(self) -> dict[str, Any]:
        """The head this recipe trains (``head`` and the kernel, sigma, beta it sets)."""
        return {"head": self.head, **{k: v for k, v in (("kernel", self.kernel), ("sigma", self.sigma),
                                                         ("beta", self.beta)) if v is not None}}

    def per_device_batch(self, world: int) -> int:
        """Samples per forward pass in each of ``world`` processes (an error when they do not divide)."""
        per = self.batch_size // (world * self.grad_accum)
        if per < 1 or per * world * self.grad_accum != self.batch_size:
            raise StereoRiskError(f"the global batch {self.batch_size} does not split into {world} process(es) x "
                                  f"{self.grad_accum} accumulation step(s); choose `batch_size` as a multiple of "
                                  f"{world * self.grad_accum} or change `grad_accum`")
        return per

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
            raise StereoRiskError(f"unknown recipe field(s): {', '.join(bad)}; known: {', '.join(sorted(names))}")
        return dataclasses.replace(self, **changes)


# The paper's recipes (appendix A) and CPU-sized ones. Fine-tunes need --init (a SceneFlow model).
#
# What is the paper's: AdamW (weight decay 1e-5), OneCycle 2e-4 -> 2e-8 over 200k SceneFlow steps,
# 320x736 crops, smooth-L1 weights 0.1 / 1.0, the KITTI fine-tune (lr 5e-5, 2.5k steps), the
# augmentation. What is ours: the paper states neither the batch size nor the GPU count. The global
# batch 8 is RAFT-Stereo's and IGEV-Stereo's (whose schedule and augmentation the paper follows), and
# the learning rates are meant for that global batch (scale them linearly for another). One bf16
# step of the paper preset at 320x736 takes ~9.7 GB per sample (measured), so 8 per device does not
# fit a 24 GB GPU: run 4 processes x 2 (torchrun --nproc_per_node 4), or one GPU with
# --grad-accum 4, and --set activation_checkpointing=true for more per device; `stereorisk train
# --dry-run` measures what a device needs. bf16 autocast is on by default (amp "auto"; the paper
# does not say whether it used mixed precision).
_PAPER = dict(preset="paper", batch_size=8, crop=(320, 736))
_KITTI = dict(_PAPER, steps=2_500, lr=5e-5, final_lr=5e-9, val_every=500, ckpt_every=500)
RECIPES: dict[str, Recipe] = {
    "sceneflow": Recipe(name="sceneflow", dataset="sceneflow", data="datasets/SceneFlow", steps=200_000, lr=2e-4,
                        final_lr=2e-8, **_PAPER),
    # The paper does not say whether KITTI 2012 and 2015 were fine-tuned separately or together;
    # the public codebases it builds on (GwcNet, ACVNet, IGEV) fine-tune one model per benchmark on
    # that benchmark's pairs, which kitti15 / kitti12 do; kitti-mix trains one model on both (194 +
    # 200 pairs, as RAFT-Stereo and CREStereo do). A submission model should see every pair:
    # --set val_samples=0 (the default holds the last 16 out for validation).
    "kitti15": Recipe(name="kitti15", dataset="kitti15", data="datasets/KITTI2015", **_KITTI),
    "kitti12": Recipe(name="kitti12", dataset="kitti12", data="datasets/KITTI2012", **_KITTI),
    "kitti-mix": Recipe(name="kitti-mix", dataset="kitti-mix", data="datasets", **_KITTI),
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
    # The second campaign (issue 34): the first shipped model fine-tuned on a mix of the synthetic scenes and
    # photo pairs (60 %: stereorisk.data.photopairs), with the zero-shot augmentations. Why these:
    # - init from the first shipped model (the default-model run's final state, committed in the
    #   repository as training/default-model/last.pt; stereorisk/models/default.pt is this recipe's
    #   own result since 2026-12-22), a fifth of its peak lr with a 5 % warm-up: new data, same
    #   network and head (the L1 risk throughout);
    # - photographs: scikit-image's, plus the folder training/install_photos.sh writes (photo_dir);
    # - validation on held-out scenes of both kinds (val/epe_synthetic, val/epe_photo), never on a
    #   real pair; the rest as default-model.
    "photo-finetune": Recipe(name="photo-finetune", dataset="synthetic", preset="small", head="risk",
                             init="training/default-model/last.pt", steps=6_000, batch_size=4, crop=(192, 384),
                             lr=2e-4, final_lr=2e-8, pct_start=0.05, occlusion_size=(24, 80),
                             synthetic_max_disp=192.0, photo_share=0.6, zero_shot_aug=True,
                             val_every=250, ckpt_every=250, val_samples=32, workers=1, seed=3034, amp="auto"),
    # The third campaign (issue 51): the second campaign's model (its final state, committed as
    # training/photo-finetune/last.pt) with frozen ImageNet features grafted in (features lite0 or
    # lite0+resnet: stereorisk.nn.model.with_features; GraftNet's recipe), trained on the same mix
    # with the same augmentations. Why these:
    # - init from the shipped weights wherever they fit; with lite0+resnet the network starts as the
    #   shipped model (the adaptor's outputs start at zero);
    # - the photo-finetune's peak lr and warm-up over 6,000 steps (~17 h alone on a 2-core AVX2
    #   CPU), stopped early, like the second campaign, once the held-out curve is flat;
    # - `features` is set per run (--set features=...): the ablation (training/features_ablation.py)
    #   runs each variant for the same short schedule, and the campaign takes the winner: `resnet`
    #   (2026-12-23: mean held-out EPE 4.143 px against lite0+resnet's 4.139, within the rule's 1 %,
    #   and 0.91x its FLOPs at 384x1248; training/README.md);
    # - a new seed: other training scenes and other held-out validation scenes than both campaigns'.
    "backbone-finetune": Recipe(name="backbone-finetune", dataset="synthetic", preset="small", head="risk",
                                init="training/photo-finetune/last.pt", features="resnet", steps=6_000,
                                batch_size=4, crop=(192, 384), lr=2e-4, final_lr=2e-8, pct_start=0.05,
                                occlusion_size=(24, 80), synthetic_max_disp=192.0, photo_share=0.6,
                                zero_shot_aug=True, val_every=250, ckpt_every=250, val_samples=32, workers=1,
                                seed=5051, amp="auto"),
    # The `fast` network (issue 56: stereorisk.nn.fast, ~10 GFLOP at 384x1248 against the small
    # preset's ~60) trained by the shipped model's recipe: the synthetic scenes and photo pairs
    # (60 %) with the zero-shot augmentations (the second and third campaigns' data), from scratch
    # as the first shipped model was (expectation head for the first eighth of the run, then the L1
    # risk; its peak lr and short warm-up); no init: the cascade's weights have no place in it.
    # Validation on held-out scenes of both kinds only; a seed of its own.
    "fast-model": Recipe(name="fast-model", dataset="synthetic", preset="fast", head="risk",
                         expectation_warmup=2_000, steps=16_000, batch_size=4, crop=(192, 384), lr=1e-3,
                         final_lr=1e-7, pct_start=0.02, occlusion_size=(24, 80), synthetic_max_disp=192.0,
                         photo_share=0.6, zero_shot_aug=True, val_every=500, ckpt_every=250, val_samples=32,
                         workers=1, seed=5656, amp="auto"),
    # Distilling the cascade into the fast network (issue 56: its synthetic bad-2 is 1.87x the default
    # model's; stereorisk.train.distill): from the shipped fast model, the same data and
    # augmentations, plus the KL to the shipped default model's coarse distribution at every pixel
    # (that stage alone has 12.8 % bad-2 on held-out synthetic scenes, the fast model 29.5 %). The
    # L1-risk head's gradient reaches only the hypotheses near each pixel's median, so a wrong mode
    # far from the truth is slow to move; the KL's reaches all of them. About a third of the first
    # run's peak lr (a fine-tune), fp32 as that run (its bf16 gradients were 31-48 % off), a new
    # seed. `distill_weight=0` is the control run of the same schedule (training/README.md).
    "fast-distill": Recipe(name="fast-distill", dataset="synthetic", preset="fast-filter", head="risk",
                           init="stereorisk/models/fast.pt", teacher="stereorisk/models/default.pt", distill_weight=1.0,
                           steps=4_000, batch_size=4, crop=(192, 384), lr=3e-4, final_lr=3e-8, pct_start=0.05,
                           occlusion_size=(24, 80), synthetic_max_disp=192.0, photo_share=0.6, zero_shot_aug=True,
                           val_every=250, ckpt_every=250, val_samples=32, workers=1, seed=5858, amp="off"),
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
        raise StereoRiskError(f"unknown recipe {name!r}; choose one of {', '.join(RECIPES)}")
    base = RECIPES[name]
    if "data" not in overrides and base.dataset != "synthetic":
        overrides["data"] = base.data
    return base.override(**overrides) if overrides else base
