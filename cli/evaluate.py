"""``stereorisk eval``: benchmark metrics, computed as each benchmark computes them."""

from __future__ import annotations

from pathlib import Path
import math
from typing import Any, Optional

import typer
from rich.table import Table

from stereorisk.evaluation.evaluate import EVAL_DATASETS

from stereorisk.errors import StereoRiskError, one_line

from .common import FLAG, MAX_GENERATED_PIXELS, number_in, UserError, choice, command, console, err_console, load_predictor, parse_size
from .common import ModelOption, model_options, renamed


def json_safe(obj: Any) -> Any:
    """``obj`` with every non-finite float as None: strict JSON has no NaN (a metric over no pixels)."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):  # numpy scalars
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _official(dataset: str, root: Optional[Path], resolution: str, model: Optional[Path], predictions: Optional[Path],
              limit: Optional[int], json_out: Optional[Path], force: bool, plots: Optional[Path], rectify: Optional[Path],
              options) -> None:
    """``eval middlebury --official``: the v3 server's table (stereorisk.evaluation.evaluate.middlebury_official)."""
    import json

    from rich.progress import Progress

    from stereorisk.evaluation.evaluate import middlebury_official
    from stereorisk.io import atomic_path

    if dataset != "middlebury":
        raise UserError(f"--official scores Middlebury as its server does; eval {dataset} already scores as its benchmark does"
                        + (" (ETH3D: its two-view program's metrics)" if dataset == "eth3d" else ""))
    if root is None:
        raise UserError("eval middlebury --official needs the MiddEval3 ROOT folder")
    if plots is not None or rectify is not None:
        raise UserError("--official writes the server's table only; drop --plots / --rectify")
    if model is not None and predictions is not None:
        raise UserError("pass one of --model (run a model) or --predictions DIR (score saved maps), not both")
    try:
        predictor = load_predictor(model, options) if predictions is None else None
        with Progress(console=err_console, transient=True) as bar:
            task = bar.add_task("eval middlebury --official", total=None)
            result = middlebury_official(root, resolution, predictor=predictor, predictions=predictions, limit=limit,
                                         progress=lambda i, n: bar.update(task, completed=i, total=n))
    except StereoRiskError as exc:  # said before the table, in one line
        raise UserError(one_line(exc, limit=2000)) from None
    names = list(result["metrics"]["all"])
    table = Table(title=f"Middlebury v3, as the server scores it: {result['pairs']} training scenes at {resolution}, "
                        "scored at full resolution, weighted")
    table.add_column("")
    for n in names:
        table.add_column(n, justify="right")
    for r in ("noc", "all"):
        table.add_row("nonocc" if r == "noc" else "all", *(f"{result['metrics'][r][n]:.2f}" for n in names))
    console.print(table)
    console.print("bad-2.0 nonocc by scene (weight %): " + ", ".join(
        f"{s} {m['noc']['bad-2']:.2f} ({result['weights'][s]:g})" for s, m in result["per_scene"].items()))
    if json_out is not None:
        settings = {"dataset": dataset, "root": str(root), "resolution": resolution, "official": True,
                    "model": str(model) if model else None, "predictions": str(predictions) if predictions else None}
        with atomic_path(json_out, exclusive=not force) as tmp:
            tmp.write_text(json.dumps(json_safe({**result, "settings": settings}), indent=2, allow_nan=False))
        console.print(f"wrote {json_out}")


def _rectifier(rig_file: Path, dataset: str, ds, predictions: Optional[Path]):
    """``eval --rectify``: the transform that rectifies each raw pair of a folder with ``rig_file``."""
    from stereorisk.camera.rig import Rectifier, read_rig

    if dataset != "folder":
        raise UserError(f"--rectify is for eval folder (raw views of your rig); {dataset}'s pairs are rectified already")
    if predictions is not None:
        raise UserError("--rectify rectifies the views a model runs on; --predictions are maps made already: rectify "
                        "when you make them (infer --rectify)")
    if len(ds) == 0:
        raise UserError(f"no pairs in {ds.root}")
    h, w = ds.declared_size(0)  # a ZED file holds one calibration per resolution
    rectifier = Rectifier(read_rig(rig_file, size=(w, h)), str(rig_file))
    console.print(f"rectifying each pair with {rig_file}: maps in the rectified left view's frame, as ROOT/disp must be")
    return rectifier.sample


@command("eval")
@model_options
def eval_(
    dataset: str = typer.Argument(..., callback=choice(*EVAL_DATASETS), help="sceneflow | kitti15 | kitti12 | middlebury | eth3d | synthetic | photopairs (pairs made from single photographs; ROOT: a folder of more photographs) | folder (your own data: ROOT/left/NAME.png, ROOT/right/NAME.png, ROOT/disp/NAME.pfm|png|npy (float px, KITTI 16-bit or float .npy; 0, inf or NaN: no ground truth), optional ROOT/noc/NAME.png (255: visible in both views); NAME may hold sub-folders; docs/evaluation.md)"),
    root: Optional[Path] = typer.Argument(None, help="Dataset root (not used by synthetic)."),
    model: ModelOption = None,
    predictions: Optional[Path] = typer.Option(None, "--predictions", help="Score precomputed maps (NAME.png/.pfm/.npy or infer's NAME_disp.*) instead of a model."),
    split: Optional[str] = typer.Option(None, "--split", help="Dataset split (default: the one with ground truth)."),
    gt_max: Optional[float] = typer.Option(None, "--gt-max", callback=number_in(1.0, 1024.0), help="The largest ground-truth disparity scored, px (default: 192): SceneFlow's cut-off (larger ones are not scored), the synthetic scenes' range."),
    sgbm_range: Optional[float] = typer.Option(None, "--sgbm-range", callback=number_in(1.0, 1024.0), help="--model sgbm only: its search range, px (default: fitted to each pair's feature matches)."),
    old_max_disp: Optional[str] = typer.Option(None, "--max-disp", hidden=True, callback=renamed("--max-disp", "--gt-max", "the largest ground-truth disparity scored; SGBM's range: --sgbm-range")),
    limit: Optional[int] = typer.Option(None, "--limit", min=1, help="Evaluate only the first N pairs (synthetic: N scenes, default 50)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Also write every number and the settings to this JSON file."),
    pass_: str = typer.Option("clean", "--pass", help="SceneFlow: rendering pass, clean | final (motion blur, defocus, noise; what most comparisons report) | both."),
    resolution: str = typer.Option("Q", "--resolution", callback=choice("F", "H", "Q"), help="Middlebury resolution: F, H or Q."),
    seed: int = typer.Option(2026, "--seed", help="Synthetic: scene seed (held out from training seeds)."),
    size: str = typer.Option("256x512", "--size", help="Synthetic: image size HEIGHTxWIDTH."),
    textures: str = typer.Option("photos", "--textures", callback=choice("photos", "procedural"), help="Synthetic: photos (scikit-image's photographs as textures, as the model card's scenes; needs scikit-image) or procedural (no scikit-image: other scenes, other scores)."),
    interval: Optional[float] = typer.Option(None, "--interval", callback=number_in(0.01, 0.99), help="Also score the density's central interval of this level (e.g. 0.9): the share of ground truth inside it and its mean width, All / Noc / by disparity band (a .pt checkpoint, or an export serving that level); with --plots, a reliability diagram over the levels its calibration tabulates."),
    plots: Optional[Path] = typer.Option(None, "--plots", help="Write the risk map's sparsification curves and a reliability diagram (the interval's stated level against the share of ground truth inside, the risk against the error it states) as PNGs into this folder."),
    force: bool = typer.Option(False, "--force", metavar=FLAG, help="Overwrite an existing --json file (and plot)."),
    official: bool = typer.Option(False, "--official", metavar=FLAG, help="middlebury: score as the v3 server does: the maps at --resolution upsampled to full resolution by the SDK's rules and scored against ROOT/trainingF's ground truth (bad-0.5/1/2/4 with invalid pixels bad, invalid %, avgerr, rms, A50-A99, noc and all), the table's weighted average."),
    rectify: Optional[Path] = typer.Option(None, "--rectify", help="eval folder: ROOT/left and right are raw views of this rig (stereorisk calibrate's YAML, Kalibr's camchain.yaml, a ZED SN*.conf): each pair is undistorted and rectified before the model runs; ROOT/disp must be in the rectified left view's frame."),
    options: Any = None,  # the shared model options (model_options)
) -> None:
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
    import contextlib
    import json

    from rich.progress import Progress

    from stereorisk.data.sceneflow import PASS_FOLDERS
    from stereorisk.evaluation.evaluate import evaluate, open_dataset

    choice(*PASS_FOLDERS)(pass_)  # checked here, not at import: the dataset modules load OpenCV

    if model is not None and predictions is not None:
        raise UserError("pass one of --model (run a model) or --predictions DIR (score saved maps), not both")
    if json_out is not None and json_out.exists() and not force:  # checked before minutes of evaluation
        raise UserError(f"--json {json_out} exists already; pass --force to overwrite or choose another file")
    plot_path = plots / f"sparsification_{dataset}.png" if plots is not None else None
    reliability_path = plots / f"reliability_{dataset}.png" if plots is not None else None
    # never write into what this run reads (ground truth, saved maps, the model), --force or not
    read_from = [p.resolve() for p in (root, predictions, model) if p is not None and str(p).lower() != "sgbm"]
    for flag, target in (("--json", json_out), ("--plots", plot_path), ("--plots", reliability_path)):
        if target is not None and any(target.resolve() == r or r in target.resolve().parents for r in read_from):
            raise UserError(f"{flag} {target} lies in what this run reads ({', '.join(map(str, read_from))}); "
                            "write it elsewhere")
    if plot_path is not None:
        if plots.exists() and not plots.is_dir():
            raise UserError(f"--plots {plots}: exists and is not a folder; choose a folder path")
        for target in (plot_path, reliability_path):
            if target.exists() and not force:
                raise UserError(f"{target} exists already; pass --force to overwrite or choose another --plots folder")
        if model is not None and str(model).lower() == "sgbm":
            raise UserError("--plots draws the risk map's sparsification; --model sgbm has no risk map")
    if official:
        return _official(dataset, root, resolution, model, predictions, limit, json_out, force, plots, rectify,
                         options.with_(max_disp=sgbm_range))
    cut = gt_max if gt_max is not None else 192.0
    try:
        ds = open_dataset(dataset, root, split=split, max_disp=cut, resolution=resolution, limit=limit, seed=seed,
                          size=parse_size(size, "--size", MAX_GENERATED_PIXELS, min_side=16), sceneflow_pass=pass_,
                          photos=textures == "photos")
        if rectify is not None:
            ds.transform = _rectifier(rectify, dataset, ds, predictions)
        options = options.with_(risk="auto", max_disp=sgbm_range, interval=interval)
        predictor = load_predictor(model, options) if predictions is None else None
        if predictions is not None and not predictions.is_dir():
            raise UserError(f"--predictions {predictions}: not a folder")
        counting = contextlib.nullcontext(None)
        if predictor is not None and options.iters == "adaptive":  # the tolerance ablation's figure (PyTorch models)
            from stereorisk.nn.risk import count_iterations

            counting = count_iterations()
        with Progress(console=err_console, transient=True) as bar, counting as counts:
            task = bar.add_task(f"eval {dataset}", total=min(len(ds), limit) if limit else len(ds))
            result = evaluate(dataset, ds, predictor=predictor, predictions=predictions, limit=limit, max_disp=cut,
                              progress=lambda i, n: bar.update(task, completed=i))
        if counts is not None and counts.pixels:
            result["iterations"] = {"mean": counts.mean, "max": counts.max, "pixel_solves": counts.pixels}
    except StereoRiskError as exc:
        raise UserError(one_line(exc, limit=2000)) from None
    settings = {"dataset": dataset, "root": str(root) if root else None, "split": split, "max_disp": cut,
                "rectify": str(rectify) if rectify else None,
                "model": str(model) if model else None, "predictions": str(predictions) if predictions else None}
    if predictor is not None:
        settings.update({k: predictor.info.get(k) for k in ("arch", "preset", "head", "iters", "solver", "kernel", "sigma", "tol", "beta",
                                                            "recipe", "step", "provider")})
    if dataset in ("synthetic", "photopairs"):
        settings.update({"seed": seed, "size": size, **({"textures": textures} if dataset == "synthetic" else {})})
    if dataset == "sceneflow":
        settings["pass"] = pass_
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
    if "iterations" in result:
        it = result["iterations"]
        extra.append(f"adaptive bisection: {it['mean']:.2f} mean, {it['max']} max steps per pixel "
                     f"(tol {predictor.info.get('tol')}, {it['pixel_solves']:,} pixel solves, both stages)")
    if result.get("phantoms", {}).get("scored"):
        extra.append(f"phantom near points {result['phantoms']['share']:.3f} % (> 1.25x + 5 px beyond the nearest ground truth)")
    if "own_matches" in result:
        m = result["own_matches"]
        extra.append(f"its own matches before hole filling: {m['density']:.1f} % of the scored pixels, "
                     f"EPE {m['EPE']:.3f} px, bad-3 {m['bad-3']:.3f} % on them")
    if extra:
        console.print(", ".join(extra))
    if predictor is not None and predictor.describe():  # SGBM: the ranges it searched
        console.print(predictor.describe())
        result["sgbm_ranges"] = list(predictor.ranges)
    for region, bands in result.get("bands", {}).items():
        bt = Table(title=f"by ground-truth disparity (px; {region.capitalize() if region != 'noc' else 'Noc'} pixels, pooled)")
        for col in ("band", "share %", "EPE", "bad-1", "bad-2", "bad-3"):
            bt.add_column(col, justify="left" if col == "band" else "right")
        for band, m in bands.items():
            bt.add_row(band, *(f"{m[k]:.3f}" if k != "share" else f"{m[k]:.1f}" for k in ("share", "EPE", "bad-1", "bad-2", "bad-3")))
        console.print(bt)
    cover = result.get("interval")
    if cover is not None:
        it = Table(title=f"{cover['level']:g} interval ({'calibrated' if cover['calibrated'] else 'raw density'}): share of "
                         "ground truth inside, pooled over pixels")
        for col in ("pixels", "coverage %", "below %", "above %", "mean width px"):
            it.add_column(col, justify="left" if col == "pixels" else "right")
        rows = [(r.capitalize() if r != "noc" else "Noc", cover[r]) for r in ("all", "noc") if r in cover]
        rows += [(f"All, {band} px", m) for band, m in cover["all"]["bands"].items()]
        for label, m in rows:
            it.add_row(label, *(f"{m[k]:.2f}" for k in ("coverage", "below", "above", "mean_width")))
        console.print(it)
        if len(cover["levels"]) > 1:
            console.print("stated level -> ground truth inside (All): " + ", ".join(
                f"{100 * r['level']:g} % -> {r['coverage']:.1f} %" for r in cover["levels"]))
    elif interval is not None and predictions is not None:
        raise UserError("--interval scores a model's interval maps; pass --model, not --predictions")
    conf = result.get("confidence")
    if conf is not None:
        ct = Table(title=f"risk map as confidence ({conf['images']} pairs; EPE after removing the riskiest pixels)")
        for col in ("", "0 %", "10 %", "20 %", "50 %", "90 %", "AUSE px", "AURG px"):
            ct.add_column(col, justify="left" if not col else "right")
        at = [conf["fractions"].index(f) for f in (0.0, 0.1, 0.2, 0.5, 0.9)]
        for name, label in (("risk", "risk map"), ("oracle", "oracle"), ("random", "random")):
            curve = conf[name]
            ct.add_row(label, *(f"{curve[i]:.3f}" for i in at),
                       *((f"{conf['ause']:.3f}", f"{conf['aurg']:.3f}") if name == "risk" else ("", "")))
        console.print(ct)
        scale = predictor.info.get("risk_scale", 1.0) if predictor is not None else None
        note = "" if scale is None else (", calibrated (risk table)" if predictor.info.get("risk_table") else
                                         f", risk_scale {scale:.3f}" if scale != 1.0 else ", uncalibrated")
        console.print(f"mean risk {conf['mean_risk_px']:.3f} px, mean |error| {conf['mean_error_px']:.3f} px{note}")
        if conf.get("reliability"):
            console.print("stated risk -> mean |error| (px, bins of the risk): " + ", ".join(
                f"{r['mean_risk']:.2f} -> {r['mean_error']:.2f} ({r['share']:.0f} %)" for r in conf["reliability"]))
        if "max_risk" in conf:
            console.print("what --max-risk T keeps: " + "; ".join(
                f"T {t}: {m['density']:.1f} % of the pixels, EPE {m['EPE']:.3f} px" for t, m in conf["max_risk"].items()))
    elif plot_path is not None and cover is None:
        raise UserError("--plots: no risk map or interval came with the predictions (use a .pt checkpoint, a model "
                        "exported with --risk or --interval, or NAME_risk.pfm files beside --predictions)")
    if plot_path is not None:
        from stereorisk.evaluation.confidence import plot_reliability, plot_sparsification

        plots.mkdir(parents=True, exist_ok=True)
        try:
            if conf is not None:
                plot_sparsification(conf, plot_path, f"{dataset}: sparsification of the risk map", exclusive=not force)
                console.print(f"wrote {plot_path}")
            plot_reliability(cover["levels"] if cover else None, conf.get("reliability") if conf else None,
                             reliability_path, f"{dataset}: reliability ({result['pairs']} pairs)", exclusive=not force)
            console.print(f"wrote {reliability_path}")
        except StereoRiskError as exc:
            raise UserError(str(exc)) from None
    if json_out is not None:
        from stereorisk.io import atomic_path

        with atomic_path(json_out, exclusive=not force) as tmp:
            tmp.write_text(json.dumps(json_safe({**result, "settings": settings}), indent=2, allow_nan=False))
        console.print(f"wrote {json_out}")
