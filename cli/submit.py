"""``stereorisk submit`` (a ready-to-upload KITTI 2015 / 2012 zip) and ``stereorisk validate``
(checking a zip made by any tool)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from stereorisk.runtime import DEVICES

from .common import FLAG, TRUST_HELP, HEAD_HELP, HEADS, TOL_HELP, BETA_HELP, MODEL_HELP, KERNEL_HELP, KERNELS, SIGMA_HELP, SOLVER_HELP, DEVICE_HELP, PRECISION_HELP, number_in, threads_value, ITERS_HELP, UserError, choice, command, iters_value, console, err_console, load_predictor, styled


@command()
def submit(
    benchmark: str = typer.Argument(..., help="kitti15 or kitti12."),
    root: Path = typer.Argument(..., help="The benchmark root (holding testing/) or its testing/ folder."),
    model: Optional[Path] = typer.Option(None, "--model", "-m", help=MODEL_HELP),
    trust_model: bool = typer.Option(False, "--trust-model", metavar=FLAG, help=TRUST_HELP),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Zip to write (default: BENCHMARK_submission.zip; with --limit N: BENCHMARK_dryrun_N.zip)."),
    device: str = typer.Option("auto", "--device", callback=choice(*DEVICES), help=DEVICE_HELP),
    precision: str = typer.Option("fp32", "--precision", callback=choice("fp32", "bf16"), help=PRECISION_HELP),
    iters: Optional[str] = typer.Option(None, "--iters", callback=iters_value, help=ITERS_HELP),
    head: Optional[str] = typer.Option(None, "--head", callback=choice(*HEADS), help=HEAD_HELP),
    solver: Optional[str] = typer.Option(None, "--solver", callback=choice("bisect", "exact"), help=SOLVER_HELP),
    kernel: Optional[str] = typer.Option(None, "--kernel", callback=choice(*KERNELS), help=KERNEL_HELP),
    sigma: Optional[float] = typer.Option(None, "--sigma", callback=number_in(0.01, 100.0), help=SIGMA_HELP),
    tol: Optional[float] = typer.Option(None, "--tol", callback=number_in(1e-6, 1.0), help=TOL_HELP),
    beta: Optional[float] = typer.Option(None, "--beta", callback=number_in(0.01, 1024.0), help=BETA_HELP),
    threads: Optional[int] = typer.Option(None, "--threads", callback=threads_value, help="Intra-op CPU threads, at most the CPU count (default: the runtime's)."),
    limit: Optional[int] = typer.Option(None, "--limit", min=1, help="Dry run on the first N pairs (not uploadable)."),
    force: bool = typer.Option(False, "--force", metavar=FLAG, help="Overwrite an existing zip."),
) -> None:
    """Write a ready-to-upload KITTI 2015 / 2012 stereo submission zip.

    Examples:

      stereorisk submit kitti15 datasets/KITTI2015 --model model.onnx --out kitti15.zip

      stereorisk submit kitti12 datasets/KITTI2012/testing --limit 5

      stereorisk submit kitti15 datasets/KITTI2015 --model acvnet:kitti15.ckpt --head risk
    """
    import time

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from stereorisk.camera.infer import run_pairs
    from stereorisk.io import ImageReadError, atomic_path
    from stereorisk.evaluation.submit import BENCHMARKS, SubmissionError, SubmissionZip, list_test_pairs

    if benchmark not in BENCHMARKS:
        raise typer.BadParameter(f"choose kitti15 or kitti12, got {benchmark!r}", param_hint="BENCHMARK")
    bench = BENCHMARKS[benchmark]
    # A dry run never takes the real submission's name: it could be mistaken for (and upload as) one.
    default = f"{benchmark}_dryrun_{limit}.zip" if limit and limit < bench.count else f"{benchmark}_submission.zip"
    zip_path = out if out is not None else Path(default)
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
    predictor = load_predictor(model, device, threads, trust_model=trust_model, precision=precision, iters=iters, head=head, solver=solver,
                               kernel=kernel, sigma=sigma, tol=tol, beta=beta)
    provider = predictor.info.get("provider", "?")
    t0 = time.perf_counter()
    columns = (TextColumn(f"{bench.name}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    try:
        # Written under a temporary name, renamed only once every frame is in: an interrupted run
        # never leaves a zip that looks finished.
        with atomic_path(zip_path, exclusive=not force) as tmp, Progress(*columns, console=err_console, transient=True) as bar:
            task = bar.add_task("submit", total=len(pairs))
            archive = SubmissionZip(bench, tmp)
            try:
                stats = run_pairs(predictor, pairs, archive.add, progress=lambda n: bar.update(task, completed=n),
                                  check=getattr(predictor, "check_size", None))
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
    if predictor.info.get("head"):  # which network and head made the maps (SGBM has none)
        table.add_row("network", f"{predictor.info.get('arch') or 'stereorisk'}, {predictor.info['head']} head")
    table.add_row("zip", str(zip_path))
    table.add_row("upload", bench.upload)
    console.print(table)


@command()
def validate(
    benchmark: str = typer.Argument(..., help="kitti15 or kitti12."),
    zip_path: Path = typer.Argument(..., help="The submission zip (made by stereorisk submit or any other tool)."),
    data: Optional[Path] = typer.Option(None, "--data", help="The benchmark root (holding testing/), to check each map's size against its test image."),
) -> None:
    """Check a KITTI submission zip as the benchmark server reads it and print what it would reject.

    Checks: one map per test frame under the benchmark's names (KITTI 2015: disp_0/NNNNNN_10.png,
    200; KITTI 2012: NNNNNN_10.png at the zip's root, 195), no other files, 16-bit single-channel PNGs,
    and with --data each map's size against its test image. Exit code 1 when the server would reject the zip.

    Examples:

      stereorisk validate kitti15 kitti15_submission.zip --data datasets/KITTI2015
    """
    from stereorisk.evaluation.submit import BENCHMARKS, SubmissionError, validate_zip

    if benchmark not in BENCHMARKS:
        raise typer.BadParameter(f"choose kitti15 or kitti12, got {benchmark!r}", param_hint="BENCHMARK")
    bench = BENCHMARKS[benchmark]
    try:
        findings = validate_zip(bench, zip_path, data)
    except SubmissionError as exc:
        raise UserError(str(exc)) from None
    table = Table(title=f"{zip_path} as a {bench.name} submission")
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
    console.print(f"{zip_path}: the layout is what the {bench.name} server reads; upload at {bench.upload}")
