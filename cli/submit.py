"""``stereorisk submit`` (a ready-to-upload KITTI 2015 / 2012 zip) and ``stereorisk validate``
(checking a zip made by any tool)."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any, Optional

import numpy as np
import typer
from rich.table import Table


from .common import FLAG, number_in, UserError, choice, command, console, err_console, load_predictor, styled
from .common import ModelOption, model_options


@command()
@model_options
def submit(
    benchmark: str = typer.Argument(..., help="kitti15, kitti12, middlebury (MiddEval3, v3) or eth3d (two-view, low-res)."),
    root: Path = typer.Argument(..., help="The benchmark root: KITTI's (holding testing/) or its testing/ folder; MiddEval3's (training<R>/, test<R>/); ETH3D's (two_view_training/, two_view_test/)."),
    model: ModelOption = None,
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Zip to write (default: BENCHMARK_submission.zip; with --limit N: BENCHMARK_dryrun_N.zip)."),
    limit: Optional[int] = typer.Option(None, "--limit", min=1, help="Dry run on the first N pairs (not uploadable)."),
    force: bool = typer.Option(False, "--force", metavar=FLAG, help="Overwrite an existing zip."),
    resolution: str = typer.Option("Q", "--resolution", callback=choice("F", "H", "Q"), help="middlebury: the resolution to run and upload (F, H or Q)."),
    alg: str = typer.Option("StereoRisk", "--alg", help="middlebury: the algorithm's name in the file names (disp0ALG.pfm, timeALG.txt): letters and digits, at most 20."),
    max_risk: Optional[float] = typer.Option(None, "--max-risk", callback=number_in(0.0, 1e6), help="middlebury: also the sparse maps (disp0ALG_s.pfm), +inf where the risk map exceeds this (px); eth3d: +inf there in its one map (lower coverage)."),
    options: Any = None,  # the shared model options (model_options)
) -> None:
    """Write a ready-to-upload KITTI 2015 / 2012, Middlebury v3 or ETH3D two-view submission zip.

    Examples:

      stereorisk submit kitti15 datasets/KITTI2015 --model model.onnx --out kitti15.zip

      stereorisk submit kitti12 datasets/KITTI2012/testing --limit 5

      stereorisk submit kitti15 datasets/KITTI2015 --model acvnet:kitti15.ckpt --head risk

      stereorisk submit middlebury datasets/MiddEval3 --resolution Q --alg StereoRisk

      stereorisk submit eth3d datasets/ETH3D
    """
    import time


    from stereorisk.infer.loop import run_pairs
    from stereorisk.evaluation.kitti import BENCHMARKS, SubmissionError, SubmissionZip, list_test_pairs

    if benchmark in ("middlebury", "eth3d"):
        return _submit_leaderboard(benchmark, root, out, limit, force, resolution, alg, max_risk, model, options)
    if benchmark not in BENCHMARKS:
        raise typer.BadParameter(f"choose kitti15, kitti12, middlebury or eth3d, got {benchmark!r}", param_hint="BENCHMARK")
    if max_risk is not None:
        raise UserError("--max-risk makes Middlebury's sparse maps (or ETH3D's invalid pixels); KITTI's maps are dense")
    bench = BENCHMARKS[benchmark]
    # A dry run never takes the real submission's name: it could be mistaken for (and upload as) one.
    default = f"{benchmark}_dryrun_{limit}.zip" if limit and limit < bench.count else f"{benchmark}_submission.zip"
    zip_path = _zip_target(out, default, force)
    try:
        pairs = list_test_pairs(bench, root, limit)
    except SubmissionError as exc:
        raise UserError(str(exc)) from None
    predictor = load_predictor(model, options)
    provider = predictor.info.provider
    t0 = time.perf_counter()
    with _writing(zip_path, force, bench.name, len(pairs), lambda tmp: SubmissionZip(bench, tmp)) as (archive, advance):
        stats = run_pairs(predictor, pairs, archive.add, progress=advance, check=predictor.check_size)
    seconds = time.perf_counter() - t0
    table = Table(title=f"{bench.name} submission", show_header=False)
    table.add_row("pairs", f"{len(pairs)}" + (f" (dry run: --limit {limit}, not uploadable)" if limit and limit < bench.count else ""))
    table.add_row("seconds", f"{seconds:.1f} ({stats.ms_per_frame:.0f} ms/frame in the model)")
    table.add_row("provider", provider)
    table.add_row("model", predictor.info.model)
    if predictor.info.head:  # which network and head made the maps (SGBM has none)
        table.add_row("network", f"{predictor.info.arch or 'stereorisk'}, {predictor.info.head} head")
    table.add_row("zip", str(zip_path))
    table.add_row("upload", bench.upload)
    console.print(table)


@contextlib.contextmanager
def _writing(zip_path: Path, force: bool, label: str, total: int, make):
    """Yield ``(archive, advance)``: ``make(tmp)``'s archive, written under a temporary name and renamed
    only once every map is in (an interrupted run never leaves a zip that looks finished), and a
    progress callback; a bad pair or a full disk is one line."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from stereorisk.io import atomic_path

    columns = (TextColumn(label), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    try:
        with atomic_path(zip_path, exclusive=not force) as tmp, Progress(*columns, console=err_console, transient=True) as bar:
            task = bar.add_task("submit", total=total)
            archive = make(tmp)
            try:
                yield archive, lambda n: bar.update(task, completed=n)
            finally:
                archive.close()
    except OSError as exc:
        raise UserError(f"cannot write {zip_path}: {exc.strerror or exc}; free space or choose another --out") from None


def _zip_target(out: Optional[Path], default: str, force: bool) -> Path:
    """The zip a submission writes: a .zip in an existing folder, not there already unless ``force``."""
    zip_path = out if out is not None else Path(default)
    if zip_path.suffix.lower() != ".zip":
        raise UserError(f"--out {zip_path}: the submission must be a .zip file")
    if zip_path.exists() and not force:
        raise UserError(f"{zip_path} exists already; pass --force to overwrite or choose another --out")
    if not zip_path.parent.is_dir():
        raise UserError(f"--out {zip_path}: the folder {zip_path.parent} does not exist; create it or choose another --out")
    return zip_path


def _submit_leaderboard(benchmark: str, root: Path, out: Optional[Path], limit: Optional[int], force: bool, resolution: str,
                        alg: str, max_risk: Optional[float], model: Optional[Path], options) -> None:
    """``submit middlebury`` / ``submit eth3d``: every training and test scene, one timing per scene."""
    import time


    from stereorisk.evaluation import middlebury_eth3d as lb
    from stereorisk.io import declared_pair_size, read_image

    if benchmark == "middlebury" and not lb.ALG_NAME.fullmatch(alg):
        raise UserError(f"--alg {alg!r}: the name must be 1-20 letters and digits, starting with a letter (e.g. StereoRisk)")
    what = "Middlebury v3" if benchmark == "middlebury" else "ETH3D two-view"
    tag = f"middlebury{resolution}" if benchmark == "middlebury" else "eth3d"
    zip_path = _zip_target(out, f"{tag}_dryrun_{limit}.zip" if limit else f"{tag}_submission.zip", force)
    try:
        scenes = lb.middlebury_scenes(root, resolution) if benchmark == "middlebury" else lb.eth3d_scenes(root)
        if limit is None:
            lists = (lb.MIDDLEBURY_TRAINING, lb.MIDDLEBURY_TEST) if benchmark == "middlebury" else (lb.ETH3D_TRAINING, lb.ETH3D_TEST)
            lb.check_official(scenes, *lists, what)
        scenes = scenes[: limit or None]
    except lb.SubmissionError as exc:
        raise UserError(str(exc)) from None
    predictor = load_predictor(model, options.with_(risk=max_risk is not None))
    if max_risk is not None and not predictor.risk:
        raise UserError(f"--max-risk: {predictor.info.model} has no risk map; use a .pt checkpoint or a model exported with --risk")
    check = predictor.check_size
    total = 0.0
    with _writing(zip_path, force, what, len(scenes), lambda tmp: lb.LeaderboardZip(benchmark, tmp, resolution, alg)) as (archive, advance):
        for i, scene in enumerate(scenes):
            if check is not None:
                check(*declared_pair_size(scene.left, scene.right))
            left, right = read_image(scene.left), read_image(scene.right)
            t = time.perf_counter()  # the model only: decoding and writing are not the method's time
            if max_risk is not None:
                disp, risk = predictor.predict(left, right)
            else:
                disp, risk = predictor(left, right), None
            seconds = time.perf_counter() - t
            total += seconds
            sparse = None if risk is None else np.where(risk <= max_risk, disp, np.inf).astype(np.float32)
            archive.add(scene, disp, seconds, sparse)
            advance(i + 1)
    table = Table(title=f"{what} submission", show_header=False)
    table.add_row("scenes", f"{sum(s.split == 'training' for s in scenes)} training, {sum(s.split == 'test' for s in scenes)} test"
                  + (f" (dry run: --limit {limit}, not uploadable)" if limit else ""))
    if benchmark == "middlebury":
        table.add_row("resolution, name", f"{resolution}, {alg}" + (f" (dense and sparse: --max-risk {max_risk:g})" if max_risk is not None else ""))
    table.add_row("model time", f"{total:.1f} s ({total / max(len(scenes), 1):.2f} s/scene, in the timing files)")
    table.add_row("provider", str(predictor.info.provider))
    table.add_row("model", predictor.info.model)
    table.add_row("zip", str(zip_path))
    table.add_row("check", f"stereorisk validate {benchmark} {zip_path} --data {root}")
    console.print(table)


@command()
def validate(
    benchmark: str = typer.Argument(..., help="kitti15, kitti12, middlebury or eth3d."),
    zip_path: Path = typer.Argument(..., help="The submission zip (made by stereorisk submit or any other tool)."),
    data: Optional[Path] = typer.Option(None, "--data", help="The benchmark root, to check each map's size against its image (Middlebury / ETH3D: also the scenes of that tree instead of the official list, and each training map's orientation against its ground truth)."),
) -> None:
    """Check a KITTI, Middlebury v3 or ETH3D two-view submission zip as the server reads it and print
    what it would reject.

    Middlebury / ETH3D: every scene once (official list, or --data's), one resolution and name,
    float32 grayscale PFMs, finite or +inf values only (a Middlebury dense map: finite), sizes and
    orientation with --data, well-formed timing files, nothing else.

    Checks: one map per test frame under the benchmark's names (KITTI 2015: disp_0/NNNNNN_10.png,
    200; KITTI 2012: NNNNNN_10.png at the zip's root, 195), no other files, 16-bit single-channel PNGs,
    and with --data each map's size against its test image. Exit code 1 when the server would reject the zip.

    Examples:

      stereorisk validate kitti15 kitti15_submission.zip --data datasets/KITTI2015
    """
    from stereorisk.evaluation import middlebury_eth3d as leaderboard
    from stereorisk.evaluation.kitti import BENCHMARKS, SubmissionError, validate_zip

    if benchmark in ("middlebury", "eth3d"):
        name = "Middlebury v3" if benchmark == "middlebury" else "ETH3D two-view"
        upload = ("https://vision.middlebury.edu/stereo/submit3/" if benchmark == "middlebury"
                  else "https://www.eth3d.net/ (two-view low-res, after login)")
        check = lambda: leaderboard.validate_zip(benchmark, zip_path, data)  # noqa: E731
    elif benchmark in BENCHMARKS:
        bench = BENCHMARKS[benchmark]
        name, upload = bench.name, bench.upload
        check = lambda: validate_zip(bench, zip_path, data)  # noqa: E731
    else:
        raise typer.BadParameter(f"choose kitti15, kitti12, middlebury or eth3d, got {benchmark!r}", param_hint="BENCHMARK")
    try:
        findings = check()
    except SubmissionError as exc:
        raise UserError(str(exc)) from None
    table = Table(title=f"{zip_path} as a {name} submission")
    for col in ("check", "result", "detail"):
        table.add_column(col)
    for f in findings:
        result = styled("note", "yellow") if f.warning else (styled("ok", "green") if f.ok else styled("REJECTED", "red"))
        table.add_row(f.check, result, f.detail)
    console.print(table)
    rejected = [f for f in findings if not f.ok]
    if rejected:
        err_console.print(styled("the server would reject this zip:", "red"), "; ".join(f.check for f in rejected))
        raise typer.Exit(1)
    console.print(f"{zip_path}: the layout is what the {name} server reads; upload at {upload}")
