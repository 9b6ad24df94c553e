"""``stereorisk train`` and ``stereorisk models``: training runs and the model presets."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Optional

import typer
from rich.table import Table

from stereorisk.errors import StereoRiskError, one_line

from .common import FLAG, HEADS, UserError, workers_value, choice, command, console, parse_recipe_value, parse_size, require_torch_for


@command()
def models() -> None:
    """List the models shipped with this install (--model NAME), the model presets with their
    parameter counts and hypothesis settings, and the published networks whose official checkpoints
    load (--model ARCH:PATH).

    Example: stereorisk models
    """
    from stereorisk.runtime.predict import shipped_models

    table = Table(title="Shipped models (--model NAME; default: default)")
    for col in ("name", "file", "installed", "card"):
        table.add_column(col)
    for name, path, installed in shipped_models():
        card = path.with_suffix(".json")
        table.add_row(name, str(path), "yes" if installed else "no (not in this release)",
                      str(card) if installed and card.is_file() else "-")
    console.print(table)
    try:
        require_torch_for("models")
    except StereoRiskError as exc:  # a runtime-only install (.[cpu]) still lists what it can run
        console.print(f"the presets and the published networks: {one_line(exc)}")
        return
    from stereorisk import PRESETS
    from stereorisk.config import ARCH_PRESETS, ARCHS
    from stereorisk.nn.networks import network_from_config
    from stereorisk.nn.official import OFFICIAL_PARAMETERS, build_arch

    table = Table(title="Model presets (train --preset)")
    for col in ("preset", "parameters", "max disp (px)", "coarse hyp.", "refined hyp.", "hourglasses"):
        table.add_column(col, justify="right" if col != "preset" else "left")
    for name, cfg in {**PRESETS, **ARCH_PRESETS}.items():
        net = network_from_config(cfg)
        n = sum(p.numel() for p in net.parameters())
        if name in ARCH_PRESETS:  # the 2-D network: one 1/4-resolution volume, the hypotheses as channels
            hyp, fine = f"{net.planes} (1/4 res., 2-D)", "-"
            glasses = f"- (2-D U-Net, {cfg.cost_filter}-block cost filter)" if cfg.cost_filter else "- (2-D U-Net)"
        else:
            hyp, fine, glasses = str(cfg.coarse_hypotheses), str(cfg.fine_hypotheses), f"{cfg.coarse_hourglasses}+{cfg.fine_hourglasses}"
        table.add_row(name, f"{n:,}", f"{cfg.max_disp:g}", hyp, fine, glasses)
    console.print(table)
    table = Table(title="Published networks (official checkpoints: --model ARCH:PATH; heads: expectation, risk)")
    for col in ("network", "parameters", "official", "max disp (px)", "hypotheses (full res.)"):
        table.add_column(col, justify="right" if col != "network" else "left")
    for arch in ARCHS:
        net = build_arch(arch)
        n = sum(p.numel() for p in net.parameters())
        table.add_row(arch, f"{n:,}", f"{OFFICIAL_PARAMETERS[arch]:,}", f"{net.cfg.max_disp:g}", f"{int(net.cfg.max_disp)} (1 px)")
    console.print(table)


@command()
def train(
    recipe: str = typer.Option("synthetic", "--recipe", "-r", help="Named recipe: sceneflow, kitti15, kitti12, synthetic, default-model, custom (fine-tune on your ROOT/left, right, disp: --data ROOT --init MODEL.pt)."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Run folder for checkpoints and TensorBoard logs (default: runs/RECIPE)."),
    data: Optional[Path] = typer.Option(None, "--data", help="Dataset root for a benchmark recipe."),
    preset: Optional[str] = typer.Option(None, "--preset", callback=choice("paper", "small", "tiny", "fast"), help="Model preset: paper, small, tiny (the cascade), fast (the 2-D CPU network)."),
    head: Optional[str] = typer.Option(None, "--head", callback=choice(*HEADS), help="Disparity head: risk, huber (--set beta=...) or expectation."),
    steps: Optional[int] = typer.Option(None, "--steps", min=1, help="Total iterations of the schedule."),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", "-b", min=1, help="Global batch of one optimizer step (all processes and accumulation steps; the learning rates are for the recipe's)."),
    grad_accum: Optional[int] = typer.Option(None, "--grad-accum", min=1, help="Micro-batches accumulated per optimizer step (per-device batch = batch / (processes x this))."),
    crop: Optional[str] = typer.Option(None, "--crop", help="Training crop HEIGHTxWIDTH (multiples of 32)."),
    lr: Optional[float] = typer.Option(None, "--lr", help="Peak learning rate of the OneCycle schedule."),
    init: Optional[Path] = typer.Option(None, "--init", help="Start from this checkpoint's weights (fine-tuning)."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of initialisation, data order and augmentation."),
    workers: Optional[int] = typer.Option(None, "--workers", min=0, callback=workers_value, help="Data-loading worker processes (at most the CPU count)."),
    resume: Optional[Path] = typer.Option(None, "--resume", help="Continue the run of this checkpoint (its recipe is used)."),
    stop_after: Optional[int] = typer.Option(None, "--stop-after", min=1, help="Stop with a checkpoint at this step (resume later)."),
    set_: list[str] = typer.Option([], "--set", help="Override any recipe field: --set field=value (repeatable)."),
    force: bool = typer.Option(False, "--force", metavar=FLAG, help="Start a new run in a folder that holds one (replaces its last.pt)."),
    dry_run: bool = typer.Option(False, "--dry-run", metavar=FLAG, help="Train nothing: measure one step of the recipe (peak memory per device, time) and exit."),
    devices: int = typer.Option(1, "--devices", min=1, max=4096, help="With --dry-run: the number of processes (GPUs) to plan the per-device batch for."),
) -> None:
    """Train Stereo Risk. Multi-GPU / multi-node: launch the same command with torchrun.

    Examples:

      stereorisk train --recipe synthetic --preset small --steps 200 --out runs/demo

      stereorisk train --resume runs/demo/last.pt

      torchrun --nproc_per_node 4 -m stereorisk.cli.app train --recipe sceneflow --data datasets/SceneFlow

      stereorisk train --recipe kitti15 --data datasets/KITTI2015 --init runs/sceneflow/last.pt

      stereorisk train --recipe sceneflow --data datasets/SceneFlow --dry-run --devices 4
    """
    require_torch_for("train")
    from stereorisk.train.loop import train as run_training

    given = {"data": data, "preset": preset, "head": head, "steps": steps, "batch_size": batch_size,
             "grad_accum": grad_accum, "lr": lr, "init": init, "seed": seed, "workers": workers}
    if resume is not None:
        resume_amp = _resume_amp(set_, [v for v in (*given.values(), crop) if v is not None], dry_run)
        rec, out_dir = None, out or resume.parent
    else:
        resume_amp, rec = None, _recipe(recipe, given, crop, set_)
        out_dir = out or Path("runs") / recipe
    if dry_run:
        _dry_run(rec, devices)
        return
    try:
        last = run_training(rec, out_dir, resume=resume, stop_after=stop_after, console=console, force=force,
                            amp=resume_amp)
    except OSError as exc:
        raise UserError(f"cannot write the run ({exc.strerror or exc}); free space or choose another --out") from None
    if int(os.environ.get("RANK", "0")) == 0:  # under torchrun only rank 0 writes and reports
        _report(last)


def _resume_amp(set_: list[str], given: list[Any], dry_run: bool) -> Optional[str]:
    """--resume: the precision a resumed run continues in (--set amp=...), the only field that may
    change (a run recorded in fp32 stays fp32 on a bf16 CPU unless asked); every other is the run's own."""
    if given or any(item.partition("=")[0] != "amp" for item in set_):
        raise UserError("--resume continues a run with its own recipe; drop the other recipe options "
                        "(only --set amp=... may change)")
    amp = None
    for item in set_:
        amp = item.partition("=")[2]
        if amp not in ("auto", "off", "bf16", "fp16"):
            raise UserError(f"--set {item!r}: amp must be auto, off, bf16 or fp16")
    if dry_run:
        raise UserError("--dry-run measures a recipe: pass --recipe (and its options), not --resume")
    return amp


def _recipe(recipe: str, given: dict[str, Any], crop: Optional[str], set_: list[str]):
    """The named recipe with the flags' and --set's overrides (each checked and parsed)."""
    from stereorisk.train.loop import RECIPES, Recipe, get_recipe

    if recipe not in RECIPES:
        raise typer.BadParameter(f"choose one of {', '.join(RECIPES)}, got {recipe!r}", param_hint="--recipe")
    overrides: dict[str, Any] = {name: str(v) if isinstance(v, Path) else v for name, v in given.items() if v is not None}
    if crop is not None:
        overrides["crop"] = parse_size(crop, "--crop")
    defaults = RECIPES[recipe]
    for item in set_:
        key, sep, raw = item.partition("=")
        if not sep or not hasattr(defaults, key):
            raise UserError(f"--set {item!r}: expected field=value with a recipe field ({', '.join(Recipe.__dataclass_fields__)})")
        overrides[key] = parse_recipe_value(key, raw, getattr(defaults, key), str(Recipe.__dataclass_fields__[key].type))
    return get_recipe(recipe, **overrides)


def _report(last: Path) -> None:
    """Where the run's checkpoint is and what to run next."""
    from stereorisk.nn.checkpoint import load_checkpoint

    state = load_checkpoint(last)
    step, total = int(state["step"]), int(state["recipe"]["steps"])
    console.print(f"checkpoint: {last} (step {step} of {total})")
    if step < total:
        console.print(f"next: stereorisk train --resume {last}   (to continue)")
    else:
        console.print(f"the run is complete; next: stereorisk export --onnx --dynamic --checkpoint {last}")


def _dry_run(rec: Any, devices: int) -> None:
    """Print what one device needs for ``rec`` (stereorisk.train.dryrun)."""
    from stereorisk.train.dryrun import dry_run

    try:
        r = dry_run(rec, devices)
    except (StereoRiskError, RuntimeError) as exc:  # RuntimeError: torch's out of memory on the device
        raise UserError(f"--dry-run: {one_line(exc, limit=2000)}") from None
    gib = 1024 ** 3
    table = Table(title=f"recipe {rec.name}: one training step on {r['device']}", show_header=False)
    table.add_column(justify="left")
    table.add_column(justify="right")
    rows = [
        ("global batch", f"{r['global_batch']} = {r['devices']} device(s) x {r['per_device_batch']} x {r['grad_accum']} accumulation"),
        ("crop", f"{r['crop'][0]}x{r['crop'][1]} px"),
        ("model", f"{rec.preset} ({r['parameters']:,} parameters), {rec.head} head"),
        ("precision", f"{r['amp']} autocast" if r["amp"] != "fp32" else "fp32"),
        ("activation checkpointing", "on" if r["activation_checkpointing"] else "off"),
        ("peak memory per device", f"{r['peak_bytes'] / gib:.2f} GiB"
         + (" (process peak, incl. the runtime)" if r["device"] == "cpu" else "")),
        ("held before the step", f"{r['before_bytes'] / gib:.2f} GiB"),
        ("one micro-batch step", f"{r['step_seconds']:.2f} s (the first step; later ones are faster on GPUs)"),
    ]
    for k, v in rows:
        table.add_row(k, v)
    console.print(table)
