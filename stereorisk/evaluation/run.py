"""``stereorisk eval`` as one library call: an :class:`EvalRequest` (each field the flag of its name),
checked whole before a dataset is read or a model loads (:func:`check_eval`), run by
:func:`run_eval`, which returns an :class:`EvalReport` for the command to print.

The scores themselves are :func:`~stereorisk.evaluation.evaluate.evaluate`'s (and
:func:`~stereorisk.evaluation.evaluate.middlebury_official`'s) result; this module adds what a run
needs around them: the options' checks, the model, the plots and the JSON file.
"""

from __future__ import annotations

import contextlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stereorisk.errors import StereoRiskError
from stereorisk.reporting import Quiet, Reporter
from stereorisk.runtime.options import PredictorOptions
from stereorisk.runtime.info import ModelInfo
from stereorisk.runtime.protocol import StereoModel

DEFAULT_GT_MAX = 192.0  # px: SceneFlow's customary cut-off, the synthetic scenes' range
PASSES = ("clean", "final", "both")  # SceneFlow's rendering passes (data.sceneflow.PASS_FOLDERS)
SETTINGS_FROM_MODEL = ("arch", "preset", "head", "iters", "solver", "kernel", "sigma", "tol", "beta", "recipe", "step",
                       "provider")


class EvalUsageError(StereoRiskError):
    """Options of one ``eval`` that do not go together; says which and what to do."""


@dataclass(frozen=True)
class EvalRequest:
    """One ``stereorisk eval`` run. ``dataset``: of
    :data:`~stereorisk.evaluation.evaluate.EVAL_DATASETS`; ``root``: its folder (None for
    synthetic); ``model`` or ``predictions`` (a folder of saved maps); ``gt_max`` (px): the largest
    ground-truth disparity scored; ``size``: ``(height, width)`` px of synthetic scenes; ``plots``:
    a folder for the PNGs; ``json_out``: every number and the settings. Other fields: their flags."""

    dataset: str
    root: Path | None = None
    model: Path | None = None
    options: PredictorOptions = field(default_factory=PredictorOptions)
    predictions: Path | None = None
    split: str | None = None
    gt_max: float | None = None
    sgbm_range: float | None = None
    limit: int | None = None
    json_out: Path | None = None
    sceneflow_pass: str = "clean"
    resolution: str = "Q"
    seed: int = 2026
    size: tuple[int, int] = (256, 512)
    textures: str = "photos"
    interval: float | None = None
    plots: Path | None = None
    force: bool = False
    official: bool = False
    rectify: Path | None = None
    rerun: Path | None = None

    @property
    def cut(self) -> float:
        return self.gt_max if self.gt_max is not None else DEFAULT_GT_MAX

    def plot_paths(self) -> tuple[Path, Path] | None:
        """``(sparsification, reliability)`` PNG paths under ``plots``."""
        if self.plots is None:
            return None
        return self.plots / f"sparsification_{self.dataset}.png", self.plots / f"reliability_{self.dataset}.png"

    def is_sgbm(self) -> bool:
        return self.model is not None and str(self.model).lower() == "sgbm"


@dataclass
class EvalReport:
    """What a run scored: ``result`` (the scores as :func:`~stereorisk.evaluation.evaluate.evaluate`
    returns them), ``settings`` (what was run, as the JSON file records it), the model's
    ``info`` and ``described`` line (SGBM's ranges), and the files written."""

    request: EvalRequest
    result: dict[str, Any]
    settings: dict[str, Any]
    info: ModelInfo | None = None
    described: str = ""
    written: list[Path] = field(default_factory=list)


def check_eval(req: EvalRequest) -> None:
    """Refuse what cannot run or would overwrite, before minutes of evaluation."""
    if req.sceneflow_pass not in PASSES:
        raise EvalUsageError(f"`sceneflow_pass`: choose one of {', '.join(PASSES)}, got {req.sceneflow_pass!r}")
    if req.model is not None and req.predictions is not None:
        raise EvalUsageError("pass one of `model` (run a model) or `predictions` DIR (score saved maps), not both")
    if req.interval is not None and req.predictions is not None:
        raise EvalUsageError("`interval` scores a model's interval maps; pass `model`, not `predictions`")
    if req.json_out is not None and req.json_out.exists() and not req.force:
        raise EvalUsageError(f"`json_out` {req.json_out} exists already; pass `force` to overwrite or choose another file")
    plots = req.plot_paths()
    # never write into what this run reads (ground truth, saved maps, the model), --force or not
    read_from = [p.resolve() for p in (req.root, req.predictions, req.model) if p is not None and str(p).lower() != "sgbm"]
    for flag, target in (("`json_out`", req.json_out), *(("`plots`", p) for p in plots or ())):
        if target is not None and any(target.resolve() == r or r in target.resolve().parents for r in read_from):
            raise EvalUsageError(f"{flag} {target} lies in what this run reads ({', '.join(map(str, read_from))}); "
                                 "write it elsewhere")
    if plots is not None:
        if req.plots.exists() and not req.plots.is_dir():
            raise EvalUsageError(f"`plots` {req.plots}: exists and is not a folder; choose a folder path")
        for target in plots:
            if target.exists() and not req.force:
                raise EvalUsageError(f"{target} exists already; pass `force` to overwrite or choose another `plots` folder")
        if req.is_sgbm():
            raise EvalUsageError("`plots` draws the risk map's sparsification; `model` sgbm has no risk map")
    if req.rerun is not None:
        if req.rerun.suffix.lower() != ".rrd" or req.official:
            raise EvalUsageError(f"`rerun` {req.rerun}: a Rerun recording of the scored pairs, NAME.rrd (not with `official`)")
        if (req.rerun.exists() or req.rerun.is_symlink()) and not req.force:
            raise EvalUsageError(f"{req.rerun} exists already; pass `force` to overwrite or choose another `rerun`")
    if req.predictions is not None and not req.predictions.is_dir():
        raise EvalUsageError(f"`predictions` {req.predictions}: not a folder")
    if req.official:
        _check_official(req)


def _check_official(req: EvalRequest) -> None:
    if req.dataset != "middlebury":
        raise EvalUsageError(f"`official` scores Middlebury as its server does; eval {req.dataset} already scores as its "
                             "benchmark does" + (" (ETH3D: its two-view program's metrics)" if req.dataset == "eth3d" else ""))
    if req.root is None:
        raise EvalUsageError("eval middlebury --official needs the MiddEval3 ROOT folder")
    if req.plots is not None or req.rectify is not None:
        raise EvalUsageError("`official` writes the server's table only; drop `plots` / `rectify`")


def run_eval(req: EvalRequest, reporter: Reporter | None = None) -> EvalReport:
    """Score ``req``'s model or saved maps on its dataset; write ``--plots`` and ``--json``.
    Raises ``StereoRiskError`` subclasses (before any work where the request alone is wrong)."""
    reporter = reporter or Quiet()
    check_eval(req)
    report = _official(req, reporter) if req.official else _benchmark(req, reporter)
    _write_plots(report)
    if req.json_out is not None:
        from stereorisk.io import atomic_path

        with atomic_path(req.json_out, exclusive=not req.force) as tmp:
            tmp.write_text(json.dumps(json_safe({**report.result, "settings": report.settings}), indent=2,
                                      allow_nan=False))
        report.written.append(req.json_out)
    return report


def _open_model(req: EvalRequest, options: PredictorOptions, reporter: Reporter) -> StereoModel | None:
    if req.predictions is not None:
        return None
    from stereorisk.runtime.predict import open_predictor, running_on

    predictor = open_predictor(req.model, options)
    if options.device == "auto":
        reporter.info(running_on(predictor.info))
    return predictor


def _official(req: EvalRequest, reporter: Reporter) -> EvalReport:
    """``eval middlebury --official``: the v3 server's table."""
    from stereorisk.evaluation.evaluate import middlebury_official

    predictor = _open_model(req, req.options.with_(max_disp=req.sgbm_range), reporter)
    result = middlebury_official(req.root, req.resolution, predictor=predictor, predictions=req.predictions,
                                 limit=req.limit, progress=reporter.progress)
    settings = {"dataset": req.dataset, "root": str(req.root), "resolution": req.resolution, "official": True,
                "model": str(req.model) if req.model else None,
                "predictions": str(req.predictions) if req.predictions else None}
    return EvalReport(req, result, settings)


def _benchmark(req: EvalRequest, reporter: Reporter) -> EvalReport:
    """The dataset scored as its benchmark does (:func:`~stereorisk.evaluation.evaluate.evaluate`)."""
    from stereorisk.evaluation.evaluate import evaluate, open_dataset

    ds = open_dataset(req.dataset, req.root, split=req.split, max_disp=req.cut, resolution=req.resolution,
                      limit=req.limit, seed=req.seed, size=req.size, sceneflow_pass=req.sceneflow_pass,
                      photos=req.textures == "photos")
    if req.rectify is not None:
        ds.transform = _rectifier(req, ds, reporter)
    options = req.options.with_(risk="auto", max_disp=req.sgbm_range, interval=req.interval)
    predictor = _open_model(req, options, reporter)
    counting = contextlib.nullcontext(None)
    if predictor is not None and options.iters == "adaptive":  # the tolerance ablation's figure (PyTorch models)
        from stereorisk.nn.risk import count_iterations

        counting = count_iterations()
    viewer = _viewer(req)
    try:
        with counting as counts:
            result = evaluate(req.dataset, ds, predictor=predictor, predictions=req.predictions, limit=req.limit,
                              max_disp=req.cut, progress=reporter.progress, visit=viewer and (
                                  lambda i, s, pred: viewer.add_scored(i, s.get("name", str(i)), s["left"], pred, s["disp"])))
    except BaseException:
        if viewer is not None:
            viewer.close(ok=False)
        raise
    if counts is not None and counts.pixels:
        result["iterations"] = {"mean": counts.mean, "max": counts.max, "pixel_solves": counts.pixels}
    report = EvalReport(req, result, _settings(req))
    if viewer is not None:
        viewer.close()
        report.written.append(req.rerun)
    if predictor is not None:
        report.info = predictor.info
        report.settings.update({k: getattr(predictor.info, k) for k in SETTINGS_FROM_MODEL})
        report.described = predictor.describe()
        if report.described:  # SGBM: the ranges it searched
            result["sgbm_ranges"] = list(predictor.ranges)
    if req.plots is not None and result.get("confidence") is None and result.get("interval") is None:
        raise EvalUsageError("`plots`: no risk map or interval came with the predictions (use a .pt checkpoint, a model "
                             "exported with `risk` or `interval`, or NAME_risk.pfm files beside `predictions`)")
    return report


def _viewer(req: EvalRequest):
    """``--rerun``'s recording of the scored pairs, or None."""
    if req.rerun is None:
        return None
    from stereorisk.infer.viewer import RerunLog

    return RerunLog(req.rerun, None, max_disp=req.cut, exclusive=not req.force)


def _settings(req: EvalRequest) -> dict[str, Any]:
    """What was run, as the JSON file records it."""
    settings = {"dataset": req.dataset, "root": str(req.root) if req.root else None, "split": req.split,
                "max_disp": req.cut, "rectify": str(req.rectify) if req.rectify else None,
                "model": str(req.model) if req.model else None,
                "predictions": str(req.predictions) if req.predictions else None}
    if req.dataset in ("synthetic", "photopairs"):
        settings.update({"seed": req.seed, "size": f"{req.size[0]}x{req.size[1]}",
                         **({"textures": req.textures} if req.dataset == "synthetic" else {})})
    if req.dataset == "sceneflow":
        settings["pass"] = req.sceneflow_pass
    return settings


def _rectifier(req: EvalRequest, ds, reporter: Reporter):
    """``eval --rectify``: the transform that rectifies each raw pair of a folder with the rig file."""
    from stereorisk.camera.rig import Rectifier
    from stereorisk.camera.rigfiles import read_rig

    if req.dataset != "folder":
        raise EvalUsageError(f"`rectify` is for eval folder (raw views of your rig); {req.dataset}'s pairs are rectified "
                             "already")
    if req.predictions is not None:
        raise EvalUsageError("`rectify` rectifies the views a model runs on; `predictions` are maps made already: rectify "
                             "when you make them (infer --rectify)")
    if len(ds) == 0:
        raise EvalUsageError(f"no pairs in {ds.root}")
    h, w = ds.declared_size(0)  # a ZED file holds one calibration per resolution
    rectifier = Rectifier(read_rig(req.rectify, size=(w, h)), str(req.rectify))
    reporter.info(f"rectifying each pair with {req.rectify}: maps in the rectified left view's frame, as ROOT/disp must be")
    return rectifier.sample


def _write_plots(report: EvalReport) -> None:
    """``--plots``: the risk map's sparsification curves and the reliability diagram."""
    req, paths = report.request, report.request.plot_paths()
    if paths is None:
        return
    from stereorisk.evaluation.confidence import plot_reliability, plot_sparsification

    conf, cover = report.result.get("confidence"), report.result.get("interval")
    req.plots.mkdir(parents=True, exist_ok=True)
    if conf is not None:
        plot_sparsification(conf, paths[0], f"{req.dataset}: sparsification of the risk map", exclusive=not req.force)
        report.written.append(paths[0])
    plot_reliability(cover["levels"] if cover else None, conf.get("reliability") if conf else None, paths[1],
                     f"{req.dataset}: reliability ({report.result['pairs']} pairs)", exclusive=not req.force)
    report.written.append(paths[1])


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


__all__ = ["EvalReport", "EvalRequest", "EvalUsageError", "check_eval", "json_safe", "run_eval"]
