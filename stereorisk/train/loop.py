"""Training: the data pipeline, mixed precision, the schedule and the loop, with atomic
checkpoints and exact resume.

Discipline follows torchvision's stereo references: one process per device under ``torchrun``,
a ``DistributedSampler``, rank 0 alone logs and writes, and ``--resume`` restores model, optimizer,
scheduler, step and data position. Exactness of resume rests on two things: every sample's
augmentation is drawn from ``default_rng([seed, epoch, index])`` (independent of workers and of
where a run started), and the sampler can start mid-epoch. Recipes live in :mod:`stereorisk.train.recipes`,
the process context and sampler in :mod:`stereorisk.train.distributed`, the loss in :mod:`stereorisk.train.loss`,
validation in :mod:`stereorisk.train.validation`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import ConcatDataset, DataLoader, Dataset, Subset

from stereorisk.errors import StereoRiskError
from stereorisk import __version__
from stereorisk.train.augment import Augment
from stereorisk.nn.checkpoint import load_checkpoint, model_from_checkpoint, save_checkpoint
from stereorisk.data import DATASETS, SyntheticStereo
from stereorisk.data.mixed import MixedScenes
from stereorisk.data.photopairs import PhotoStereo
from stereorisk.data.base import Sample
from stereorisk.train.distill import Teacher, teacher_for
from stereorisk.train.distributed import DistContext, ResumableSampler, parameter_checksum
from stereorisk.train.loss import stereo_loss, training_mask
from stereorisk.config import get_config
from stereorisk.nn.model import with_features
from stereorisk.nn.networks import network_from_config
from stereorisk.train.recipes import RECIPES, Recipe, get_recipe
from stereorisk.train.signals import ignore_stop_signals, signals_held
from stereorisk.runtime import cpu_supports_bf16  # re-exported: the one bf16 capability check
from stereorisk.train.precision import autocast_dtype, guard_shallow_conv3d, precision_note
from stereorisk.train.validation import validate

__all__ = ["RECIPES", "Recipe", "autocast_dtype", "build_datasets", "cpu_supports_bf16", "get_recipe", "stereo_loss",
           "to_tensors", "train", "training_mask"]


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


def _hold_out(full: Dataset, n: int) -> tuple[Dataset, Dataset]:
    """The last ``n`` pairs (at most a tenth, at least one unless ``n`` is 0) for validation."""
    n_val = min(n, max(len(full) // 10, 1))
    return Subset(full, range(len(full) - n_val)), Subset(full, range(len(full) - n_val, len(full)))


def build_datasets(recipe: Recipe, max_disp: float) -> tuple[Dataset, Dataset]:
    """``(train, val)`` datasets of the recipe; validation pairs are never trained on, and
    ``val_samples=0`` trains on every pair (``val`` is then empty)."""
    if recipe.dataset == "synthetic":
        h, w = recipe.crop
        gen_max = min(recipe.synthetic_max_disp, max_disp)
        # scale/stretch needs frames larger than the crop (RAFT-Stereo scales SceneFlow's 540x960)
        th, tw = (h + 32, w + 64) if recipe.zero_shot_aug else (h, w)
        train = SyntheticStereo(recipe.synthetic_length, seed=recipe.seed, height=th, width=tw, max_disp=gen_max)
        held_out = recipe.seed + 1_000_003
        n_val = max(recipe.val_samples, 1)
        val = SyntheticStereo(n_val, seed=held_out, height=h, width=w, max_disp=gen_max)
        if not recipe.photo_share:
            return train, Subset(val, range(recipe.val_samples))
        photo = dict(max_disp=gen_max, photo_dir=recipe.photo_dir)
        train = MixedScenes(train, PhotoStereo(recipe.synthetic_length, seed=recipe.seed, height=th, width=tw, **photo),
                            recipe.photo_share, recipe.seed)
        n_photo = round(recipe.val_samples * recipe.photo_share)  # validation: both kinds, reported apart
        photos = PhotoStereo(max(n_photo, 1), seed=held_out, height=h, width=w, **photo)
        return train, ConcatDataset([Subset(val, range(recipe.val_samples - n_photo)), Subset(photos, range(n_photo))])
    if recipe.dataset == "sceneflow":
        cls = DATASETS["sceneflow"]
        test = cls(recipe.data, "test", pass_=recipe.sceneflow_pass, max_disp=max_disp)
        return (cls(recipe.data, "train", pass_=recipe.sceneflow_pass, max_disp=max_disp),
                Subset(test, range(min(recipe.val_samples, len(test)))))
    if recipe.dataset == "kitti-mix":  # both benchmarks; each holds out its share of the validation pairs
        root = Path(recipe.data)
        parts = [_hold_out(DATASETS[name](root / folder), n) for (name, folder), n in
                 zip((("kitti12", "KITTI2012"), ("kitti15", "KITTI2015")),
                     (recipe.val_samples // 2, recipe.val_samples - recipe.val_samples // 2))]
        return ConcatDataset([t for t, _ in parts]), ConcatDataset([v for _, v in parts])
    return _hold_out(DATASETS[recipe.dataset](recipe.data), recipe.val_samples)  # the last training pairs


# --- the loop --------------------------------------------------------------------------------

def _schedule(opt: torch.optim.Optimizer, recipe: Recipe) -> torch.optim.lr_scheduler.OneCycleLR:
    div = 25.0  # OneCycle's start lr = peak / 25, then linear warm-up and linear decay to final_lr
    return torch.optim.lr_scheduler.OneCycleLR(
        # steps + 1: the scheduler is stepped after every iteration, and stepping OneCycle to exactly
        # total_steps would extrapolate past final_lr (to a negative rate).
        opt, max_lr=recipe.lr, total_steps=recipe.steps + 1, pct_start=recipe.pct_start, anneal_strategy="linear",
        cycle_momentum=False, div_factor=div, final_div_factor=(recipe.lr / div) / recipe.final_lr,
    )


def optimisation(model: torch.nn.Module, recipe: Recipe, device: torch.device):
    """``(optimizer, scheduler, autocast dtype or None, grad scaler)`` of a recipe: AdamW, the
    OneCycle schedule, the recipe's autocast on ``device`` (bf16 on a CPU whose depth-2 Conv3d
    gradient is wrong keeps those layers of ``model`` in fp32: ``guard_shallow_conv3d``) and a
    scaler that is on only for fp16."""
    # Trainable parameters only: a frozen backbone's (requires_grad False) never steps. For a network
    # without one this is every parameter, in the same order, so older optimizer states resume.
    trainable = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(trainable, lr=recipe.lr, weight_decay=recipe.weight_decay)
    amp_dtype = autocast_dtype(recipe.amp, device)
    guard_shallow_conv3d(model, amp_dtype, device)
    return opt, _schedule(opt, recipe), amp_dtype, torch.amp.GradScaler("cuda", enabled=amp_dtype == torch.float16)


def _optimisation_step(net, model, batches: list[dict[str, torch.Tensor]], recipe: Recipe, device: torch.device,
                       amp_dtype: torch.dtype | None, opt, scaler, sched, teacher: Teacher | None = None) -> dict[str, float]:
    """One optimizer step over ``batches`` (``grad_accum`` micro-batches of the per-device batch):
    forward (under autocast), loss, backward of each (gradients summed, each loss divided by their
    number, so the step equals one of the whole batch up to batch-norm statistics), then clipping,
    optimizer and schedule step. DDP all-reduces the gradients once, after the last micro-batch.

    Returns the loss terms (means over the micro-batches) plus ``epe`` (training-batch end-point
    error, px, pooled over supervised pixels) and ``grad_norm``.
    """
    opt.zero_grad(set_to_none=True)
    totals: dict[str, float] = {}
    err_sum, err_count = 0.0, 0
    for i, batch in enumerate(batches):
        left, right = batch["left"].to(device), batch["right"].to(device)
        gt, valid = batch["disp"].to(device), batch["valid"].to(device)
        mask = training_mask(gt, valid, model.cfg.max_disp)
        last = i == len(batches) - 1
        sync = net.no_sync() if hasattr(net, "no_sync") and not last else contextlib.nullcontext()
        with sync:
            with torch.autocast(device.type, dtype=amp_dtype or torch.float32, enabled=amp_dtype is not None):
                out_maps = net(left, right)
            loss, terms = stereo_loss(out_maps, gt, mask, recipe)
            if teacher is not None:  # the KL to the teacher's distribution, at every pixel
                loss, terms = teacher.add_term(loss, terms, out_maps, left, right, recipe.distill_weight)
            if not math.isfinite(terms["loss"]):  # stop before a NaN update reaches the weights
                raise TrainingDiverged(f"the loss became non-finite ({terms['loss']}) at learning rate "
                                       f"{sched.get_last_lr()[0]:.3g}")
            scaler.scale(loss / len(batches)).backward()
        for k, v in terms.items():
            totals[k] = totals.get(k, 0.0) + v / len(batches)
        with torch.no_grad():
            err = (out_maps["refined"].detach() - gt).abs()[mask]
            err_sum, err_count = err_sum + float(err.sum()), err_count + err.numel()
    terms = totals
    scaler.unscale_(opt)
    terms["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(model.parameters(), recipe.clip))
    if not math.isfinite(terms["grad_norm"]) and not scaler.is_enabled():  # fp16's scaler skips such steps itself
        raise TrainingDiverged(f"the gradient became non-finite (norm {terms['grad_norm']}) at learning rate "
                               f"{sched.get_last_lr()[0]:.3g}; nothing was stepped")
    scaler.step(opt)
    scaler.update()
    sched.step()
    terms["epe"] = err_sum / err_count if err_count else float("nan")
    return terms


class TrainingDiverged(StereoRiskError):
    """Training produced a non-finite loss or non-finite weights; nothing non-finite was saved."""


def _weights_finite(model: torch.nn.Module) -> bool:
    return all(bool(torch.isfinite(t).all()) for t in model.state_dict().values() if t.is_floating_point())


def _log_step(writer, console, step: int, recipe: Recipe, terms: dict[str, float], lr: float,
              samples_per_s: float, ips: float) -> None:
    """TensorBoard scalars ``train/*`` and one console line."""
    for k in ("loss", "loss_coarse", "loss_refined", "loss_distill", "epe", "grad_norm"):
        if k in terms:  # loss_distill: a run with a teacher
            writer.add_scalar(f"train/{k}", terms[k], step)
    writer.add_scalar("train/lr", lr, step)
    writer.add_scalar("train/samples_per_s", samples_per_s, step)
    console.log(f"step {step}/{recipe.steps} loss {terms['loss']:.4f} epe {terms['epe']:.3f} lr {lr:.2e} {ips:.2f} it/s")


def _check_init_matches(cfg, recipe: Recipe) -> None:
    """The recipe records its preset and resume rebuilds the network from it: an ``--init``
    checkpoint of another architecture would train one network and record another."""
    want = get_config(recipe.preset, **recipe.model_overrides()).to_dict()
    have = cfg.to_dict()
    runtime = {"head", "iters", "solver", "tol", "kernel", "sigma", "beta"}  # head settings, not the architecture
    diff = [k for k, v in want.items() if k not in runtime and have[k] != v]
    if diff:
        raise StereoRiskError(f"`init` {recipe.init} holds a network that is not the recipe's preset '{recipe.preset}' "
                              f"(differs in {', '.join(diff[:4])}); pass the `preset` the checkpoint was trained with")


# The precision a checkpoint recorded -> the amp setting that reproduces it on any machine.
PRECISION_AMP = {"fp32": "off", "bf16": "bf16", "fp16": "fp16"}


def train(recipe: Recipe | None, out_dir: str | Path, *, resume: str | Path | None = None,
          stop_after: int | None = None, console=None, force: bool = False, amp: str | None = None) -> Path:
    """Run (or continue) a training run; returns the path of ``last.pt``.

    ``resume``: a checkpoint of this run; training continues from its step with its recipe (pass
    ``recipe=None``; a recipe given with ``resume`` is ignored).
    ``stop_after``: stop (with a checkpoint) once this global step is reached, e.g. to split a long
    CPU run into sessions; the schedule still spans ``recipe.steps``.
    ``amp``: on resume, the precision to continue in (auto | off | bf16 | fp16; it becomes the run's
    ``recipe.amp``). Without it a resumed run keeps the precision it recorded: ``auto`` resolves
    by CPU kind, and a run begun in fp32 on an AVX2-only CPU and continued in bf16 on one with
    AVX512-BF16 diverged within 10 steps (issue 34's photo-finetune, training loss 5 -> 65 px: that
    CPU's bf16 Conv3d weight gradient is wrong on depth-2 volumes, which bf16 now runs in fp32 there,
    :mod:`stereorisk.train.precision`).
    ``force``: start a new run in a folder that holds one (its ``last.pt`` is replaced; without it a
    ``StereoRiskError``). Non-finite loss or weights stop it with :class:`TrainingDiverged` (last good ``last.pt`` kept).
    """
    from rich.console import Console

    console = console or Console()
    ctx = DistContext.from_env()
    state, recipe, note = _run_recipe(recipe, resume, amp, ctx.device)
    torch.manual_seed(recipe.seed)
    model = _network(recipe, new_run=state is None).to(ctx.device).train()
    teacher, recipe = teacher_for(recipe, model, ctx.device)  # the recipe pins the teacher's SHA-256
    out = _run_folder(Path(out_dir), new_run=resume is None, force=force, main=ctx.main)  # after what can fail
    micro, cfg = recipe.per_device_batch(ctx.world), model.cfg
    net: torch.nn.Module = model
    if ctx.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None)
    opt, sched, amp_dtype, scaler = optimisation(model, recipe, ctx.device)
    if ctx.main and note:
        console.print(note)
    precision = {None: "fp32", torch.bfloat16: "bf16", torch.float16: "fp16"}[amp_dtype]
    step = _restore(state, model, opt, sched, scaler) if state is not None else 0
    end = min(recipe.steps, stop_after) if stop_after else recipe.steps
    if step >= end:  # a finished run, or --stop-after at or below the checkpoint's step
        why = "the run is complete" if step >= recipe.steps else f"`stop_after` {stop_after} is not past it"
        console.print(f"nothing to train: the checkpoint is at step {step} of {recipe.steps} ({why})")
        return Path(resume) if resume is not None else out / "last.pt"

    keyed, sampler, val_set = _data(recipe, cfg.max_disp, ctx)
    per_rank = micro * recipe.grad_accum  # samples each process consumes per optimizer step
    per_epoch = len(sampler) // per_rank
    if per_epoch < 1:
        raise StereoRiskError(f"{len(keyed)} training samples are fewer than one global batch of {recipe.batch_size}")
    if ctx.main and state is None:
        console.print(f"global batch {recipe.batch_size} = {ctx.world} process(es) x {micro} per device x "
                      f"{recipe.grad_accum} accumulation step(s); peak lr {recipe.lr:g}")

    writer = _tensorboard(out) if ctx.main else None

    def checkpoint(metrics: dict[str, float], periodic: bool) -> None:
        if ctx.main:
            _save(out, step, periodic, model, recipe, opt, sched, scaler, metrics, precision)

    progress = _progress_bar(console, ctx.main)
    metrics: dict[str, float] = dict(state.get("metrics", {})) if state else {}
    t_last, steps_since = time.perf_counter(), 0
    try:
        with progress:
            task = progress.add_task("train", total=end, completed=step, loss=float("nan"), epe=float("nan"), ips=0.0)
            for group in _step_batches(keyed, sampler, recipe, micro, per_rank, per_epoch, step):
                model.configure_head(head="expectation" if step < recipe.expectation_warmup else recipe.head)
                terms = _optimisation_step(net, model, group, recipe, ctx.device, amp_dtype, opt, scaler, sched, teacher)
                step += 1
                steps_since += 1
                now = time.perf_counter()
                ips = steps_since / max(now - t_last, 1e-9)
                progress.update(task, completed=step, loss=terms["loss"], epe=terms["epe"], ips=ips)
                if writer is not None and (step % recipe.log_every == 0 or step == end):
                    _log_step(writer, console, step, recipe, terms, sched.get_last_lr()[0], ips * recipe.batch_size, ips)
                    t_last, steps_since = now, 0
                if (step % recipe.val_every == 0 or step == end) and ctx.main and len(val_set):
                    metrics = _validation(model, val_set, ctx.device, cfg.max_disp, step, writer, console)
                if step % recipe.ckpt_every == 0 and step != end:
                    checkpoint(metrics, periodic=True)
                if step >= end:
                    break
        if ctx.world > 1:  # prove the ranks agree: every rank's checksum lands in the final checkpoint
            metrics["rank_checksums"] = _rank_checksums(model, ctx.world)
        checkpoint(metrics, periodic=step % recipe.ckpt_every == 0)
        if ctx.world > 1:
            # Tear down together: a rank that destroys its gloo pairs while rank 0 is still writing
            # the checkpoint makes the other end abort (SIGABRT) at exit.
            dist.barrier()
    except TrainingDiverged as exc:
        raise TrainingDiverged(f"{exc}; stopped at step {step}, the last good checkpoint ({out / 'last.pt'}) is kept: "
                               "lower `lr` (or the gradient clip, `clip`) and start again") from None
    except KeyboardInterrupt:
        with signals_held():  # a second Ctrl-C / SIGTERM waits until the checkpoint is whole
            checkpoint(metrics, periodic=False)  # resumable from the last completed step
            _say_interrupted(console, ctx.main, step, out)
        raise
    finally:
        if writer is not None:
            writer.close()
        if ctx.world > 1 and dist.is_initialized():
            dist.destroy_process_group()
    return out / "last.pt"


def _say_interrupted(console, main: bool, step: int, out: Path) -> None:
    if main:
        console.print(f"interrupted at step {step}; resume with: stereorisk train --resume {out / 'last.pt'}")


def _step_batches(keyed, sampler, recipe: Recipe, micro: int, per_rank: int, per_epoch: int, step: int):
    """The micro-batch groups of the optimizer steps from ``step`` on, one group per step, epoch
    after epoch in the resumable sampler's order (an epoch's remainder makes no partial step)."""
    while True:
        epoch, within = divmod(step, per_epoch)
        sampler.set_epoch(epoch)
        sampler.start = within * per_rank
        batches = iter(DataLoader(keyed, batch_size=micro, sampler=sampler, drop_last=True,
                                  num_workers=recipe.workers, persistent_workers=False,
                                  worker_init_fn=ignore_stop_signals if recipe.workers else None))
        while True:
            # A stop signal mid-fetch would raise inside the worker's file-descriptor handover and
            # reset it (the worker then prints a ConnectionResetError traceback): it waits for the batch.
            with signals_held():
                group = list(itertools.islice(batches, recipe.grad_accum))
            if len(group) < recipe.grad_accum:
                break
            yield group
            step += 1


def _save(out: Path, step: int, periodic: bool, model, recipe: Recipe, opt, sched, scaler, metrics: dict[str, float],
          precision: str) -> None:
    """``last.pt`` (and with ``periodic`` ``ckpt_STEP.pt``): everything a resumed run needs; never
    non-finite weights (:class:`TrainingDiverged`)."""
    if not _weights_finite(model):  # never save (or resume from) NaN weights
        raise TrainingDiverged(f"the weights became non-finite by step {step}")
    payload = {
        "package_version": __version__, "step": step, "model": model.state_dict(), "config": model.cfg.to_dict(),
        "recipe": recipe.to_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
        "scaler": scaler.state_dict() if scaler.is_enabled() else None,
        "rng": {"torch": torch.get_rng_state()}, "metrics": metrics, "precision": precision,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    if periodic:
        save_checkpoint(out / f"ckpt_{step:07d}.pt", payload)
    save_checkpoint(out / "last.pt", payload)


def _progress_bar(console, main: bool):
    """The training bar: step, loss, EPE and iterations per second (rank 0 only)."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    return Progress(TextColumn("[bold]train[/] step {task.completed}/{task.total}"), BarColumn(),
                    TextColumn("loss {task.fields[loss]:.3f}  EPE {task.fields[epe]:.2f}  {task.fields[ips]:.2f} it/s"),
                    TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(), console=console, disable=not main)


def _run_recipe(recipe: Recipe | None, resume: str | Path | None, amp: str | None,
                device: torch.device) -> tuple[dict[str, Any] | None, Recipe, str | None]:
    """``(state or None, recipe, note)``: a resumed run's checkpoint and recipe, else ``recipe``; a
    precision the device cannot train in is refused here, before any folder exists, and ``note``
    says why ``amp=auto`` trains in fp32 where the CPU has bf16 (:mod:`stereorisk.train.precision`)."""
    state = None
    if resume is not None:
        state, recipe = _resumed(resume, amp)
    elif recipe is None:
        raise StereoRiskError("train() needs a recipe unless it resumes a checkpoint")
    autocast_dtype(recipe.amp, device)
    return state, recipe, precision_note(recipe.amp, device)


def _resumed(resume: str | Path, amp: str | None) -> tuple[dict[str, Any], Recipe]:
    """A checkpoint to continue and its recipe, with the precision it continues in (``amp``, else
    the one it recorded: see :func:`train`)."""
    state = load_checkpoint(resume)
    missing = [k for k in ("optimizer", "scheduler", "rng", "recipe", "step") if k not in state]
    if missing:
        raise StereoRiskError(f"{resume} holds weights only (no {', '.join(missing)}): it cannot be resumed; start a "
                              f"new run from its weights with `init` {resume}")
    try:
        recipe = Recipe.from_dict(state["recipe"])
    except (TypeError, ValueError) as exc:
        raise StereoRiskError(f"{resume}: its recipe is not valid ({str(exc).splitlines()[0]})") from None
    if amp is None and recipe.amp == "auto" and state.get("precision") in PRECISION_AMP:
        amp = PRECISION_AMP[state["precision"]]
    return state, dataclasses.replace(recipe, amp=amp) if amp is not None else recipe


def _network(recipe: Recipe, new_run: bool):
    """The run's network: ``recipe.init``'s weights (with other features grafted where the recipe
    names them), else a new one with the ImageNet backbone's weights (a resumed run loads its own)."""
    if recipe.init and new_run:
        model, _ = model_from_checkpoint(recipe.init)
        model.configure_head(**recipe.head_settings())
        if recipe.features and recipe.features != model.cfg.features:
            model = with_features(model, recipe.features)
        _check_init_matches(model.cfg, recipe)
    else:
        model = network_from_config(recipe.model_config())
        if new_run:
            model.load_pretrained_backbone()
    model.activation_checkpointing = recipe.activation_checkpointing
    return model


def _restore(state: dict[str, Any], model, opt, sched, scaler) -> int:
    """Load a resumed run's weights, optimizer, schedule, loss scaler and RNG; returns its step."""
    model.load_state_dict(state["model"])
    opt.load_state_dict(state["optimizer"])
    sched.load_state_dict(state["scheduler"])
    if state.get("scaler"):
        scaler.load_state_dict(state["scaler"])
    torch.set_rng_state(state["rng"]["torch"])
    return int(state["step"])


def _run_folder(out: Path, new_run: bool, force: bool, main: bool) -> Path:
    """The run's folder (made by rank 0); a new run never replaces another's ``last.pt`` without ``force``."""
    previous = out / "last.pt"
    if new_run and previous.exists() and not force:
        raise StereoRiskError(f"{out} already holds a run ({previous}); continue it with 'stereorisk train --resume "
                              f"{previous}', start over there with `force`, or choose another `out`")
    if main:
        out.mkdir(parents=True, exist_ok=True)
    return out


def _tensorboard(out: Path):
    """The run's TensorBoard writer (``OUT/tb``)."""
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(out / "tb"))


def _data(recipe: Recipe, max_disp: float, ctx: DistContext):
    """``(keyed training samples, their resumable sampler, the validation set)`` of a recipe."""
    train_set, val_set = build_datasets(recipe, max_disp)
    keyed = KeyedSamples(train_set, _augment(recipe, max_disp), recipe.seed)
    return keyed, ResumableSampler(keyed, ctx, recipe.seed), val_set


def _augment(recipe: Recipe, max_disp: float) -> Augment:
    """The recipe's augmentation (zero-shot: the photometric and geometric set, else crop, colour, occlusion)."""
    opts = dict(crop=tuple(recipe.crop), colour=recipe.colour_aug, occlusion=recipe.occlusion_aug,
                occlusion_size=tuple(recipe.occlusion_size))
    return Augment.zero_shot(**opts, max_disp=max_disp) if recipe.zero_shot_aug else Augment(**opts)


def _validation(model, val_set, device, max_disp: float, step: int, writer, console) -> dict[str, float]:
    """Validate, log to TensorBoard (val/epe, val/bad3, per scene kind where mixed) and the console."""
    metrics: dict[str, float] = {f"val_{k}": v for k, v in validate(model, val_set, device, max_disp).items()}
    metrics["step"] = step
    for k, v in metrics.items():
        if k.startswith("val_"):
            writer.add_scalar("val/" + k[4:], v, step)
    kinds = "".join(f", {k[8:]} {v:.3f}" for k, v in metrics.items() if k.startswith("val_epe_"))
    console.log(f"validation at step {step}: EPE {metrics['val_epe']:.3f} px{kinds}, bad-3 {metrics['val_bad3']:.2f} %")
    return metrics


def _rank_checksums(model, world: int) -> list[str | None]:
    """Every rank's parameter checksum (they must agree)."""
    sums: list[str | None] = [None] * world
    dist.all_gather_object(sums, parameter_checksum(model))
    return sums
