"""``stereorisk infer`` as one library call: :func:`run_infer` checks the request
(:func:`~stereorisk.infer.request.plan_infer`), opens the model, warns about the first pair, runs
every pair locally (:func:`~stereorisk.infer.loop.run_pairs`) or on Ray Data
(:mod:`stereorisk.infer.ray`) and returns what it did (:class:`~stereorisk.infer.report.InferReport`,
whose ``lines()`` the command prints).

While it runs it talks through a :class:`~stereorisk.reporting.Reporter` (lines worth seeing before the run ends: what
was read, what ``auto`` chose, warnings, progress); nothing here prints.
"""

from __future__ import annotations

from pathlib import Path
import numpy as np

from stereorisk.camera.doctor import first_pair_warnings
from stereorisk.errors import StereoRiskError
from stereorisk.infer.loop import run_pairs
from stereorisk.infer.outputs import ColourVideo
from stereorisk.infer.processing import InferSettings, PairProcessor, scaled_size
from stereorisk.infer.report import InferReport
from stereorisk.infer.request import InferPlan, InferRequest, first_size, plan_infer
from stereorisk.io import atomic_path, make_out_dir
from stereorisk.pairs import first_frame, read_pair
from stereorisk.reporting import Quiet, Reporter
from stereorisk.runtime.info import ModelInfo
from stereorisk.runtime.protocol import StereoModel

DEFAULT_RANGE = 192.0  # px: the colour scale and range check of a model that declares none


class InferOutputError(StereoRiskError):
    """The outputs could not be written (a file in the way, a full disk); says what to do."""


def run_infer(req: InferRequest, reporter: Reporter | None = None) -> InferReport:
    """Run ``req`` (see :class:`~stereorisk.infer.request.InferRequest`) to its end and report.

    Everything that can be refused is refused before the model loads; outputs are written
    exclusively (atomic files; without ``force`` a file that appeared meanwhile is an error), and a
    colour video is renamed into place only when complete. Raises ``StereoRiskError`` subclasses.
    """
    reporter = reporter or Quiet()
    plan = plan_infer(req)
    if plan.calibration is not None:  # what was read, so that a wrong file shows before the run
        c = plan.calibration
        reporter.info(f"calibration {plan.calib_file}: f {c.f:.1f} px, baseline {c.baseline:.4f} m, doffs {c.doffs:.2f} "
                      f"px, principal point ({c.cx:.1f}, {c.cy:.1f})"
                      + (f", for {c.size[0]}x{c.size[1]} images" if c.size else ""))
    if plan.bag is not None:
        reporter.info(f"{req.left}: {plan.bag.describe()} ({req.left_topic}, {req.right_topic}; stamps within "
                      f"{req.stamp_tolerance * 1000:g} ms)")
    if plan.out_dir is not None:
        plan.out_dir = make_out_dir(plan.out_dir)
    predictor = open_model(req, reporter)
    report = InferReport(req, len(plan.pairs), out=str(plan.out_dir) if plan.out_dir is not None else req.out,
                         provider=predictor.info.provider,
                         interval=predictor.interval if req.wants_interval else None,
                         calibrated=_risk_calibration(predictor.info))
    if req.check and plan.remote is None:
        for line in _first_pair_warnings(plan, predictor):
            reporter.warn(line)
    model_range = _model_range(predictor)
    report.color_max = req.color_max if req.color_max is not None or req.video is None else model_range
    settings = InferSettings(req.formats, swap=req.swap, scale=req.scale, max_risk=req.max_risk,
                             color_max=report.color_max, max_depth=req.max_depth,
                             max_depth_uncertainty=req.max_depth_uncertainty)
    processor = PairProcessor(predictor, settings, plan.calibration, plan.rectifier)
    if req.ray is not None:
        del predictor, processor  # the actors hold their own
        _run_ray(plan, settings, report, reporter)
    else:
        _run_local(plan, processor, report, reporter)
        report.described = predictor.describe()  # SGBM: the ranges it searched
    if plan.rectifier is not None and plan.out_dir is not None and report.failure is None:
        report.frame_note = plan.frame_note
        _write_frame_note(plan, exclusive=not (req.force or req.resume))
    return report


def open_model(req: InferRequest, reporter: Reporter) -> StereoModel:
    """The request's model with the options its formats need; a Ray run's driver opens it on the
    CPU (it only checks the model and the first pair: the actors run it where the GPUs are)."""
    from stereorisk.runtime.predict import open_predictor, running_on

    options = req.model_options()
    if req.ray is not None and options.device in ("cuda", "tensorrt"):
        options = options.with_(device="cpu")
    predictor = open_predictor(req.model, options)
    if options.device == "auto":
        reporter.info(running_on(predictor.info))
    if req.wants_interval and predictor.interval is None:
        raise StereoRiskError(f"`formats` interval: {Path(predictor.info.model).name} has no interval outputs; "
                              "re-export it with 'stereorisk export --interval 0.9' or pass its .pt checkpoint")
    return predictor


def _model_range(predictor: StereoModel) -> float:
    """The model's disparity range (px), :data:`DEFAULT_RANGE` for one that declares none."""
    return float(predictor.info.max_disp or DEFAULT_RANGE)


def _risk_calibration(info: ModelInfo) -> str:
    if info.risk_table:
        return "calibrated (expected |error|)"
    return "calibrated by one factor" if info.risk_scale != 1.0 else "uncalibrated"


def _run_local(plan: InferPlan, processor: PairProcessor, report: InferReport, reporter: Reporter) -> None:
    """Every pair through ``processor`` in this process, with a colour video when asked."""
    req = plan.request
    movie = ColourVideo(req.video, req.fps or plan.source_fps, report.color_max, exclusive=not req.force) \
        if req.video is not None else None
    bag = _bag_out(plan, processor) if req.bag_out is not None else None
    viewer = _viewer(plan, processor) if req.rerun is not None else None
    index = iter(range(len(plan.pairs)))

    def sink(pair, maps) -> None:
        written = processor.write(str(pair.left), maps, plan.targets[pair], exclusive=not (req.force or req.resume))
        if written.density is not None:
            report.densities.append(written.density)
            report.floors.append(written.floor)
        if movie is not None:
            movie.add(written.disparity)
        stamp = plan.bag.stamps[pair.key][0] if plan.bag is not None else None
        if bag is not None:
            bag.add(stamp, written.disparity, maps[1], maps[2], maps[3], maps[4])
        if viewer is not None:
            viewer.add(next(index), stamp, maps[4], written.disparity, maps[1] if req.wants_risk else None,
                       *((maps[2], maps[3]) if req.wants_interval else (None, None)))

    total = len(plan.pairs)
    try:
        report.stats = run_pairs(processor.compute, plan.pairs, sink, progress=lambda n: reporter.progress(n, total),
                                 load=plan.load, check=processor.size_check())
        if movie is not None:
            movie.close()
            movie = None
        if bag is not None:
            bag.close()
            report.bag_out, bag = (bag.path, bag.messages), None
        if viewer is not None:
            viewer.close()
            report.rerun, viewer = (viewer.path or viewer.url, viewer.frames), None
    except FileExistsError as exc:
        if "symbolic link" in str(exc.strerror):
            raise InferOutputError(f"{exc.filename}: {exc.strerror}; remove it or choose another `out`") from None
        raise InferOutputError(f"{exc.filename}: {exc.strerror}; another run writes into {plan.out_dir}: give each run "
                               "its own `out`") from None
    except OSError as exc:
        where = f" ({exc.filename})" if exc.filename else ""
        raise InferOutputError(f"cannot write to {plan.out_dir}{where}: {exc.strerror or exc}; free space or choose "
                               "another `out`") from None
    finally:
        if movie is not None:  # an error or interruption: no video that looks complete
            movie.close(ok=False)
        if bag is not None:  # nor a bag
            bag.close(ok=False)
        if viewer is not None:  # nor a recording
            viewer.close(ok=False)
    done = plan.pairs[:report.stats.frames]
    report.files = sum(len(plan.targets[p]) for p in done)
    if len(done) == 1:
        report.written = list(plan.targets[done[0]].values())


def _bag_out(plan: InferPlan, processor: PairProcessor):
    """--bag-out's writer: the topics the request's formats ask for, the model's range."""
    from stereorisk.infer.bagout import BagOut

    req = plan.request
    max_disp = _model_range(processor.predictor)
    return BagOut(req.bag_out, plan.calibration, plan.bag.frame_id, maps=req.bag_maps(), max_disp=max_disp,
                  max_depth=req.max_depth, max_uncertainty=req.max_depth_uncertainty, force=req.force, job=req.bag_job(),
                  resume=req.resume, keep=plan.bag_keep)


def _viewer(plan: InferPlan, processor: PairProcessor):
    """--rerun's recording (the calibration's camera where there is one)."""
    from stereorisk.infer.viewer import RerunLog

    req = plan.request
    max_disp = _model_range(processor.predictor)
    return RerunLog(req.rerun, plan.calibration, max_disp=max_disp, max_depth=req.max_depth, exclusive=not req.force)


def _run_ray(plan: InferPlan, settings: InferSettings, report: InferReport, reporter: Reporter) -> None:
    """The pairs through a Ray Data actor pool (the same files as a local run)."""
    from stereorisk.infer.ray import ClusterJob, bag_rows, image_rows, run_on_ray, video_rows

    req = plan.request
    if plan.bag is not None:
        rows = bag_rows(plan.bag, req.formats)
    elif plan.load is not None:
        rows = video_rows(plan.pairs, Path(req.left), Path(req.right) if req.right is not None else None, req.sbs,
                          req.formats)
    else:
        rows = image_rows(plan.remote if plan.remote is not None else plan.pairs, req.formats)
    job = ClusterJob(str(req.model) if req.model is not None else None, req.model_options(), settings, req.out,
                     req.force, plan.calibration, plan.rectifier)
    try:
        summary = run_on_ray(rows, job, address=req.ray, actors=req.ray_actors, cpus_per_actor=req.ray_cpus_per_actor,
                             resume=req.resume, progress=reporter.progress)
    except OSError as exc:
        raise InferOutputError(f"cannot write to {job.out}: {exc.strerror or exc}; free space or choose another "
                               "`out`") from None
    report.ray = summary
    if summary.failed:
        more = len(summary.failed) - 10
        report.failure = (f"{len(summary.failed)} pair(s) failed" + (f" ({more} more in the manifest)" if more > 0 else "")
                          + "; fix them and pass `resume` to write only those")


def _first_pair_warnings(plan: InferPlan, predictor: StereoModel) -> list[str]:
    """doctor's fast checks on the first pair (a video's first frame) as the model will see it
    (rectified, swapped): one line per problem with its fix (--swap, --rectify, --scale)."""
    req, pair = plan.request, plan.pairs[0]
    fits = predictor.check_size  # never decode a pair the model cannot take
    try:
        if plan.load is None:
            left, right = read_pair(pair, lambda h, w: fits(*scaled_size(h, w, req.scale)))
        else:
            w, h = first_size(plan)
            fits(*scaled_size(h, w, req.scale))
            left, right = (plan.bag.first() if plan.bag is not None
                           else first_frame(pair.left, None if req.sbs else pair.right, req.sbs))
    except StereoRiskError:
        return []  # the run itself says what is wrong with the pair, in one line
    if plan.rectifier is not None:
        left, right = plan.rectifier(left, right)
    if req.swap:
        left, right = right, left
    # the model's range at the input's resolution (SGBM fits its own to each pair unless --sgbm-range fixes it)
    fitted = predictor.info.fitted_range
    limit = float("inf") if fitted else _model_range(predictor) / req.scale
    return [f"{pair.key or pair.left.name}: {line} (`check=False` skips these checks)"
            for line in first_pair_warnings(left, right, max_disp=limit)]


def _write_frame_note(plan: InferPlan, exclusive: bool) -> None:
    """RECTIFIED.txt beside the maps: they are in the rectified left view's frame (``--rectify``)."""
    rectify, rig = plan.request.rectify, plan.rectifier.rig
    with atomic_path(plan.frame_note, exclusive=exclusive) as tmp:
        tmp.write_text(f"The maps in this folder are in the rectified left view's frame of {rectify.resolve()}:\n"
                       "raw left pixels were undistorted with K1/D1, rotated by R1 and projected with P1\n"
                       f"(P1 = {np.array2string(rig.P1.ravel(), precision=4, separator=', ')}); a pixel here is not the "
                       "same pixel of the raw image.\n")


__all__ = ["InferOutputError", "InferReport", "open_model", "run_infer"]
