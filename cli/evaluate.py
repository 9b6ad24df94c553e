"""``stereorisk eval``: benchmark metrics, computed as each benchmark computes them.

The command parses its flags into one :class:`~stereorisk.evaluation.run.EvalRequest`, runs it with
:func:`~stereorisk.evaluation.run.run_eval` (every combination checked before any work) and prints
the report's tables.
"""

from __future__ import annotations

import inspect
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any, Optional

import typer
from rich.table import Table

from stereorisk.evaluation.evaluate import EVAL_DATASETS
from stereorisk.evaluation.run import PASSES, json_safe  # noqa: F401 - json_safe: its old path (one release)

from .common import FLAG, MAX_GENERATED_PIXELS, ConsoleReporter, ModelOption, choice, command, console, gather
from .common import model_options, number_in, parse_size, renamed

REQUIRED = inspect.Parameter.empty

PARAMETERS = (  # (parameter, annotation, default), in --help order; each is the EvalRequest field of its name
    ("dataset", Annotated[str, typer.Argument(callback=choice(*EVAL_DATASETS), help="sceneflow | kitti15 | kitti12 | middlebury | eth3d | synthetic | photopairs (pairs made from single photographs; ROOT: a folder of more photographs) | folder (your own data: ROOT/left/NAME.png, ROOT/right/NAME.png, ROOT/disp/NAME.pfm|png|npy (float px, KITTI 16-bit or float .npy; 0, inf or NaN: no ground truth), optional ROOT/noc/NAME.png (255: visible in both views); NAME may hold sub-folders; docs/evaluation.md)")], REQUIRED),
    ("root", Annotated[Optional[Path], typer.Argument(help="Dataset root (not used by synthetic).")], None),
    ("model", ModelOption, None),
    ("predictions", Annotated[Optional[Path], typer.Option("--predictions", help="Score precomputed maps (NAME.png/.pfm/.npy or infer's NAME_disp.*) instead of a model.")], None),
    ("split", Annotated[Optional[str], typer.Option("--split", help="Dataset split (default: the one with ground truth).")], None),
    ("gt_max", Annotated[Optional[float], typer.Option("--gt-max", callback=number_in(1.0, 1024.0), help="The largest ground-truth disparity scored, px (default: 192): SceneFlow's cut-off (larger ones are not scored), the synthetic scenes' range.")], None),
    ("sgbm_range", Annotated[Optional[float], typer.Option("--sgbm-range", callback=number_in(1.0, 1024.0), help="--model sgbm only: its search range, px (default: fitted to each pair's feature matches).")], None),
    ("old_max_disp", Annotated[Optional[str], typer.Option("--max-disp", hidden=True, callback=renamed("--max-disp", "--gt-max", "the largest ground-truth disparity scored; SGBM's range: --sgbm-range"))], None),
    ("limit", Annotated[Optional[int], typer.Option("--limit", min=1, help="Evaluate only the first N pairs (synthetic: N scenes, default 50).")], None),
    ("json_out", Annotated[Optional[Path], typer.Option("--json", help="Also write every number and the settings to this JSON file.")], None),
    ("pass_", Annotated[str, typer.Option("--pass", callback=choice(*PASSES), help="SceneFlow: rendering pass, clean | final (motion blur, defocus, noise; what most comparisons report) | both.")], "clean"),
    ("resolution", Annotated[str, typer.Option("--resolution", callback=choice("F", "H", "Q"), help="Middlebury resolution: F, H or Q.")], "Q"),
    ("seed", Annotated[int, typer.Option("--seed", help="Synthetic: scene seed (held out from training seeds).")], 2026),
    ("size", Annotated[str, typer.Option("--size", help="Synthetic: image size HEIGHTxWIDTH.")], "256x512"),
    ("textures", Annotated[str, typer.Option("--textures", callback=choice("photos", "procedural"), help="Synthetic: photos (scikit-image's photographs as textures, as the model card's scenes; needs scikit-image) or procedural (no scikit-image: other scenes, other scores).")], "photos"),
    ("interval", Annotated[Optional[float], typer.Option("--interval", callback=number_in(0.01, 0.99), help="Also score the density's central interval of this level (e.g. 0.9): the share of ground truth inside it and its mean width, All / Noc / by disparity band (a .pt checkpoint, or an export serving that level); with --plots, a reliability diagram over the levels its calibration tabulates.")], None),
    ("plots", Annotated[Optional[Path], typer.Option("--plots", help="Write the risk map's sparsification curves and a reliability diagram (the interval's stated level against the share of ground truth inside, the risk against the error it states) as PNGs into this folder.")], None),
    ("force", Annotated[bool, typer.Option("--force", metavar=FLAG, help="Overwrite an existing --json file (and plot).")], False),
    ("official", Annotated[bool, typer.Option("--official", metavar=FLAG, help="middlebury: score as the v3 server does: the maps at --resolution upsampled to full resolution by the SDK's rules and scored against ROOT/trainingF's ground truth (bad-0.5/1/2/4 with invalid pixels bad, invalid %, avgerr, rms, A50-A99, noc and all), the table's weighted average.")], False),
    ("rerun", Annotated[Optional[Path], typer.Option("--rerun", help="Also write a Rerun recording (.rrd, the rerun extra) of the scored pairs: the left view, the prediction, the ground truth and the error map, one pair per step of its timeline.")], None),
    ("rectify", Annotated[Optional[Path], typer.Option("--rectify", help="eval folder: ROOT/left and right are raw views of this rig (stereorisk calibrate's YAML, Kalibr's camchain.yaml, a ZED SN*.conf): each pair is undistorted and rectified before the model runs; ROOT/disp must be in the rectified left view's frame.")], None),
)


def _request(pass_: str, size: str, old_max_disp: Optional[str], **fields: Any):
    """The flags as an EvalRequest (the shared model options are added by the command)."""
    from stereorisk.evaluation.run import EvalRequest

    return EvalRequest(sceneflow_pass=pass_, size=parse_size(size, "--size", MAX_GENERATED_PIXELS, min_side=16), **fields)


@command("eval")
@model_options
@gather(PARAMETERS, _request, "request")
def eval_(request: Any = None, options: Any = None) -> None:
    """Score a model on a benchmark, computed the way the benchmark computes it.

    Examples:

      stereorisk eval kitti15 datasets/KITTI2015 --model runs/kitti15/last.pt --json kitti15.json

      stereorisk eval synthetic --model runs/demo/last.pt --head expectation

      stereorisk eval kitti15 datasets/KITTI2015 --predictions other_method/disp_0

    With a risk map (a .pt checkpoint, a model exported with --risk, or NAME_risk.pfm beside
    --predictions) the risk's sparsification is reported too: AUSE (area between its curve and the
    oracle's, 0 = perfect ranking of errors) and AURG (area between random order and its curve,
    > 0 = better than chance), in px, averaged over pairs; --plots DIR draws the curves.
    """
    from stereorisk.evaluation.run import run_eval

    with ConsoleReporter(f"eval {request.dataset}") as reporter:
        report = run_eval(replace(request, options=options), reporter)
    if request.official:
        _print_official(report.result, request.resolution)
    else:
        _print_scores(report)
    for path in report.written:
        console.print(f"wrote {path}")


def _table(title: str, columns: tuple[str, ...], rows) -> Table:
    """A rich table: the first column left-aligned, the numbers right-aligned."""
    table = Table(title=title)
    for i, col in enumerate(columns):
        table.add_column(col, justify="left" if i == 0 else "right")
    for row in rows:
        table.add_row(*row)
    return table


def _region(r: str) -> str:
    return r.capitalize() if r != "noc" else "Noc"


def _print_official(result: dict, resolution: str) -> None:
    """``--official``: the v3 server's weighted table and bad-2 by scene."""
    names = list(result["metrics"]["all"])
    console.print(_table(f"Middlebury v3, as the server scores it: {result['pairs']} training scenes at {resolution}, "
                         "scored at full resolution, weighted", ("", *names),
                         [("nonocc" if r == "noc" else "all", *(f"{result['metrics'][r][n]:.2f}" for n in names))
                          for r in ("noc", "all")]))
    console.print("bad-2.0 nonocc by scene (weight %): " + ", ".join(
        f"{s} {m['noc']['bad-2']:.2f} ({result['weights'][s]:g})" for s, m in result["per_scene"].items()))


def _print_scores(report) -> None:
    """The benchmark's table, then what came with it: bands, interval, the risk map."""
    result, info = report.result, report.info
    regions = list(result["metrics"])
    names = list(result["metrics"][regions[0]])
    console.print(_table(f"{report.request.dataset} ({result['pairs']} pairs)", ("", *names),
                         [(_region(r), *(f"{result['metrics'][r].get(n, float('nan')):.3f}" for n in names))
                          for r in regions]))
    extra = _extras(result, info)
    if extra:
        console.print(", ".join(extra))
    if report.described:  # SGBM: the ranges it searched
        console.print(report.described)
    for region, bands in result.get("bands", {}).items():
        keys = ("share", "EPE", "bad-1", "bad-2", "bad-3")
        console.print(_table(f"by ground-truth disparity (px; {_region(region)} pixels, pooled)",
                             ("band", "share %", "EPE", "bad-1", "bad-2", "bad-3"),
                             [(band, *(f"{m[k]:.3f}" if k != "share" else f"{m[k]:.1f}" for k in keys))
                              for band, m in bands.items()]))
    if result.get("interval") is not None:
        _print_interval(result["interval"])
    if result.get("confidence") is not None:
        _print_confidence(result["confidence"], info if info else None)


def _extras(result: dict, info) -> list[str]:
    """One line of what the benchmark table does not hold: density, speed, bisection steps, phantoms, own matches."""
    extra = []
    if "density" in result:
        extra.append(f"density {result['density']:.2f} %")
    if result.get("seconds_per_pair"):
        extra.append(f"{result['seconds_per_pair']:.3f} s/pair")
    if "iterations" in result:
        it = result["iterations"]
        extra.append(f"adaptive bisection: {it['mean']:.2f} mean, {it['max']} max steps per pixel "
                     f"(tol {info.tol if info is not None else None}, {it['pixel_solves']:,} pixel solves, both stages)")
    if result.get("phantoms", {}).get("scored"):
        extra.append(f"phantom near points {result['phantoms']['share']:.3f} % (> 1.25x + 5 px beyond the nearest ground truth)")
    if "own_matches" in result:
        m = result["own_matches"]
        extra.append(f"its own matches before hole filling: {m['density']:.1f} % of the scored pixels, "
                     f"EPE {m['EPE']:.3f} px, bad-3 {m['bad-3']:.3f} % on them")
    return extra


def _print_interval(cover: dict) -> None:
    """The interval's coverage: All / Noc / by band, and the reliability over the tabulated levels."""
    rows = [(_region(r), cover[r]) for r in ("all", "noc") if r in cover]
    rows += [(f"All, {band} px", m) for band, m in cover["all"]["bands"].items()]
    console.print(_table(f"{cover['level']:g} interval ({'calibrated' if cover['calibrated'] else 'raw density'}): share "
                         "of ground truth inside, pooled over pixels",
                         ("pixels", "coverage %", "below %", "above %", "mean width px"),
                         [(label, *(f"{m[k]:.2f}" for k in ("coverage", "below", "above", "mean_width")))
                          for label, m in rows]))
    if len(cover["levels"]) > 1:
        console.print("stated level -> ground truth inside (All): " + ", ".join(
            f"{100 * r['level']:g} % -> {r['coverage']:.1f} %" for r in cover["levels"]))


def _print_confidence(conf: dict, info: Optional[dict]) -> None:
    """The risk map as a confidence: sparsification at five fractions, AUSE / AURG, calibration."""
    at = [conf["fractions"].index(f) for f in (0.0, 0.1, 0.2, 0.5, 0.9)]
    rows = [(label, *(f"{conf[name][i]:.3f}" for i in at),
             *((f"{conf['ause']:.3f}", f"{conf['aurg']:.3f}") if name == "risk" else ("", "")))
            for name, label in (("risk", "risk map"), ("oracle", "oracle"), ("random", "random"))]
    console.print(_table(f"risk map as confidence ({conf['images']} pairs; EPE after removing the riskiest pixels)",
                         ("", "0 %", "10 %", "20 %", "50 %", "90 %", "AUSE px", "AURG px"), rows))
    scale = info.risk_scale if info is not None else None
    note = "" if scale is None else (", calibrated (risk table)" if info.risk_table else
                                     f", risk_scale {scale:.3f}" if scale != 1.0 else ", uncalibrated")
    console.print(f"mean risk {conf['mean_risk_px']:.3f} px, mean |error| {conf['mean_error_px']:.3f} px{note}")
    if conf.get("reliability"):
        console.print("stated risk -> mean |error| (px, bins of the risk): " + ", ".join(
            f"{r['mean_risk']:.2f} -> {r['mean_error']:.2f} ({r['share']:.0f} %)" for r in conf["reliability"]))
    if "max_risk" in conf:
        console.print("what --max-risk T keeps: " + "; ".join(
            f"T {t}: {m['density']:.1f} % of the pixels, EPE {m['EPE']:.3f} px" for t, m in conf["max_risk"].items()))
