"""``stereorisk``: the command-line entry point.

``main()`` maps the errors a user can cause to one line and a non-zero exit code; anything else is
a bug and shows its traceback (always, or for user errors too with ``STEREORISK_DEBUG=1``).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any, Optional

import typer
from rich.console import Console
from rich.table import Table

import stereorisk

app = typer.Typer(
    name="stereorisk",
    help=(
        "Stereo Risk (ICML 2024): deep stereo matching with continuous L1-risk minimisation.\n\n"
        "Train the network, evaluate it on the benchmarks, export it to ONNX / TorchScript and "
        "run it on a GPU or CPU."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console()
err_console = Console(stderr=True, soft_wrap=True)  # one-line errors stay one line


class UserError(Exception):
    """A problem with the user's input: printed as one line, exit code 1."""


def _require_torch(command: str) -> None:
    """Commands that need PyTorch say which extra brings it when it is missing."""
    from stereorisk.predict import require_torch

    try:
        require_torch(f"stereorisk {command}")
    except ValueError as exc:
        raise UserError(str(exc)) from None


def _version(value: bool) -> None:
    if value:
        console.print(f"stereorisk {stereorisk.__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version and exit."),
) -> None:
    """Stereo Risk command line."""


@app.command()
def models() -> None:
    """List the model presets with their parameter counts and hypothesis settings.

    Example: stereorisk models
    """
    table = Table(title="Stereo Risk presets")
    for col in ("preset", "parameters", "max disp (px)", "coarse hyp.", "refined hyp.", "hourglasses"):
        table.add_column(col, justify="right" if col != "preset" else "left")
    for name, cfg in stereorisk.PRESETS.items():
        n = sum(p.numel() for p in stereorisk.model_from_config(cfg).parameters())
        table.add_row(
            name, f"{n:,}", f"{cfg.max_disp:g}", str(cfg.coarse_hypotheses), str(cfg.fine_hypotheses),
            f"{cfg.coarse_hourglasses}+{cfg.fine_hourglasses}",
        )
    console.print(table)


def _parse_value(field_name: str, raw: str, current: Any) -> Any:
    """Parse a ``--set`` value with the type of the recipe field it replaces."""
    if raw.lower() in ("none", "null") and field_name in ("data", "init"):
        return None
    if isinstance(current, bool):
        if raw.lower() not in ("true", "false", "1", "0", "yes", "no"):
            raise UserError(f"--set {field_name}: expected true or false, got {raw!r}")
        return raw.lower() in ("true", "1", "yes")
    if isinstance(current, tuple):
        return _parse_size(raw, f"--set {field_name}")
    try:
        return type(current)(raw) if current is not None else raw
    except ValueError:
        raise UserError(f"--set {field_name}: expected a {type(current).__name__}, got {raw!r}") from None


def _parse_size(raw: str, what: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in raw.lower().replace(",", "x").split("x"))
    except ValueError:
        raise UserError(f"{what}: expected HEIGHTxWIDTH such as 256x512, got {raw!r}") from None
    return h, w


@app.command()
def train(
    recipe: str = typer.Option("synthetic", "--recipe", "-r", help="Named recipe: sceneflow, kitti15, kitti12, synthetic, default-model."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Run folder for checkpoints and TensorBoard logs [default: runs/RECIPE]."),
    data: Optional[Path] = typer.Option(None, "--data", help="Dataset root for a benchmark recipe."),
    preset: Optional[str] = typer.Option(None, "--preset", help="Model preset: paper, small, tiny."),
    head: Optional[str] = typer.Option(None, "--head", help="Disparity head: risk or expectation."),
    steps: Optional[int] = typer.Option(None, "--steps", min=1, help="Total iterations of the schedule."),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", "-b", min=1, help="Batch size per process."),
    crop: Optional[str] = typer.Option(None, "--crop", help="Training crop HEIGHTxWIDTH (multiples of 32)."),
    lr: Optional[float] = typer.Option(None, "--lr", help="Peak learning rate of the OneCycle schedule."),
    init: Optional[Path] = typer.Option(None, "--init", help="Start from this checkpoint's weights (fine-tuning)."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of initialisation, data order and augmentation."),
    workers: Optional[int] = typer.Option(None, "--workers", min=0, help="Data-loading worker processes."),
    resume: Optional[Path] = typer.Option(None, "--resume", help="Continue the run of this checkpoint (its recipe is used)."),
    stop_after: Optional[int] = typer.Option(None, "--stop-after", min=1, help="Stop with a checkpoint at this step (resume later)."),
    set_: list[str] = typer.Option([], "--set", help="Override any recipe field: --set field=value (repeatable)."),
) -> None:
    """Train Stereo Risk. Multi-GPU / multi-node: launch the same command with torchrun.

    Examples:

      stereorisk train --recipe synthetic --preset small --steps 200 --out runs/demo

      stereorisk train --resume runs/demo/last.pt

      torchrun --nproc_per_node 4 -m stereorisk.cli.app train --recipe sceneflow --data datasets/SceneFlow

      stereorisk train --recipe kitti15 --data datasets/KITTI2015 --init runs/sceneflow/last.pt
    """
    from stereorisk.train import RECIPES, Recipe, get_recipe
    from stereorisk.train import train as run_training

    if resume is not None:
        if any(v is not None for v in (data, preset, head, steps, batch_size, crop, lr, init, seed, workers)) or set_:
            raise UserError("--resume continues a run with its own recipe; drop the other recipe options")
        out_dir = out or resume.parent
        rec = None
    else:
        if recipe not in RECIPES:
            raise UserError(f"unknown recipe {recipe!r}; choose one of {', '.join(RECIPES)}")
        overrides: dict[str, Any] = {}
        for name, value in (("data", data), ("preset", preset), ("head", head), ("steps", steps),
                            ("batch_size", batch_size), ("lr", lr), ("init", init), ("seed", seed),
                            ("workers", workers)):
            if value is not None:
                overrides[name] = str(value) if isinstance(value, Path) else value
        if crop is not None:
            overrides["crop"] = _parse_size(crop, "--crop")
        defaults = RECIPES[recipe]
        for item in set_:
            key, sep, raw = item.partition("=")
            if not sep or not hasattr(defaults, key):
                raise UserError(f"--set {item!r}: expected field=value with a recipe field ({', '.join(Recipe.__dataclass_fields__)})")
            overrides[key] = _parse_value(key, raw, getattr(defaults, key))
        try:
            rec = get_recipe(recipe, **overrides)
        except ValueError as exc:
            raise UserError(str(exc)) from None
        out_dir = out or Path("runs") / recipe
    try:
        last = run_training(rec, out_dir, resume=resume, stop_after=stop_after, console=console)
    except (ValueError, OSError) as exc:
        raise UserError(str(exc).splitlines()[0]) from None
    console.print(f"checkpoint: {last}\nnext: stereorisk train --resume {last}   (to continue)")


@app.command()
def synthetic(
    out: Path = typer.Option(..., "--out", "-o", help="Folder to write the pairs into (created)."),
    count: int = typer.Option(8, "--count", "-n", min=1, help="Number of pairs."),
    seed: int = typer.Option(0, "--seed", help="Scene seed: the same seed and index give the same scene."),
    size: str = typer.Option("256x512", "--size", help="Image size HEIGHTxWIDTH."),
    max_disp: float = typer.Option(192.0, "--max-disp", min=1.0, help="Exclusive upper bound of the disparities (px)."),
    force: bool = typer.Option(False, "--force", help="Overwrite existing files."),
) -> None:
    """Write procedurally generated stereo pairs with exact ground truth.

    Layout (names match across folders, so `stereorisk infer OUT/left OUT/right` pairs them):
    OUT/left/NAME.png, OUT/right/NAME.png, OUT/disp/NAME.png (KITTI 16-bit: value/256 px),
    OUT/disp/NAME.pfm (float px) and OUT/noc/NAME.png (255 = visible in the right view).

    Example: stereorisk synthetic --out samples/synthetic --count 4 --seed 0
    """
    import numpy as np

    from stereorisk.data import SyntheticStereo
    from stereorisk.io import write_image, write_kitti_disparity, write_pfm

    h, w = _parse_size(size, "--size")
    try:
        ds = SyntheticStereo(count, seed=seed, height=h, width=w, max_disp=max_disp)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    names = [f"{seed:04d}_{i:06d}" for i in range(count)]
    parts = ("left/{}.png", "right/{}.png", "disp/{}.png", "disp/{}.pfm", "noc/{}.png")
    existing = [out / p.format(n) for n in names for p in parts if (out / p.format(n)).exists()]
    if existing and not force:
        raise UserError(f"{existing[0]} exists; pass --force to overwrite")
    for sub in ("left", "right", "disp", "noc"):
        _out_dir(out / sub)
    for i, name in enumerate(names):
        s = ds[i]
        targets = [out / p.format(name) for p in parts]
        write_image(targets[0], s["left"])
        write_image(targets[1], s["right"])
        write_kitti_disparity(targets[2], s["disp"])
        write_pfm(targets[3], s["disp"])
        write_image(targets[4], (s["noc"] * 255).astype(np.uint8))
    console.print(f"wrote {count} pairs to {out}")


def _predictor(model: Optional[Path], device: str, threads: Optional[int], **head_options: Any):
    """Load ``model`` (the shipped default when None) as a Predictor; user-facing errors as UserError."""
    from stereorisk.predict import Predictor, default_model
    from stereorisk.runtime import DeviceError

    try:
        return Predictor.from_path(model if model is not None else default_model(), device=device,
                                   threads=threads, **head_options)
    except (ValueError, DeviceError) as exc:
        raise UserError(str(exc).splitlines()[0]) from None


def _parse_formats(raw: list[str]) -> list[str]:
    from stereorisk.infer import FORMATS

    formats = [f.strip() for item in raw for f in item.split(",") if f.strip()]
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise typer.BadParameter(f"choose from {', '.join(FORMATS)} (comma-separated or repeated), got {', '.join(bad) or 'nothing'}",
                                 param_hint="--format")
    return list(dict.fromkeys(formats))


def _out_dir(path: Path) -> Path:
    if path.exists() and not path.is_dir():
        raise UserError(f"--out {path}: exists and is not a folder; choose a folder path")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {path}: cannot create the folder ({exc.strerror}); choose a writable location") from None
    if not os.access(path, os.W_OK):
        raise UserError(f"--out {path}: the folder is not writable; choose another --out")
    return path


@app.command()
def infer(
    left: str = typer.Argument(..., help="Left image, a folder of left images, or a quoted glob such as 'seq/left/*.png'."),
    right: str = typer.Argument(..., help="Right image / folder / glob (paired with the left by file name)."),
    model: Optional[Path] = typer.Option(None, "--model", "-m", help="Model (.onnx/.ts/.pt2/.pt), or sgbm for OpenCV StereoSGBM [default: the shipped model]."),
    out: Path = typer.Option(Path("disparity"), "--out", "-o", help="Output folder."),
    format_: list[str] = typer.Option(["png16", "color"], "--format", "-f", help="png16, pfm, npy, color, risk (comma-separated or repeated)."),
    device: str = typer.Option("auto", "--device", help="auto (CUDA when available), cpu or cuda."),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, help="Intra-op CPU threads [default: the runtime's]."),
    color_max: Optional[float] = typer.Option(None, "--color-max", min=1.0, help="Disparity (px) drawn white in color maps [default: each frame's max]."),
    force: bool = typer.Option(False, "--force", help="Overwrite existing output files."),
) -> None:
    """Predict disparity maps for one stereo pair or many (folders or globs matched by file name).

    Outputs per pair (names from the left image): NAME_disp.png (KITTI 16-bit, disparity * 256),
    NAME_disp.pfm, NAME_disp.npy (float32 px), NAME_color.png (KITTI devkit colours), NAME_risk.pfm
    (risk: each pixel's minimum L1 risk in px, the expected absolute error under the network's own
    distribution; needs a .pt checkpoint or a model exported with --risk).

    Examples:

      stereorisk infer samples/pair0/left.png samples/pair0/right.png

      stereorisk infer seq/left seq/right --model model.onnx --format png16,pfm --out seq/disp
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from stereorisk.infer import PairError, find_pairs, iter_existing, output_paths, run_pairs, write_outputs
    from stereorisk.io import ImageReadError

    formats = _parse_formats(format_)
    try:
        pairs = find_pairs(left, right)
    except PairError as exc:
        raise UserError(str(exc)) from None
    out_dir = _out_dir(out)
    targets = {p: output_paths(p, out_dir, formats) for p in pairs}
    if not force:
        existing = list(iter_existing(targets.values()))
        if existing:
            raise UserError(f"{len(existing)} output file(s) exist already (e.g. {existing[0]}); "
                            "pass --force to overwrite or choose another --out")
    predictor = _predictor(model, device, threads, risk="risk" in formats)
    provider = predictor.info.get("provider", "?")
    if device == "auto":
        err_console.print(f"running on {provider}")
    columns = (TextColumn("infer"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    try:
        with Progress(*columns, console=err_console, transient=True, disable=len(pairs) < 2) as bar:
            task = bar.add_task("infer", total=len(pairs))
            stats = run_pairs(predictor.predict, pairs,
                              lambda pair, out: write_outputs(out[0], targets[pair], color_max, risk=out[1]),
                              progress=lambda n: bar.update(task, completed=n))
    except (ImageReadError, ValueError) as exc:
        raise UserError(str(exc).splitlines()[0]) from None
    except OSError as exc:
        raise UserError(f"cannot write to {out_dir}: {exc.strerror or exc}; free space or choose another --out") from None
    if len(pairs) == 1:
        for path in targets[pairs[0]].values():
            console.print(f"wrote {path}")
    else:
        console.print(f"wrote {len(pairs) * len(formats)} files to {out_dir}")
    console.print(f"{stats.frames} frame(s), {stats.ms_per_frame:.0f} ms/frame, {provider}")


@app.command()
def submit(
    benchmark: str = typer.Argument(..., help="kitti15 or kitti12."),
    root: Path = typer.Argument(..., help="The benchmark root (holding testing/) or its testing/ folder."),
    model: Optional[Path] = typer.Option(None, "--model", "-m", help="Model (.onnx/.ts/.pt2/.pt), or sgbm for OpenCV StereoSGBM [default: the shipped model]."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Zip to write [default: BENCHMARK_submission.zip]."),
    device: str = typer.Option("auto", "--device", help="auto (CUDA when available), cpu or cuda."),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, help="Intra-op CPU threads [default: the runtime's]."),
    limit: Optional[int] = typer.Option(None, "--limit", min=1, help="Dry run on the first N pairs (not uploadable)."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing zip."),
) -> None:
    """Write a ready-to-upload KITTI 2015 / 2012 stereo submission zip.

    Examples:

      stereorisk submit kitti15 datasets/KITTI2015 --model model.onnx --out kitti15.zip

      stereorisk submit kitti12 datasets/KITTI2012/testing --limit 5
    """
    import time

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from stereorisk.infer import run_pairs
    from stereorisk.io import ImageReadError, atomic_path
    from stereorisk.submit import BENCHMARKS, SubmissionError, SubmissionZip, list_test_pairs

    if benchmark not in BENCHMARKS:
        raise typer.BadParameter(f"choose kitti15 or kitti12, got {benchmark!r}", param_hint="BENCHMARK")
    bench = BENCHMARKS[benchmark]
    zip_path = out if out is not None else Path(f"{benchmark}_submission.zip")
    if zip_path.suffix.lower() != ".zip":
        raise UserError(f"--out {zip_path}: the submission must be a .zip file")
    if zip_path.exists() and not force:
        raise UserError(f"{zip_path} exists already; pass --force to overwrite or choose another --out")
    if not zip_path.parent.is_dir():
        raise UserError(f"--out {zip_path}: the folder {zip_path.parent} does not exist; create it or choose another --out")
    try:
        pairs = list_test_pairs(bench, root, limit)
    except SubmissionError as exc:
        raise UserError(str(exc)) from None
    predictor = _predictor(model, device, threads)
    provider = predictor.info.get("provider", "?")
    t0 = time.perf_counter()
    columns = (TextColumn(f"{bench.name}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    try:
        # Written under a temporary name, renamed only once every frame is in: an interrupted run
        # never leaves a zip that looks finished.
        with atomic_path(zip_path) as tmp, Progress(*columns, console=err_console, transient=True) as bar:
            task = bar.add_task("submit", total=len(pairs))
            archive = SubmissionZip(bench, tmp)
            try:
                stats = run_pairs(predictor, pairs, archive.add, progress=lambda n: bar.update(task, completed=n))
            finally:
                archive.close()
    except (ImageReadError, ValueError) as exc:
        raise UserError(str(exc).splitlines()[0]) from None
    except OSError as exc:
        raise UserError(f"cannot write {zip_path}: {exc.strerror or exc}; free space or choose another --out") from None
    seconds = time.perf_counter() - t0
    table = Table(title=f"{bench.name} submission", show_header=False)
    table.add_row("pairs", f"{len(pairs)}" + (f" (dry run: --limit {limit}, not uploadable)" if limit and limit < bench.count else ""))
    table.add_row("seconds", f"{seconds:.1f} ({stats.ms_per_frame:.0f} ms/frame in the model)")
    table.add_row("provider", provider)
    table.add_row("model", str(predictor.info.get("model")))
    table.add_row("zip", str(zip_path))
    table.add_row("upload", bench.upload)
    console.print(table)


@app.command()
def benchmark(
    presets: str = typer.Option("small,paper", "--presets", help="Comma-separated presets to measure."),
    sizes: str = typer.Option("kitti,sceneflow", "--sizes", help="kitti (384x1248) and/or sceneflow (544x960)."),
    repeats: int = typer.Option(3, "--repeats", min=1, help="Timed runs per variant (the paper preset uses a third, at least 1)."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", "-c", help="Weights to measure [default: random weights of each preset]."),
    device: str = typer.Option("auto", "--device", help="auto also measures onnxruntime's CUDA provider when present; cpu skips it."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write every number to this JSON file."),
    markdown_out: Optional[Path] = typer.Option(None, "--markdown", help="Write Markdown tables for the docs to this file."),
) -> None:
    """Latency (median over repeats), peak memory and achieved GFLOP/s of PyTorch eager, TorchScript and
    onnxruntime (CPU; CUDA fp32/fp16 when available) on the same weights and inputs, plus the disparity
    head alone (expectation vs 11-step bisection vs exact solver) on the coarse stage's shape.

    Example: stereorisk benchmark --presets small --sizes kitti --repeats 5 --markdown bench.md
    """
    import json

    from stereorisk import PRESETS
    from stereorisk.export.benchmark import SIZES, markdown, run
    from stereorisk.io import atomic_path

    names = [p.strip() for p in presets.split(",") if p.strip()]
    bad = [p for p in names if p not in PRESETS] + [z for z in sizes.split(",") if z not in SIZES]
    if bad or not names:
        raise typer.BadParameter(f"unknown preset/size {', '.join(bad) or '(none)'}; presets: {', '.join(PRESETS)}, "
                                 f"sizes: {', '.join(SIZES)}")
    if checkpoint is not None and len(names) > 1:
        raise UserError("--checkpoint fixes the weights (and so the preset): pass one preset with it")
    reps = {p: (max(1, repeats // 3) if p == "paper" else repeats) for p in names}
    report = run(names, sizes.split(","), reps, checkpoint=str(checkpoint) if checkpoint else None, device=device,
                 progress=lambda msg: err_console.print(msg))
    md = markdown(report)
    machine_line, e2e, heads = md.split("\n\n")
    table = Table(title="stereorisk benchmark (medians; ratios are to eager on the same preset and size)")
    for col in ("preset", "size", "variant", "ms", "vs eager", "peak RSS MB", "GFLOP/s", "% matmul"):
        table.add_column(col, justify="left" if col in ("preset", "size", "variant") else "right")
    for line in e2e.splitlines()[2:]:
        table.add_row(*[c.strip() for c in line.strip("|").split("|")])
    console.print(machine_line)
    console.print(table)
    console.print(heads)
    if json_out is not None:
        with atomic_path(json_out) as tmp:
            tmp.write_text(json.dumps(report.to_dict(), indent=2))
        console.print(f"wrote {json_out}")
    if markdown_out is not None:
        with atomic_path(markdown_out) as tmp:
            tmp.write_text(md + "\n")
        console.print(f"wrote {markdown_out}")


@app.command("eval")
def eval_(
    dataset: str = typer.Argument(..., help="sceneflow | kitti15 | kitti12 | middlebury | eth3d | synthetic"),
    root: Optional[Path] = typer.Argument(None, help="Dataset root (not used by synthetic)."),
    model: Optional[Path] = typer.Option(None, "--model", "-m", help="Model (.pt/.onnx/.ts/.pt2), or sgbm for OpenCV StereoSGBM [default: the shipped model]."),
    predictions: Optional[Path] = typer.Option(None, "--predictions", help="Score precomputed maps (NAME.png/.pfm/.npy) instead of a model."),
    split: Optional[str] = typer.Option(None, "--split", help="Dataset split [default: the one with ground truth]."),
    max_disp: Optional[float] = typer.Option(None, "--max-disp", min=1.0, help="SceneFlow GT cut-off / synthetic range (px) [192]."),
    limit: Optional[int] = typer.Option(None, "--limit", min=1, help="Evaluate only the first N pairs (synthetic: N scenes, default 50)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Also write every number and the settings to this JSON file."),
    head: Optional[str] = typer.Option(None, "--head", help="Test-time head: risk or expectation (same weights)."),
    iters: Optional[int] = typer.Option(None, "--iters", min=1, help="Fixed bisection steps [default: the model's]."),
    solver: Optional[str] = typer.Option(None, "--solver", help="L1-risk solver for .pt models: bisect or exact [default: the model's]."),
    resolution: str = typer.Option("Q", "--resolution", help="Middlebury resolution: F, H or Q."),
    seed: int = typer.Option(2026, "--seed", help="Synthetic: scene seed (held out from training seeds)."),
    size: str = typer.Option("256x512", "--size", help="Synthetic: image size HEIGHTxWIDTH."),
    device: str = typer.Option("cpu", "--device", help="auto, cpu or cuda."),
    threads: Optional[int] = typer.Option(None, "--threads", min=1, help="Intra-op CPU threads [default: the runtime's]."),
) -> None:
    """Score a model on a benchmark, computed the way the benchmark computes it.

    Examples:

      stereorisk eval kitti15 datasets/KITTI2015 --model runs/kitti15/last.pt --json kitti15.json

      stereorisk eval synthetic --model runs/demo/last.pt --head expectation

      stereorisk eval kitti15 datasets/KITTI2015 --predictions other_method/disp_0
    """
    import json

    from rich.progress import Progress

    from stereorisk.data import DatasetLayoutError
    from stereorisk.evaluate import EVAL_DATASETS, evaluate, open_dataset

    if dataset not in EVAL_DATASETS:
        raise UserError(f"unknown dataset {dataset!r}; choose one of {', '.join(EVAL_DATASETS)}")
    if model is not None and predictions is not None:
        raise UserError("pass one of --model (run a model) or --predictions DIR (score saved maps), not both")
    if head is not None and head not in ("risk", "expectation"):
        raise UserError(f"--head must be risk or expectation, got {head!r}")
    cut = max_disp if max_disp is not None else 192.0
    try:
        ds = open_dataset(dataset, root, split=split, max_disp=cut, resolution=resolution, limit=limit, seed=seed,
                          size=_parse_size(size, "--size"))
        if solver is not None and solver not in ("bisect", "exact"):
            raise UserError(f"--solver must be bisect or exact, got {solver!r}")
        predictor = _predictor(model, device, threads, head=head, iters=iters, solver=solver) if predictions is None else None
        if predictions is not None and not predictions.is_dir():
            raise UserError(f"--predictions {predictions}: not a folder")
        with Progress(console=err_console, transient=True) as bar:
            task = bar.add_task(f"eval {dataset}", total=min(len(ds), limit) if limit else len(ds))
            result = evaluate(dataset, ds, predictor=predictor, predictions=predictions, limit=limit, max_disp=cut,
                              progress=lambda i, n: bar.update(task, completed=i))
    except (ValueError, FileNotFoundError, DatasetLayoutError) as exc:
        raise UserError(str(exc).splitlines()[0]) from None
    settings = {"dataset": dataset, "root": str(root) if root else None, "split": split, "max_disp": cut,
                "model": str(model) if model else None, "predictions": str(predictions) if predictions else None}
    if predictor is not None:
        settings.update({k: predictor.info.get(k) for k in ("preset", "head", "iters", "solver", "recipe", "step")})
    if dataset == "synthetic":
        settings.update({"seed": seed, "size": size})
    table = Table(title=f"{dataset} ({result['pairs']} pairs)")
    regions = list(result["metrics"])
    names = list(result["metrics"][regions[0]])
    table.add_column("")
    for n in names:
        table.add_column(n, justify="right")
    for r in regions:
        table.add_row(r.capitalize() if r != "noc" else "Noc", *(f"{result['metrics'][r].get(n, float('nan')):.3f}" for n in names))
    console.print(table)
    extra = []
    if "density" in result:
        extra.append(f"density {result['density']:.2f} %")
    if result.get("seconds_per_pair"):
        extra.append(f"{result['seconds_per_pair']:.3f} s/pair")
    if extra:
        console.print(", ".join(extra))
    if json_out is not None:
        from stereorisk.io import atomic_path

        with atomic_path(json_out) as tmp:
            tmp.write_text(json.dumps({**result, "settings": settings}, indent=2, default=float))
        console.print(f"wrote {json_out}")


@app.command("export")
def export_(
    checkpoint: Path = typer.Option(..., "--checkpoint", "-c", help="A .pt checkpoint written by stereorisk train."),
    onnx_: bool = typer.Option(False, "--onnx", help="Write an ONNX model (onnxruntime, TensorRT)."),
    torchscript: bool = typer.Option(False, "--torchscript", help="Write a TorchScript model (.ts, libtorch)."),
    pt2: bool = typer.Option(False, "--pt2", help="Write a torch.export program (.pt2)."),
    weights: bool = typer.Option(False, "--weights", help="Also write NAME.pt: the checkpoint without optimizer state (for shipping)."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Output path: NAME (writes NAME.onnx, NAME.ts, ...) or a file such as m.onnx, taken as given [default: next to the checkpoint]."),
    iters: int = typer.Option(11, "--iters", min=1, max=64, help="Unrolled bisection steps (11 resolve 192 px to 0.05 px)."),
    height: int = typer.Option(384, "--height", min=32, help="Export (and check) height, a multiple of 32."),
    width: int = typer.Option(1248, "--width", min=32, help="Export (and check) width, a multiple of 32."),
    dynamic: bool = typer.Option(False, "--dynamic", help="Symbolic batch, height and width (multiples of 32)."),
    opset: int = typer.Option(17, "--opset", min=16, help="ONNX opset (GridSample needs >= 16)."),
    exporter: str = typer.Option("legacy", "--exporter", help="ONNX exporter: legacy (TorchScript-based) or dynamo."),
    input_dtype: str = typer.Option("float32", "--input-dtype", help="Input tensor type: float32 or uint8 (both 0-255)."),
    head: Optional[str] = typer.Option(None, "--head", help="Override the checkpoint's head: risk or expectation."),
    solver: str = typer.Option("bisect", "--solver", help="L1-risk solver: bisect (--iters unrolled steps, the paper's) or exact (closed form)."),
    fp16: bool = typer.Option(False, "--fp16", help="ONNX in fp16 for the CUDA provider (sampling, softmax and risk head stay fp32); writes NAME-fp16.onnx."),
    risk: bool = typer.Option(False, "--risk", help="Second output 'risk' [B,H,W]: the refined stage's minimum L1 risk per pixel (px; a confidence map)."),
    strict: bool = typer.Option(False, "--strict", help="Exit 1 when verification fails (the file is kept either way)."),
) -> None:
    """Export a checkpoint with the bisection unrolled into static ops, then verify it against PyTorch.

    Examples:

      stereorisk export --onnx --checkpoint runs/demo/last.pt --out models/demo

      stereorisk export --onnx --torchscript --dynamic --checkpoint runs/demo/last.pt

      stereorisk export --onnx --fp16 --dynamic --checkpoint runs/demo/last.pt

      stereorisk export --onnx --dynamic --risk --checkpoint runs/demo/last.pt   (adds the risk output)
    """
    from stereorisk.checkpoint import CheckpointError
    from stereorisk.export import GATE_FP16_BAD1, GATE_P999, ExportError, ExportOptions, export_checkpoint

    _require_torch("export")
    formats = tuple(f for f, on in (("onnx", onnx_), ("ts", torchscript), ("pt2", pt2)) if on)
    try:
        options = ExportOptions(formats=formats, out=out, weights=weights, iters=iters, height=height, width=width,
                                dynamic=dynamic, opset=opset, exporter=exporter, input_dtype=input_dtype, head=head,
                                solver=solver, fp16=fp16, risk=risk)
        result = export_checkpoint(checkpoint, options, progress=lambda msg: err_console.print(msg))
    except ExportError as exc:
        raise UserError(f"export failed: {exc}") from None
    except (CheckpointError, ValueError) as exc:
        raise UserError(str(exc).splitlines()[0]) from None
    except OSError as exc:
        raise UserError(f"cannot write the export ({exc.strerror or exc}): choose a writable --out") from None
    if result.weights is not None:
        console.print(f"wrote {result.weights} ({result.weights.stat().st_size / 1e6:.2f} MB, weights only)")
    for note in result.notes:
        err_console.print(f"note: {note}")
    if not result.files:
        return
    gate = (f"fp16 vs fp32 eager, gate: bad-1px <= {GATE_FP16_BAD1} %" if fp16 else
            f"gate: bad-1px = 0 %, p99.9 <= {GATE_P999} px")
    table = Table(title=f"verification against PyTorch eager ({gate})")
    for col in ("file", "BxHxW", *(("output",) if risk else ()), "export s", "size MB", "max |diff|", "mean |diff|", "p99.9", "bad-1px %", "ok"):
        table.add_column(col, justify="left" if col == "file" else "right")
    for path in result.files:
        for c in result.checks[path]:
            if c.error and c.output == "disparity":  # one line per size, not per output
                err_console.print(f"[red]{path.name} failed at {c.batch}x{c.height}x{c.width}:[/] {c.error}")
            table.add_row(path.name, f"{c.batch}x{c.height}x{c.width}", *((c.output,) if risk else ()),
                          f"{result.seconds[path]:.1f}", f"{path.stat().st_size / 1e6:.2f}",
                          f"{c.max_diff:.4f}", f"{c.mean_diff:.5f}", f"{c.p999:.4f}", f"{c.bad1:.3f}",
                          "[green]yes[/]" if c.passed else "[red]NO[/]")
    console.print(table)
    if not result.passed:
        err_console.print("[yellow]warning:[/] verification failed; the files are kept" + (" (--strict: exit 1)" if strict else ""))
        if strict:
            raise typer.Exit(1)
    console.print("next:")
    size_opt = "" if dynamic else f" --size {height}x{width}"  # a static export runs at its own size only
    for p in result.files:
        console.print(f"  stereorisk eval synthetic --model {p}{size_opt}")


def main() -> None:
    """Console-script entry point.

    Exit codes: 0 success; 1 a problem with the input, the files or the device, printed as one line
    (``STEREORISK_DEBUG=1`` shows the traceback); 2 a command line that does not parse (unknown
    option or choice, wrong type, out-of-range number; click prints the usage); 130 interrupted
    (Ctrl-C), after cleaning up: no half-written file is left, training writes a resumable checkpoint.
    """
    debug = os.environ.get("STEREORISK_DEBUG", "") not in ("", "0")
    try:
        code = app(standalone_mode=False)  # typer returns 130 itself after a KeyboardInterrupt
    except UserError as exc:
        if debug:
            raise
        err_console.print(f"[bold red]error:[/] {exc}  (set STEREORISK_DEBUG=1 for a traceback)")
        sys.exit(1)
    except typer.TyperException as exc:  # usage errors: click's message and usage line, exit 2
        show = getattr(exc, "show", None)
        if show is not None:
            show()
        else:
            err_console.print(f"error: {exc}")
        sys.exit(getattr(exc, "exit_code", 2))
    except KeyboardInterrupt:
        code = 130
    except OSError as exc:  # an unexpected file-system failure (disk full, permissions): one line too
        if debug:
            raise
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        err_console.print(f"[bold red]error:[/] {exc.strerror or exc}{where}; check free space and permissions "
                          "(set STEREORISK_DEBUG=1 for a traceback)")
        sys.exit(1)
    if code == 130:
        err_console.print("interrupted; nothing half-written was left behind")
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
