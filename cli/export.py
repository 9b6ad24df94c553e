"""``stereorisk export`` and ``stereorisk benchmark``: write, verify and time exported models."""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Optional

import typer
from rich.table import Table

from .common import FLAG, HEADS, UserError, choice, command, console, err_console, gather, number_in, require_torch_for, styled
from .common import BetaOption, KernelOption, SigmaOption

REQUIRED = inspect.Parameter.empty


PARAMETERS = (  # (parameter, annotation, default), in --help order; the ExportOptions field of its name but
    # checkpoint, the three format flags and strict
    ("checkpoint", Annotated[Path, typer.Option("--checkpoint", "-c", help="A .pt checkpoint written by stereorisk train, or an official ACVNet/GwcNet checkpoint (ARCH:PATH, or a path recognised from its keys).")], REQUIRED),
    ("onnx_", Annotated[bool, typer.Option("--onnx", metavar=FLAG, help="Write an ONNX model (onnxruntime, TensorRT).")], False),
    ("torchscript", Annotated[bool, typer.Option("--torchscript", metavar=FLAG, help="Write a TorchScript model (.ts, libtorch).")], False),
    ("pt2", Annotated[bool, typer.Option("--pt2", metavar=FLAG, help="Write a torch.export program (.pt2).")], False),
    ("weights", Annotated[bool, typer.Option("--weights", metavar=FLAG, help="Also write NAME.pt: the checkpoint without optimizer state (for shipping).")], False),
    ("out", Annotated[Optional[Path], typer.Option("--out", "-o", help="Output path: NAME (writes NAME.onnx, NAME.ts, ...) or a file such as m.onnx, taken as given (default: next to the checkpoint).")], None),
    ("iters", Annotated[int, typer.Option("--iters", min=1, max=64, help="Unrolled bisection steps (11 resolve 192 px to 0.05 px).")], 11),
    ("height", Annotated[int, typer.Option("--height", min=32, max=8192, help="Export (and check) height, a multiple of 32.")], 384),
    ("width", Annotated[int, typer.Option("--width", min=32, max=8192, help="Export (and check) width, a multiple of 32.")], 1248),
    ("dynamic", Annotated[bool, typer.Option("--dynamic", metavar=FLAG, help="Symbolic batch, height and width (multiples of 32).")], False),
    ("opset", Annotated[int, typer.Option("--opset", min=16, max=23, help="ONNX opset, 16-20 (legacy exporter) or 16-23 (dynamo); GridSample needs >= 16.")], 17),
    ("exporter", Annotated[str, typer.Option("--exporter", callback=choice("legacy", "dynamo"), help="ONNX exporter: legacy (TorchScript-based) or dynamo.")], "legacy"),
    ("input_dtype", Annotated[str, typer.Option("--input-dtype", callback=choice("float32", "uint8"), help="Input tensor type: float32 or uint8 (both 0-255).")], "float32"),
    ("head", Annotated[Optional[str], typer.Option("--head", callback=choice(*HEADS), help="Override the checkpoint's head: risk, huber (--beta) or expectation.")], None),
    ("solver", Annotated[str, typer.Option("--solver", callback=choice("bisect", "exact"), help="L1-risk solver: bisect (--iters unrolled steps, the paper's) or exact (closed form).")], "bisect"),
    ("kernel", KernelOption, None),
    ("sigma", SigmaOption, None),
    ("beta", BetaOption, None),
    ("range_opening", Annotated[Optional[int], typer.Option("--range-opening", min=1, max=15, help="Refined range from the coarse map's grey opening and closing with this odd square (1/2-res px; 1: off, as trained): coarse outliers smaller than it no longer stretch their neighbours' ranges (fewer phantom near points; docs/network.md). Stored in the export's config and in --weights.")], None),
    ("risk_edge", Annotated[Optional[float], typer.Option("--risk-edge", min=0.0, max=1024.0, help="With --risk: add this many px times the last stage's mass on its last hypothesis to the risk (mass piled there: the truth may lie beyond the refined window; 16 in the shipped model, docs/evaluation.md). Stored in the export's config and in --weights.")], None),
    ("fp16", Annotated[bool, typer.Option("--fp16", metavar=FLAG, help="ONNX in fp16 for the CUDA provider (sampling, softmax and risk head stay fp32); writes NAME-fp16.onnx.")], False),
    ("risk", Annotated[bool, typer.Option("--risk", metavar=FLAG, help="Second output 'risk' (B x H x W): the refined stage's minimum L1 risk per pixel (px; a confidence map).")], False),
    ("interval", Annotated[Optional[float], typer.Option("--interval", callback=number_in(0.01, 0.99), help="Outputs 'lower' and 'upper' (B x H x W, px): the density's central interval of this level, e.g. 0.9 (its 5 % and 95 % quantiles).")], None),
    ("strict", Annotated[bool, typer.Option("--strict", metavar=FLAG, help="Exit 1 when verification fails (the file is kept either way).")], False),
    ("force", Annotated[bool, typer.Option("--force", metavar=FLAG, help="Overwrite existing output files (never the checkpoint itself).")], False),
    ("check_bf16", Annotated[bool, typer.Option("--check-bf16", metavar=FLAG, help="Also gate OpenVINO bf16 against fp32 eager on 4 synthetic scenes (bad-1px <= 5 %, EPE vs ground truth at most 2 % above fp32; for trained weights).")], False),
    ("int8", Annotated[bool, typer.Option("--int8", metavar=FLAG, help="Also write NAME.int8.onnx: the network's convolutions in INT8 (QDQ; calibrated on synthetic scenes; features and classify convolutions, sampling, softmax and risk head fp32), for onnxruntime and OpenVINO CPUs; gated like bf16 on 4 synthetic scenes (bad-1px <= 5 %, EPE at most 2 % above fp32) and not written if it fails (unless --force).")], False),
    ("int8_scenes", Annotated[int, typer.Option("--int8-scenes", min=1, max=1024, help="Calibration scenes of --int8 (256x512 synthetic; 16 by default).")], 16),
    ("calibrate_interval", Annotated[int, typer.Option("--calibrate-interval", min=0, max=4096, help="With --interval: fit the width of each tail (split conformal) on this many held-out synthetic scenes so that the stated share of ground truth falls inside, and store it in the metadata (e.g. 64; for trained weights).")], 0),
    ("calibrate_risk", Annotated[int, typer.Option("--calibrate-risk", min=0, max=4096, help="Fit the risk's calibration (a strictly increasing table raw risk -> mean |error|, and risk_scale) on this many held-out synthetic scenes and as many photo pairs, and store it in the metadata (e.g. 64; for trained weights).")], 0),
)


@dataclass(frozen=True)
class _Export:
    """What ``export`` was asked: the checkpoint, the library's options, and --strict."""

    checkpoint: Path
    options: Any  # stereorisk.export.ExportOptions (imported with PyTorch)
    strict: bool


def _request(checkpoint: Path, onnx_: bool, torchscript: bool, pt2: bool, strict: bool, **fields: Any) -> _Export:
    require_torch_for("export")
    from stereorisk.export import ExportOptions

    formats = tuple(f for f, on in (("onnx", onnx_), ("ts", torchscript), ("pt2", pt2)) if on)
    return _Export(checkpoint, ExportOptions(formats=formats, **fields), strict)


@command("export")
@gather(PARAMETERS, _request, "request")
def export_(request: Any = None) -> None:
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
    from stereorisk.export import ExportError, export_checkpoint

    try:
        result = export_checkpoint(request.checkpoint, request.options, progress=lambda msg: err_console.print(msg))
    except ExportError as exc:
        raise UserError(f"export failed: {exc}") from None
    except OSError as exc:
        raise UserError(f"cannot write the export ({exc.strerror or exc}): choose a writable --out") from None
    _print_calibrations(result)
    if result.weights is not None:
        console.print(f"wrote {result.weights} ({result.weights.stat().st_size / 1e6:.2f} MB, weights only)")
    _print_int8(result)
    for note in result.notes:
        err_console.print(f"note: {note}")
    if not result.files:
        return
    console.print(_verification_table(result, request.options))
    _print_ground_truth_gates(result)
    if result.rejected:  # a quantized model that fails its gate is not a deliverable
        err_console.print(styled("error:", "red"), "the INT8 model failed its gate and was not written (--force keeps it)")
        raise typer.Exit(1)
    if not result.passed:
        err_console.print(styled("warning:", "yellow"), "verification failed; the files are kept"
                          + (" (--strict: exit 1)" if request.strict else ""))
        if request.strict:
            raise typer.Exit(1)
    console.print("next:")
    o = request.options
    size_opt = "" if o.dynamic else f" --size {o.height}x{o.width}"  # a static export runs at its own size only
    for p in result.files:
        console.print(f"  stereorisk eval synthetic --model {p}{size_opt}")


def _print_calibrations(result) -> None:
    """What --calibrate-risk and --calibrate-interval fitted."""
    if result.calibration is not None:
        c = result.calibration
        photos = f" and {c['photo_pairs']} photo pairs" if c.get("photo_pairs") else ""
        console.print(f"risk calibration on {c['scenes']} synthetic scenes{photos} (seed {c['seed']}): risk_scale "
                      f"{c['risk_scale']:.3f} (mean |error| {c['mean_error_px']:.3f} px, mean risk {c['mean_risk_raw_px']:.3f} -> "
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


def _print_int8(result) -> None:
    """--int8: what was quantized, and the gate of a model that was not written."""
    from stereorisk.export import GATE_INT8_BAD1, GATE_INT8_EPE

    if result.int8 is not None:
        q = result.int8
        console.print(f"INT8: {q['quantized_convs']} convolutions quantized ({q['weights']} weights, {q['activations']} "
                      f"activations, {q['method']} ranges on {q['scenes']} synthetic scenes at {q['size'][0]}x{q['size'][1]}, "
                      f"seed {q['seed']}); fp32: " + ", ".join(f"{n} {g} convolutions" for g, n in _groups(q["fp32_convs"]).items())
                      + ", sampling, softmax, risk head")
    for path, checks in result.rejected.items():
        for c in checks:
            err_console.print(styled(f"{path.name} ({c.fmt.split('@')[1]}, {c.output}):", "red"),
                              f"bad-1px {c.bad1:.2f} % (gate <= {GATE_INT8_BAD1:g} %)" + (
                                  f", EPE vs ground truth {c.epe_change:+.2f} % (gate <= +{GATE_INT8_EPE:g} %)"
                                  if c.ref_gt_epe > 0 else ""))


def _verification_table(result, o) -> Table:
    """Every file against PyTorch eager, one row per size and output; a failed size is said too."""
    from stereorisk.export import GATE_BF16_BAD1, GATE_FP16_BAD1, GATE_INT8_BAD1, GATE_P999

    gate = (f"fp16 vs fp32 eager, gate: bad-1px <= {GATE_FP16_BAD1} %" if o.fp16 else
            f"gate: bad-1px = 0 %, p99.9 <= {GATE_P999} px" + (f"; bf16 rows: bad-1px <= {GATE_BF16_BAD1:g} %" if o.check_bf16 else "")
            + (f"; int8 rows (4 synthetic scenes): bad-1px <= {GATE_INT8_BAD1:g} %" if o.int8 else ""))
    table = Table(title=f"verification against PyTorch eager ({gate})")
    many = o.risk or o.interval is not None  # more than one output: a column names it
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
    return table


def _print_ground_truth_gates(result) -> None:
    """The bf16 and int8 rows' second gate: accuracy against the scenes' ground truth."""
    from stereorisk.export import GATE_BF16_EPE, GATE_INT8_EPE

    for path in result.files:
        for c in result.checks[path]:
            if c.precision in ("bf16", "int8") and c.ref_gt_epe > 0:
                limit = GATE_BF16_EPE if c.precision == "bf16" else GATE_INT8_EPE
                console.print(f"{path.name} ({c.fmt.split('@')[1]}): EPE vs ground truth {c.gt_epe:.3f} px, fp32 eager "
                              f"{c.ref_gt_epe:.3f} px ({c.epe_change:+.2f} %, gate <= +{limit:g} %)")


def _groups(convs: list[str]) -> dict[str, int]:
    """Conv node names counted by what they are (``features``, ``classify``, ...), for one line."""
    out: dict[str, int] = {}
    for c in convs:
        key = "classify" if "/classify/" in c else c.strip("/").split("/")[0]
        out[key] = out.get(key, 0) + 1
    return out


@command()
def benchmark(
    presets: str = typer.Option("small,paper", "--presets", help="Comma-separated presets to measure: paper, small, tiny, fast and fast-filter (the CPU-cost networks), or a published network (acvnet, gwcnet-g, gwcnet-gc)."),
    sizes: str = typer.Option("kitti,sceneflow", "--sizes", help="kitti (384x1248), sceneflow (544x960), small (256x640) and/or vga (480x640, a robot camera's frame)."),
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
    CPU has it, INT8) on the same weights and inputs, with the CPU flags that decide those paths, and
    each one's first frame as a new process meets it (session opened or model compiled, then one
    frame; OpenVINO also with its compiled model read from the disk cache); then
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
    from stereorisk.config import ARCH_PRESETS, ARCHS
    from stereorisk.export.benchmark import SIZES, markdown, run
    from stereorisk.io import atomic_path

    names = [p.strip() for p in presets.split(",") if p.strip()]
    known = (*PRESETS, *ARCH_PRESETS, *ARCHS)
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
    for col in ("preset", "size", "variant", "ms", "frames/s", "first frame ms", "cached first ms", "vs eager",
                "peak RSS MB", "GFLOP/s", "% matmul"):
        table.add_column(col, justify="left" if col in ("preset", "size", "variant") else "right")
    for line in e2e.splitlines()[2:]:
        table.add_row(*[c.strip() for c in line.strip("|").split("|")])
    console.print(machine_line)
    if report.rows:
        console.print(table)
    for line in "\n\n".join(heads).splitlines():  # line by line: the console escapes a newline inside a string
        console.print(line)
    if json_out is not None:
        with atomic_path(json_out) as tmp:
            tmp.write_text(json.dumps(report.to_dict(), indent=2))
        console.print(f"wrote {json_out}")
    if markdown_out is not None:
        with atomic_path(markdown_out) as tmp:
            tmp.write_text(md + "\n")
        console.print(f"wrote {markdown_out}")
