"""``stereorisk export`` and ``stereorisk benchmark``: write, verify and time exported models."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from .common import FLAG, HEADS, UserError, choice, command, console, err_console, number_in, require_torch_for, styled
from .common import BetaOption, KernelOption, SigmaOption


@command("export")
def export_(
    checkpoint: Path = typer.Option(..., "--checkpoint", "-c", help="A .pt checkpoint written by stereorisk train, or an official ACVNet/GwcNet checkpoint (ARCH:PATH, or a path recognised from its keys)."),
    onnx_: bool = typer.Option(False, "--onnx", metavar=FLAG, help="Write an ONNX model (onnxruntime, TensorRT)."),
    torchscript: bool = typer.Option(False, "--torchscript", metavar=FLAG, help="Write a TorchScript model (.ts, libtorch)."),
    pt2: bool = typer.Option(False, "--pt2", metavar=FLAG, help="Write a torch.export program (.pt2)."),
    weights: bool = typer.Option(False, "--weights", metavar=FLAG, help="Also write NAME.pt: the checkpoint without optimizer state (for shipping)."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Output path: NAME (writes NAME.onnx, NAME.ts, ...) or a file such as m.onnx, taken as given (default: next to the checkpoint)."),
    iters: int = typer.Option(11, "--iters", min=1, max=64, help="Unrolled bisection steps (11 resolve 192 px to 0.05 px)."),
    height: int = typer.Option(384, "--height", min=32, max=8192, help="Export (and check) height, a multiple of 32."),
    width: int = typer.Option(1248, "--width", min=32, max=8192, help="Export (and check) width, a multiple of 32."),
    dynamic: bool = typer.Option(False, "--dynamic", metavar=FLAG, help="Symbolic batch, height and width (multiples of 32)."),
    opset: int = typer.Option(17, "--opset", min=16, max=23, help="ONNX opset, 16-20 (legacy exporter) or 16-23 (dynamo); GridSample needs >= 16."),
    exporter: str = typer.Option("legacy", "--exporter", callback=choice("legacy", "dynamo"), help="ONNX exporter: legacy (TorchScript-based) or dynamo."),
    input_dtype: str = typer.Option("float32", "--input-dtype", callback=choice("float32", "uint8"), help="Input tensor type: float32 or uint8 (both 0-255)."),
    head: Optional[str] = typer.Option(None, "--head", callback=choice(*HEADS), help="Override the checkpoint's head: risk, huber (--beta) or expectation."),
    solver: str = typer.Option("bisect", "--solver", callback=choice("bisect", "exact"), help="L1-risk solver: bisect (--iters unrolled steps, the paper's) or exact (closed form)."),
    kernel: KernelOption = None,
    sigma: SigmaOption = None,
    beta: BetaOption = None,
    range_opening: Optional[int] = typer.Option(None, "--range-opening", min=1, max=15, help="Refined range from the coarse map's grey opening and closing with this odd square (1/2-res px; 1: off, as trained): coarse outliers smaller than it no longer stretch their neighbours' ranges (fewer phantom near points; docs/network.md). Stored in the export's config and in --weights."),
    fp16: bool = typer.Option(False, "--fp16", metavar=FLAG, help="ONNX in fp16 for the CUDA provider (sampling, softmax and risk head stay fp32); writes NAME-fp16.onnx."),
    risk: bool = typer.Option(False, "--risk", metavar=FLAG, help="Second output 'risk' (B x H x W): the refined stage's minimum L1 risk per pixel (px; a confidence map)."),
    interval: Optional[float] = typer.Option(None, "--interval", callback=number_in(0.01, 0.99), help="Outputs 'lower' and 'upper' (B x H x W, px): the density's central interval of this level, e.g. 0.9 (its 5 % and 95 % quantiles)."),
    strict: bool = typer.Option(False, "--strict", metavar=FLAG, help="Exit 1 when verification fails (the file is kept either way)."),
    force: bool = typer.Option(False, "--force", metavar=FLAG, help="Overwrite existing output files (never the checkpoint itself)."),
    check_bf16: bool = typer.Option(False, "--check-bf16", metavar=FLAG, help="Also gate OpenVINO bf16 against fp32 eager on 4 synthetic scenes (bad-1px <= 5 %, EPE vs ground truth at most 2 % above fp32; for trained weights)."),
    int8: bool = typer.Option(False, "--int8", metavar=FLAG, help="Also write NAME.int8.onnx: the network's convolutions in INT8 (QDQ; calibrated on synthetic scenes; features and classify convolutions, sampling, softmax and risk head fp32), for onnxruntime and OpenVINO CPUs; gated like bf16 on 4 synthetic scenes (bad-1px <= 5 %, EPE at most 2 % above fp32) and not written if it fails (unless --force)."),
    int8_scenes: int = typer.Option(16, "--int8-scenes", min=1, max=1024, help="Calibration scenes of --int8 (256x512 synthetic; 16 by default)."),
    calibrate_interval: int = typer.Option(0, "--calibrate-interval", min=0, max=4096, help="With --interval: fit the width of each tail (split conformal) on this many held-out synthetic scenes so that the stated share of ground truth falls inside, and store it in the metadata (e.g. 64; for trained weights)."),
    calibrate_risk: int = typer.Option(0, "--calibrate-risk", min=0, max=4096, help="Fit the risk's calibration (a strictly increasing table raw risk -> mean |error|, and risk_scale) on this many held-out synthetic scenes and as many photo pairs, and store it in the metadata (e.g. 64; for trained weights)."),
) -> None:
    """Export a checkpoint with the bisection unrolled into static ops, then verify it against PyTorch.

    Examples:

      stereorisk export --onnx --checkpoint runs/demo/last.pt --out models/demo

      stereorisk export --onnx --torchscript --dynamic --checkpoint runs/demo/last.pt

      stereorisk export --onnx --fp16 --dynamic --checkpoint runs/demo/last.pt

      stereorisk export --onnx --dynamic --risk --checkpoint runs/demo/last.pt   (adds the risk output)

      stereorisk export --onnx --dynamic --risk --weights --calibrate-risk 64 --checkpoint runs/demo/last.pt

      stereorisk export --onnx --dynamic --head risk --checkpoint acvnet:sceneflow.ckpt --out models/acvnet-risk

      stereorisk export --onnx --dynamic --interval 0.9 --calibrate-interval 64 --checkpoint runs/demo/last.pt   (calibrated 90 % intervals)
    """
    require_torch_for("export")
    from stereorisk.export import (GATE_BF16_BAD1, GATE_BF16_EPE, GATE_FP16_BAD1, GATE_INT8_BAD1, GATE_INT8_EPE, GATE_P999, ExportError,
                                   ExportOptions, export_checkpoint)

    formats = tuple(f for f, on in (("onnx", onnx_), ("ts", torchscript), ("pt2", pt2)) if on)
    try:
        options = ExportOptions(formats=formats, out=out, weights=weights, iters=iters, height=height, width=width,
                                dynamic=dynamic, opset=opset, exporter=exporter, input_dtype=input_dtype, head=head,
                                solver=solver, kernel=kernel, sigma=sigma, beta=beta, range_opening=range_opening, fp16=fp16, risk=risk, interval=interval, force=force, check_bf16=check_bf16,
                                int8=int8, int8_scenes=int8_scenes, calibrate_risk=calibrate_risk, calibrate_interval=calibrate_interval)
        result = export_checkpoint(checkpoint, options, progress=lambda msg: err_console.print(msg))
    except ExportError as exc:
        raise UserError(f"export failed: {exc}") from None
    except OSError as exc:
        raise UserError(f"cannot write the export ({exc.strerror or exc}): choose a writable --out") from None
    if result.calibration is not None:
        c = result.calibration
        photos = f" and {c['photo_pairs']} photo pairs" if c.get("photo_pairs") else ""
        console.print(f"risk calibration on {c['scenes']} synthetic scenes{photos} (seed {c['seed']}): risk_scale {c['risk_scale']:.3f} "
                      f"(mean |error| {c['mean_error_px']:.3f} px, mean risk {c['mean_risk_raw_px']:.3f} -> "
                      f"{c['mean_risk_calibrated_px']:.3f} px; AUSE {c['ause_px']:.3f}, AURG {c['aurg_px']:.3f} px)")
        raw, err = c["risk_table"]
        console.print(f"risk table: {len(raw)} knots, raw risk {raw[0]:.2f}-{raw[-1]:.2f} px -> expected |error| "
                      f"{err[0]:.2f}-{err[-1]:.2f} px (the runtime applies it in place of risk_scale)")
    if result.interval_calibration is not None:
        c = result.interval_calibration
        raw = c["raw"]
        console.print(f"interval calibration on {c['scenes']} synthetic scenes (seed {c['seed']}): level {c['level']:g}, tail "
                      f"widths x{c['interval_scale'][0]:.3f} / x{c['interval_scale'][1]:.3f} (raw coverage {raw['coverage']:.1f} %, "
                      f"{raw['below']:.1f} % below, {raw['above']:.1f} % above; after: {c['calibrated_coverage_on_fit']:.1f} % "
                      "on these scenes)")
        console.print("it also serves the levels " + ", ".join(f"{v:g}" for v, _, _ in c["levels"])
                      + " (the same outputs with each level's fitted widths: infer/eval --interval LEVEL)")
    if result.weights is not None:
        console.print(f"wrote {result.weights} ({result.weights.stat().st_size / 1e6:.2f} MB, weights only)")
    if result.int8 is not None:
        q = result.int8
        console.print(f"INT8: {q['quantized_convs']} convolutions quantized ({q['weights']} weights, {q['activations']} "
                      f"activations, {q['method']} ranges on {q['scenes']} synthetic scenes at {q['size'][0]}x{q['size'][1]}, "
                      f"seed {q['seed']}); fp32: " + ", ".join(f"{n} {g} convolutions" for g, n in _groups(q["fp32_convs"]).items())
                      + ", sampling, softmax, risk head")
    for note in result.notes:
        err_console.print(f"note: {note}")
    for path, checks in result.rejected.items():
        for c in checks:
            err_console.print(styled(f"{path.name} ({c.fmt.split('@')[1]}, {c.output}):", "red"),
                              f"bad-1px {c.bad1:.2f} % (gate <= {GATE_INT8_BAD1:g} %)" + (
                                  f", EPE vs ground truth {c.epe_change:+.2f} % (gate <= +{GATE_INT8_EPE:g} %)"
                                  if c.ref_gt_epe > 0 else ""))
    if not result.files:
        return
    gate = (f"fp16 vs fp32 eager, gate: bad-1px <= {GATE_FP16_BAD1} %" if fp16 else
            f"gate: bad-1px = 0 %, p99.9 <= {GATE_P999} px" + (f"; bf16 rows: bad-1px <= {GATE_BF16_BAD1:g} %" if check_bf16 else "")
            + (f"; int8 rows (4 synthetic scenes): bad-1px <= {GATE_INT8_BAD1:g} %" if int8 else ""))
    table = Table(title=f"verification against PyTorch eager ({gate})")
    many = risk or interval is not None  # more than one output: a column names it
    for col in ("file", "BxHxW", *(("output",) if many else ()), "export s", "size MB", "max |diff|", "mean |diff|", "p99.9", "bad-1px %", "ok"):
        table.add_column(col, justify="left" if col == "file" else "right")
    for path in result.files:
        for c in result.checks[path]:
            if c.error and c.output == "disparity":  # one line per size, not per output
                err_console.print(styled(f"{path.name} failed at {c.batch}x{c.height}x{c.width}:", "red"), c.error)
            where = f" ({c.fmt.split('@')[1]})" if "@" in c.fmt else ""  # a second backend's check
            table.add_row(path.name + where, f"{c.batch}x{c.height}x{c.width}", *((c.output,) if many else ()),
                          f"{result.seconds[path]:.1f}", f"{path.stat().st_size / 1e6:.2f}",
                          f"{c.max_diff:.4f}", f"{c.mean_diff:.5f}", f"{c.p999:.4f}", f"{c.bad1:.3f}",
                          styled("yes", "green") if c.passed else styled("NO", "red"))
    console.print(table)
    for path in result.files:  # the bf16 rows' second gate: accuracy against the scenes' ground truth
        for c in result.checks[path]:
            if c.precision in ("bf16", "int8") and c.ref_gt_epe > 0:
                limit = GATE_BF16_EPE if c.precision == "bf16" else GATE_INT8_EPE
                console.print(f"{path.name} ({c.fmt.split('@')[1]}): EPE vs ground truth {c.gt_epe:.3f} px, fp32 eager {c.ref_gt_epe:.3f} px "
                              f"({c.epe_change:+.2f} %, gate <= +{limit:g} %)")
    if result.rejected:  # a quantized model that fails its gate is not a deliverable
        err_console.print(styled("error:", "red"), "the INT8 model failed its gate and was not written (--force keeps it)")
        raise typer.Exit(1)
    if not result.passed:
        err_console.print(styled("warning:", "yellow"), "verification failed; the files are kept" + (" (--strict: exit 1)" if strict else ""))
        if strict:
            raise typer.Exit(1)
    console.print("next:")
    size_opt = "" if dynamic else f" --size {height}x{width}"  # a static export runs at its own size only
    for p in result.files:
        console.print(f"  stereorisk eval synthetic --model {p}{size_opt}")


def _groups(convs: list[str]) -> dict[str, int]:
    """Conv node names counted by what they are (``features``, ``classify``, ...), for one line."""
    out: dict[str, int] = {}
    for c in convs:
        key = "classify" if "/classify/" in c else c.strip("/").split("/")[0]
        out[key] = out.get(key, 0) + 1
    return out


@command()
def benchmark(
    presets: str = typer.Option("small,paper", "--presets", help="Comma-separated presets to measure: paper, small, tiny, or a published network (acvnet, gwcnet-g, gwcnet-gc)."),
    sizes: str = typer.Option("kitti,sceneflow", "--sizes", help="kitti (384x1248), sceneflow (544x960) and/or small (256x640)."),
    repeats: int = typer.Option(3, "--repeats", min=1, help="Timed runs per variant (the paper preset uses a third, at least 1)."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", "-c", help="Weights to measure: a .pt, or ARCH:PATH for official ACVNet/GwcNet weights (default: random weights of each preset)."),
    device: str = typer.Option("auto", "--device", help="auto also measures onnxruntime's CUDA provider when present; cpu skips it."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write every number to this JSON file."),
    markdown_out: Optional[Path] = typer.Option(None, "--markdown", help="Write Markdown tables for the docs to this file."),
    heads_only: bool = typer.Option(False, "--heads-only", metavar=FLAG, help="Only what the disparity head costs (no exports, no runtimes): minutes."),
    int8: bool = typer.Option(True, "--int8/--no-int8", help="Also the INT8 export on onnxruntime's CPU provider and OpenVINO (its speed; export --int8 gates its accuracy)."),
) -> None:
    """Latency (median over repeats), peak memory and achieved GFLOP/s of PyTorch eager, TorchScript,
    onnxruntime (CPU fp32 and INT8; CUDA fp32/fp16 when available) and OpenVINO (fp32, bf16 where the
    CPU has it, INT8) on the same weights and inputs, with the CPU flags that decide those paths; then
    what the L1-risk head costs: the whole eager network with the expectation head, the 11-step
    bisection and the exact solver, and the heads alone on both stages' shapes (timed round-robin,
    so compare the ratios).

    Examples:

      stereorisk benchmark --presets small --sizes kitti --repeats 5 --markdown bench.md

      stereorisk benchmark --presets acvnet --sizes kitti --heads-only --checkpoint acvnet:sceneflow.ckpt
    """
    import json

    require_torch_for("benchmark")
    from stereorisk import PRESETS
    from stereorisk.config import ARCHS
    from stereorisk.export.benchmark import SIZES, markdown, run
    from stereorisk.io import atomic_path

    names = [p.strip() for p in presets.split(",") if p.strip()]
    known = (*PRESETS, *ARCHS)
    bad = [p for p in names if p not in known] + [z for z in sizes.split(",") if z not in SIZES]
    if bad or not names:
        raise typer.BadParameter(f"unknown preset/size {', '.join(bad) or '(none)'}; presets: {', '.join(known)}, "
                                 f"sizes: {', '.join(SIZES)}")
    if checkpoint is not None and len(names) > 1:
        raise UserError("--checkpoint fixes the weights (and so the preset): pass one preset with it")
    if checkpoint is not None:  # before minutes of exporting: a file that is not a checkpoint is one line
        from stereorisk.nn.official import load_network
        from stereorisk.runtime.predict import split_model_spec

        arch, path = split_model_spec(checkpoint)
        load_network(path, arch)  # a CheckpointError before minutes of timing
    taken = [p for p in (json_out, markdown_out) if p is not None and p.exists()]
    if taken:  # before minutes of timing
        raise UserError(f"{taken[0]} exists already; remove it or choose another file")
    heavy = ("paper", *ARCHS)  # seconds per pair on a CPU
    reps = {p: (max(1, repeats // 3) if p in heavy else repeats) for p in names}
    report = run(names, sizes.split(","), reps, checkpoint=str(checkpoint) if checkpoint else None, device=device,
                 heads_only=heads_only, int8=int8, progress=lambda msg: err_console.print(msg))
    md = markdown(report)
    machine_line, *parts = md.split("\n\n")
    e2e, heads = (parts[0], parts[1:]) if report.rows else ("", parts)  # --heads-only has no end-to-end table
    table = Table(title="stereorisk benchmark (medians; ratios are to eager on the same preset and size)")
    for col in ("preset", "size", "variant", "ms", "vs eager", "peak RSS MB", "GFLOP/s", "% matmul"):
        table.add_column(col, justify="left" if col in ("preset", "size", "variant") else "right")
    for line in e2e.splitlines()[2:]:
        table.add_row(*[c.strip() for c in line.strip("|").split("|")])
    console.print(machine_line)
    if report.rows:
        console.print(table)
    for part in heads:
        console.print(part)
    if json_out is not None:
        with atomic_path(json_out) as tmp:
            tmp.write_text(json.dumps(report.to_dict(), indent=2))
        console.print(f"wrote {json_out}")
    if markdown_out is not None:
        with atomic_path(markdown_out) as tmp:
            tmp.write_text(md + "\n")
        console.print(f"wrote {markdown_out}")
