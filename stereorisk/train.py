"""Training: recipes (data, not code), the loop, DDP, AMP, atomic checkpoints and exact resume.

Discipline follows torchvision's stereo references: one process per device under ``torchrun``,
a ``DistributedSampler``, rank 0 alone logs and writes, and ``--resume`` restores model, optimizer,
scheduler, step and data position. Exactness of resume rests on two things: every sample's
augmentation is drawn from ``default_rng([seed, epoch, index])`` (independent of workers and of
where a run started), and the sampler can start mid-epoch.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Subset

from . import __version__
from .augment import Augment
from .checkpoint import load_checkpoint, model_from_checkpoint, save_checkpoint
from .config import from_plain_dict, get_config, plain_dict
from .data import DATASETS, SyntheticStereo
from .data.base import Sample
from .model import StereoRisk, build_model
from .predict import Predictor


@dataclass(frozen=True)
class Recipe:
    """Everything that defines a training run. Every field can be overridden from the command line."""

    name: str = "custom"
    dataset: str = "synthetic"  # synthetic | sceneflow | kitti15 | kitti12 | middlebury | eth3d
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
        if not 0 < self.final_lr < self.lr:
            raise ValueError("need 0 < final_lr < lr")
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
}


def get_recipe(name: str, **overrides: Any) -> Recipe:
    """A named recipe with ``overrides`` applied."""
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; choose one of {', '.join(RECIPES)}")
    base = RECIPES[name]
    if "data" not in overrides and base.dataset != "synthetic":
        overrides["data"] = base.data
    return base.override(**overrides) if overrides else base


# --- distributed context ---------------------------------------------------------------------

@dataclass(frozen=True)
class DistContext:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0

    @staticmethod
    def from_env() -> "DistContext":
        """Set up ``torch.distributed`` when launched by ``torchrun`` (NCCL on GPU, gloo on CPU)."""
        world = int(os.environ.get("WORLD_SIZE", "1"))
        local = int(os.environ.get("LOCAL_RANK", "0"))
        cuda = torch.cuda.is_available()
        device = torch.device("cuda", local) if cuda else torch.device("cpu")
        if cuda:
            torch.cuda.set_device(device)
        if world > 1 and not dist.is_initialized():
            dist.init_process_group(backend="nccl" if cuda else "gloo")
        rank = dist.get_rank() if world > 1 else 0
        return DistContext(rank, world, local, device)


# --- data ------------------------------------------------------------------------------------

class KeyedSamples(Dataset):
    """Wraps a dataset so that key ``epoch * len + i`` gives sample ``i`` augmented with
    ``default_rng([seed, epoch, i])``; returns tensors ready for collation."""

    def __init__(self, base: Dataset, augment: Augment | None, seed: int) -> None:
        self.base, self.augment, self.seed = base, augment, seed

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, key: int) -> dict[str, torch.Tensor]:
        epoch, i = divmod(int(key), len(self.base))
        sample = self.base[i]
        if self.augment is not None:
            sample = self.augment(sample, np.random.default_rng([self.seed, epoch, i]))
        return to_tensors(sample)


def to_tensors(s: Sample) -> dict[str, torch.Tensor]:
    """``left``/``right`` -> uint8 ``[3,H,W]``; ``disp`` float32 ``[H,W]``; ``valid`` bool ``[H,W]``."""
    out = {
        "left": torch.from_numpy(np.ascontiguousarray(s["left"].transpose(2, 0, 1))),
        "right": torch.from_numpy(np.ascontiguousarray(s["right"].transpose(2, 0, 1))),
    }
    if "disp" in s:
        out["disp"] = torch.from_numpy(np.ascontiguousarray(s["disp"], dtype=np.float32))
        out["valid"] = torch.from_numpy(np.ascontiguousarray(s["valid"], dtype=bool))
    return out


class ResumableSampler(DistributedSampler):
    """``DistributedSampler`` over keys ``epoch * len + i`` that can start at a sample offset."""

    def __init__(self, dataset: Dataset, ctx: DistContext, seed: int) -> None:
        super().__init__(dataset, num_replicas=ctx.world, rank=ctx.rank, shuffle=True, seed=seed, drop_last=True)
        self.start = 0

    def __iter__(self) -> Iterator[int]:
        offset = self.epoch * len(self.dataset)
        return itertools.islice((offset + i for i in super().__iter__()), self.start, None)

    def __len__(self) -> int:
        return super().__len__() - self.start


def build_datasets(recipe: Recipe, max_disp: float) -> tuple[Dataset, Dataset]:
    """``(train, val)`` datasets of the recipe; validation pairs are never trained on."""
    if recipe.dataset == "synthetic":
        h, w = recipe.crop
        opts = dict(height=h, width=w, max_disp=min(recipe.synthetic_max_disp, max_disp))
        train = SyntheticStereo(recipe.synthetic_length, seed=recipe.seed, **opts)
        val = SyntheticStereo(recipe.val_samples, seed=recipe.seed + 1_000_003, **opts)  # held-out seed
        return train, val
    cls = DATASETS[recipe.dataset]
    if recipe.dataset == "sceneflow":
        return cls(recipe.data, "train", max_disp=max_disp), Subset(cls(recipe.data, "test", max_disp=max_disp),
                                                                    range(recipe.val_samples))
    full = cls(recipe.data)  # benchmarks: hold out the last val_samples training pairs
    n_val = min(recipe.val_samples, max(len(full) // 10, 1))
    return Subset(full, range(len(full) - n_val)), Subset(full, range(len(full) - n_val, len(full)))


# --- loss and metrics ------------------------------------------------------------------------

def training_mask(gt: torch.Tensor, valid: torch.Tensor, max_disp: float) -> torch.Tensor:
    """Pixels that supervise: ground truth present and ``0 < gt < max_disp``."""
    return valid & (gt > 0) & (gt < max_disp)


def stereo_loss(out: dict[str, torch.Tensor], gt: torch.Tensor, mask: torch.Tensor, recipe: Recipe) -> tuple[torch.Tensor, dict[str, float]]:
    """``coarse_weight * smoothL1(coarse) + refined_weight * smoothL1(refined)`` (beta 1) over ``mask``."""
    if not mask.any():  # keep the graph (DDP needs every rank to backward)
        zero = sum(v.sum() for v in out.values()) * 0.0
        return zero, {"loss": 0.0, "loss_coarse": 0.0, "loss_refined": 0.0}
    lc = F.smooth_l1_loss(out["coarse"][mask], gt[mask], beta=1.0)
    lr = F.smooth_l1_loss(out["refined"][mask], gt[mask], beta=1.0)
    loss = recipe.coarse_weight * lc + recipe.refined_weight * lr
    return loss, {"loss": loss.item(), "loss_coarse": lc.item(), "loss_refined": lr.item()}


@torch.no_grad()
def validate(model: StereoRisk, data: Dataset, device: torch.device, max_disp: float) -> dict[str, float]:
    """EPE (px) and bad-3 (%) of the refined output over valid pixels, pooled over the set."""
    was_training = model.training
    predictor = Predictor(model, device=str(device))  # pads to 32 and crops back, as eval does
    err_sum, bad, count = 0.0, 0, 0
    for i in range(len(data)):
        s = data[i]
        pred = torch.from_numpy(predictor(s["left"], s["right"]))
        gt = torch.from_numpy(np.ascontiguousarray(s["disp"], dtype=np.float32))
        mask = training_mask(gt, torch.from_numpy(np.asarray(s["valid"], bool)), max_disp)
        err = (pred - gt).abs()[mask]
        err_sum += float(err.sum())
        bad += int((err > 3).sum())
        count += int(mask.sum())
    model.train(was_training)
    return {"epe": err_sum / max(count, 1), "bad3": 100.0 * bad / max(count, 1)}


def parameter_checksum(model: torch.nn.Module) -> str:
    """SHA-256 of all parameters' bytes (identical weights <=> identical checksum)."""
    h = hashlib.sha256()
    for p in model.parameters():
        h.update(p.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


# --- the loop --------------------------------------------------------------------------------

def cpu_supports_bf16() -> bool:
    """Whether this CPU runs bf16 matmuls/convolutions natively (AVX512-BF16 or AMX, through oneDNN)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a build without oneDNN
        return False


def autocast_dtype(amp: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype for ``amp`` (auto | off | bf16 | fp16) on ``device``; None means fp32.

    ``auto``: bf16 on a CUDA device that has it (else fp16), bf16 on a CPU with native bf16 (AMX /
    AVX512-BF16: a 2-thread matmul 5x faster than fp32 on this project's CI machine), fp32 on other
    CPUs (emulated bf16 is slower than fp32). Whatever the dtype, the network keeps sampling
    positions, softmax and the risk head in fp32 (``model.FP32_PARTS``).
    """
    if amp == "off":
        return None
    if device.type == "cuda":
        if amp == "auto":
            return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        return torch.bfloat16 if amp == "bf16" else torch.float16
    if amp == "fp16":
        # CPU fp16 autocast has no fast kernels and fp16 gradients would need a scaler: refuse.
        raise ValueError("amp=fp16 needs a CUDA device; on a CPU use --set amp=bf16 or --set amp=off")
    if amp == "auto":
        return torch.bfloat16 if cpu_supports_bf16() else None
    return torch.bfloat16  # bf16 asked for explicitly: honoured even where it is emulated


def _schedule(opt: torch.optim.Optimizer, recipe: Recipe) -> torch.optim.lr_scheduler.OneCycleLR:
    div = 25.0  # OneCycle's start lr = peak / 25, then linear warm-up and linear decay to final_lr
    return torch.optim.lr_scheduler.OneCycleLR(
        # steps + 1: the scheduler is stepped after every iteration, and stepping OneCycle to exactly
        # total_steps would extrapolate past final_lr (to a negative rate).
        opt, max_lr=recipe.lr, total_steps=recipe.steps + 1, pct_start=recipe.pct_start, anneal_strategy="linear",
        cycle_momentum=False, div_factor=div, final_div_factor=(recipe.lr / div) / recipe.final_lr,
    )


def train(recipe: Recipe | None, out_dir: str | Path, *, resume: str | Path | None = None,
          stop_after: int | None = None, console=None) -> Path:
    """Run (or continue) a training run; returns the path of ``last.pt``.

    ``resume``: a checkpoint of this run; training continues from its step with its recipe (pass
    ``recipe=None``; a recipe given with ``resume`` is ignored).
    ``stop_after``: stop (with a checkpoint) once this global step is reached, e.g. to split a long
    CPU run into sessions; the schedule still spans ``recipe.steps``.
    """
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    console = console or Console()
    ctx = DistContext.from_env()
    state = None
    if resume is not None:
        state = load_checkpoint(resume)
        recipe = Recipe.from_dict(state["recipe"])
    elif recipe is None:
        raise ValueError("train() needs a recipe unless it resumes a checkpoint")
    out = Path(out_dir)
    if ctx.main:
        out.mkdir(parents=True, exist_ok=True)

    torch.manual_seed(recipe.seed)
    if recipe.init and state is None:
        model, _ = model_from_checkpoint(recipe.init)
        model.configure_head(head=recipe.head)
    else:
        model = build_model(recipe.preset, head=recipe.head, **recipe.model_overrides())
    model = model.to(ctx.device).train()
    cfg = model.cfg
    net: torch.nn.Module = model
    if ctx.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None)
    opt = torch.optim.AdamW(model.parameters(), lr=recipe.lr, weight_decay=recipe.weight_decay)
    sched = _schedule(opt, recipe)
    amp_dtype = autocast_dtype(recipe.amp, ctx.device)
    scaler = torch.amp.GradScaler("cuda", enabled=amp_dtype == torch.float16)
    step = 0
    if state is not None:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        if state.get("scaler"):
            scaler.load_state_dict(state["scaler"])
        torch.set_rng_state(state["rng"]["torch"])
        step = int(state["step"])
    end = min(recipe.steps, stop_after) if stop_after else recipe.steps

    train_set, val_set = build_datasets(recipe, cfg.max_disp)
    augment = Augment(crop=tuple(recipe.crop), colour=recipe.colour_aug, occlusion=recipe.occlusion_aug,
                      occlusion_size=tuple(recipe.occlusion_size))
    keyed = KeyedSamples(train_set, augment, recipe.seed)
    sampler = ResumableSampler(keyed, ctx, recipe.seed)
    per_epoch = len(sampler) // recipe.batch_size
    if per_epoch < 1:
        raise ValueError(f"{len(train_set)} training samples are fewer than one batch of {recipe.batch_size} per process")

    writer = None
    if ctx.main:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tb"))

    def payload(metrics: dict[str, float]) -> dict[str, Any]:
        return {
            "package_version": __version__, "step": step, "model": model.state_dict(), "config": model.cfg.to_dict(),
            "recipe": recipe.to_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
            "scaler": scaler.state_dict() if scaler.is_enabled() else None,
            "rng": {"torch": torch.get_rng_state()}, "metrics": metrics,
            "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        }

    def checkpoint(metrics: dict[str, float], periodic: bool) -> None:
        if not ctx.main:
            return
        if periodic:
            save_checkpoint(out / f"ckpt_{step:07d}.pt", payload(metrics))
        save_checkpoint(out / "last.pt", payload(metrics))

    progress = Progress(
        TextColumn("[bold]train[/] step {task.completed}/{task.total}"), BarColumn(),
        TextColumn("loss {task.fields[loss]:.3f}  EPE {task.fields[epe]:.2f}  {task.fields[ips]:.2f} it/s"),
        TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
        console=console, disable=not ctx.main,
    )
    metrics: dict[str, float] = dict(state.get("metrics", {})) if state else {}
    t_last, steps_since = time.perf_counter(), 0
    try:
        with progress:
            task = progress.add_task("train", total=end, completed=step, loss=float("nan"), epe=float("nan"), ips=0.0)
            while step < end:
                epoch, within = divmod(step, per_epoch)
                sampler.set_epoch(epoch)
                sampler.start = within * recipe.batch_size
                loader = DataLoader(keyed, batch_size=recipe.batch_size, sampler=sampler, drop_last=True,
                                    num_workers=recipe.workers, persistent_workers=False)
                for batch in loader:
                    model.configure_head(head="expectation" if step < recipe.expectation_warmup else recipe.head)
                    left, right = batch["left"].to(ctx.device), batch["right"].to(ctx.device)
                    gt, valid = batch["disp"].to(ctx.device), batch["valid"].to(ctx.device)
                    mask = training_mask(gt, valid, cfg.max_disp)
                    with torch.autocast(ctx.device.type, dtype=amp_dtype or torch.float32, enabled=amp_dtype is not None):
                        out_maps = net(left, right)
                    loss, terms = stereo_loss(out_maps, gt, mask, recipe)
                    opt.zero_grad(set_to_none=True)
                    scaler.scale(loss).backward()
                    scaler.unscale_(opt)
                    grad_norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), recipe.clip))
                    scaler.step(opt)
                    scaler.update()
                    sched.step()
                    step += 1
                    steps_since += 1
                    with torch.no_grad():
                        epe = float((out_maps["refined"].detach() - gt).abs()[mask].mean()) if mask.any() else float("nan")
                    now = time.perf_counter()
                    ips = steps_since / max(now - t_last, 1e-9)
                    progress.update(task, completed=step, loss=terms["loss"], epe=epe, ips=ips)
                    if writer is not None and (step % recipe.log_every == 0 or step == end):
                        for k, v in terms.items():
                            writer.add_scalar(f"train/{k}", v, step)
                        writer.add_scalar("train/epe", epe, step)
                        writer.add_scalar("train/lr", sched.get_last_lr()[0], step)
                        writer.add_scalar("train/grad_norm", grad_norm, step)
                        writer.add_scalar("train/samples_per_s", ips * recipe.batch_size * ctx.world, step)
                        console.log(f"step {step}/{recipe.steps} loss {terms['loss']:.4f} epe {epe:.3f} "
                                    f"lr {sched.get_last_lr()[0]:.2e} {ips:.2f} it/s")
                        t_last, steps_since = now, 0
                    if step % recipe.val_every == 0 or step == end:
                        if ctx.main:
                            metrics = {f"val_{k}": v for k, v in validate(model, val_set, ctx.device, cfg.max_disp).items()}
                            metrics["step"] = step
                            writer.add_scalar("val/epe", metrics["val_epe"], step)
                            writer.add_scalar("val/bad3", metrics["val_bad3"], step)
                            console.log(f"validation at step {step}: EPE {metrics['val_epe']:.3f} px, "
                                        f"bad-3 {metrics['val_bad3']:.2f} %")
                    if step % recipe.ckpt_every == 0 and step != end:
                        checkpoint(metrics, periodic=True)
                    if step >= end:
                        break
        if ctx.world > 1:  # prove the ranks agree: every rank's checksum lands in the final checkpoint
            sums: list[str | None] = [None] * ctx.world
            dist.all_gather_object(sums, parameter_checksum(model))
            metrics["rank_checksums"] = sums
        checkpoint(metrics, periodic=step % recipe.ckpt_every == 0)
    except KeyboardInterrupt:
        checkpoint(metrics, periodic=False)  # resumable from the last completed step
        if ctx.main:
            console.print(f"interrupted at step {step}; resume with: stereorisk train --resume {out / 'last.pt'}")
        raise
    finally:
        if writer is not None:
            writer.close()
        if ctx.world > 1 and dist.is_initialized():
            dist.destroy_process_group()
    return out / "last.pt"
