"""What ``stereorisk infer`` was asked (:class:`InferRequest`, one typed value) and everything that
can be checked about it before a model loads or a file is written (:func:`plan_infer`): which
options go together, the pairs and their declared sizes, the output names, the calibration or rig.

A refused request raises a :class:`~stereorisk.errors.StereoRiskError` whose message names the
command's flags (this request mirrors them one to one) and says what to do.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from stereorisk.camera.calibration import StereoCalibration, read_calibration, ros_pair_calibration
from stereorisk.camera.rig import Rectifier
from stereorisk.camera.rigfiles import read_rig
from stereorisk.errors import StereoRiskError
from stereorisk.infer.outputs import FORMATS, GEOMETRY_FORMATS, check_targets, output_paths
from stereorisk.infer.ray.common import is_uri, require_ray
from stereorisk.pairs import Pair, PairError, declared_pair_size, find_pairs, frame_size, is_video, video_pairs
from stereorisk.pairs.rosbag import DEFAULT_TOLERANCE_S, BagPairs, bag_pairs, bag_range, is_bag
from stereorisk.runtime.options import PredictorOptions

FRAME_NOTE = "RECTIFIED.txt"  # beside --rectify's maps: which frame they are in


class InferUsageError(StereoRiskError):
    """Options of one request that do not go together, or a missing input; says which and what to do."""


@dataclass(frozen=True)
class InferRequest:
    """One ``stereorisk infer`` run; each field is the flag of the same name (see ``infer --help``).

    ``left``/``right``: files, folders, globs, videos or (with ``ray``) URIs; ``model``: a path or
    spec (None: the shipped model); ``options``: how to open it (the request's head settings are
    added by :func:`~stereorisk.infer.run.run_infer`); ``formats``: of
    :data:`~stereorisk.infer.outputs.FORMATS`. Units: px for disparities and risks, m for depths.
    """

    left: str
    right: str | None = None
    model: Path | None = None
    options: PredictorOptions = field(default_factory=PredictorOptions)
    out: str = "disparity"
    formats: tuple[str, ...] = ("png16", "color")
    color_max: float | None = None
    swap: bool = False
    scale: float = 1.0
    sbs: bool = False
    video: Path | None = None
    fps: float | None = None
    calib: Path | None = None
    rectify: Path | None = None
    max_depth: float = 100.0
    max_depth_uncertainty: float | None = None
    max_risk: float | None = None
    quantile: float | None = None
    interval: float | None = None
    sgbm_range: float | None = None
    check: bool = True
    force: bool = False
    ray: str | None = None
    ray_actors: int | None = None
    ray_cpus_per_actor: float = 1.0
    resume: bool = False
    left_topic: str | None = None
    right_topic: str | None = None
    left_info: str | None = None
    right_info: str | None = None
    stamp_tolerance: float = DEFAULT_TOLERANCE_S
    bag_out: Path | None = None
    rerun: str | None = None  # FILE.rrd, "viewer" (localhost) or a rerun+http:// URL

    @property
    def wants_interval(self) -> bool:
        return "interval" in self.formats

    @property
    def wants_risk(self) -> bool:
        return "risk" in self.formats or self.max_risk is not None

    def bag_maps(self) -> set[str]:
        """The optional topics of ``--bag-out`` (``risk``, ``interval``, ``points``) the formats ask for."""
        return {*(("risk",) if self.wants_risk else ()), *(("interval",) if self.wants_interval else ()),
                *(("points",) if "ply" in self.formats else ())}

    def bag_job(self) -> dict:
        """What a resumed ``--bag-out`` run must share with the run that began its bag."""
        return {"input": str(Path(self.left).resolve()), "topics": [self.left_topic, self.right_topic],
                "maps": sorted(self.bag_maps()), "formats": sorted(self.formats)}

    def model_options(self) -> PredictorOptions:
        """``options`` with what the request's formats and flags ask of the model."""
        return self.options.with_(max_disp=self.sgbm_range, quantile=self.quantile, risk=self.wants_risk,
                                  interval=(self.interval or "auto") if self.wants_interval else None)


@dataclass
class InferPlan:
    """A checked request: its pairs (``load`` reads a video's next frames; ``remote``: a URI run's
    ``(key, left URI, right URI)``), each pair's output paths, the output folder (None for a URI),
    the calibration for depth (and the file it came from) and the rectifier of ``--rectify``."""

    request: InferRequest
    pairs: list[Pair]
    targets: dict[Pair, dict[str, Path]]
    out_dir: Path | None
    load: Callable[[Pair], tuple[np.ndarray, np.ndarray]] | None = None
    source_fps: float = 10.0
    remote: list[tuple[str, str, str]] | None = None
    calibration: StereoCalibration | None = None
    calib_file: Path | str | None = None
    rectifier: Rectifier | None = None
    bag: BagPairs | None = None
    bag_keep: set[int] = field(default_factory=set)  # --bag-out --resume: the left stamps already in the partial bag

    @property
    def frame_note(self) -> Path:
        return (self.out_dir or Path(".")) / FRAME_NOTE


def plan_infer(req: InferRequest) -> InferPlan:
    """Check ``req`` and find its pairs, reading only headers and calibration files (seconds, no
    model, nothing written). Raises a ``StereoRiskError`` subclass on the first problem."""
    _check_options(req)
    bag = _bag(req) if is_bag(req.left) else None
    pairs, load, fps, remote = (bag.pairs, bag.load, bag.fps, None) if bag is not None else _find(req)
    keep: set[int] = set()
    if bag is not None and req.bag_out is not None and req.resume:  # continue an unfinished --bag-out run
        from stereorisk.infer.bagout import partial_done

        keep = partial_done(req.bag_out, req.bag_job())
        pairs = [p for p in pairs if bag.stamps[p.key][0] not in keep]
        if not pairs:
            raise InferUsageError(f"every pair of {req.left} is in the unfinished bag already; run without `resume` "
                                  "to write the bag again, or pass `force`")
        todo = {p.key: bag.stamps[p.key] for p in pairs}
        load = bag_range(req.left, bag.topics, todo, bag.recorded)
    out_dir = Path(req.out) if not is_uri(req.out) else None
    targets = {p: output_paths(p, out_dir or Path("."), req.formats) for p in pairs}
    if not any(is_uri(x) for x in (req.left, req.right, req.out) if x is not None):
        # --ray: its manifest decides; --resume of a --bag-out run: an unfinished pair's files are that run's
        check_targets(pairs, targets, req.force or req.ray is not None or req.resume)
    plan = InferPlan(req, pairs, targets, out_dir, load, fps, remote, bag=bag, bag_keep=keep)
    _geometry(plan)
    if load is None and remote is None:  # image files: their headers, before the model loads
        _check_declared_sizes(plan)
    inputs = {q.resolve() for p in pairs for q in (Path(p.left), Path(p.right))}
    rerun_file = Path(req.rerun) if req.rerun is not None and req.rerun.lower().endswith(".rrd") else None
    for flag, target in (("`video`", req.video), ("`rerun`", rerun_file)):
        if target is not None and target.resolve() in inputs:
            raise InferUsageError(f"{flag} {target} is one of the inputs; name it another file")
    if plan.rectifier is not None and plan.frame_note.exists() and not req.force:
        raise InferUsageError(f"{plan.frame_note} exists already (an earlier `rectify` run); pass `force` or choose "
                              "another `out`")
    return plan


def _check_options(req: InferRequest) -> None:
    """The combinations of flags refused whatever the inputs hold."""
    topics = [f for f, v in (("`left_topic`", req.left_topic), ("`right_topic`", req.right_topic),
                             ("`left_info`", req.left_info), ("`right_info`", req.right_info)) if v is not None]
    if is_bag(req.left):
        if req.left_topic is None or req.right_topic is None:
            raise InferUsageError(f"{req.left} is a ROS 2 bag: name its image topics with `left_topic` and `right_topic`")
        if req.right is not None or req.sbs:
            raise InferUsageError("a bag holds both views: pass it alone as LEFT, with `left_topic` and `right_topic`")
        if req.ray is not None and req.bag_out is not None:
            raise InferUsageError("`bag_out` writes one bag in stamp order, which a Ray run does not keep; run it "
                                  "without `ray`")
        if req.bag_out is not None:
            _check_bag_out(req)
    elif req.bag_out is not None:
        raise InferUsageError(f"`bag_out` writes the results of a ROS 2 bag, stamped as its frames; {req.left} is not a bag")
    elif topics:
        raise InferUsageError(f"{', '.join(topics)} name a ROS 2 bag's topics; LEFT {req.left} is not a bag (a folder with "
                              "metadata.yaml)")
    bad = [f for f in req.formats if f not in FORMATS]
    if bad or not req.formats:
        raise InferUsageError(f"`formats`: choose from {', '.join(FORMATS)}, got {', '.join(bad) or 'nothing'}")
    uris = [x for x in (req.left, req.right, req.out) if x is not None and is_uri(x)]
    if req.ray is None:
        if uris:
            raise InferUsageError(f"{uris[0]}: URIs (s3://, gs://, file://) are read and written by `ray` runs; add "
                                  "`ray` or pass local paths")
        if (req.resume and req.bag_out is None) or req.ray_actors is not None or req.ray_cpus_per_actor != 1.0:
            raise InferUsageError("`resume`, `ray_actors` and `ray_cpus_per_actor` go with `ray` (and `resume` with "
                                  "`bag_out`); add `ray` (a local Ray instance: `ray` local)")
        if req.resume and req.force:
            raise InferUsageError("`resume` keeps what an earlier run wrote and `force` replaces it; pass one of them")
    else:
        _check_ray(req)
    if req.rerun is not None:
        _check_rerun_file(req.rerun, req.force)
        if req.ray is not None:
            raise InferUsageError("`rerun` records the pairs in order, which a Ray run does not keep; run it without `ray`")
    if req.video is not None:
        if req.video.suffix.lower() != ".mp4":
            raise InferUsageError(f"`video` {req.video}: the colour video is written as .mp4; name it NAME.mp4")
        if req.video.exists() and not req.force:
            raise InferUsageError(f"{req.video} exists already; pass `force` to overwrite or choose another `video`")
    if req.rectify is not None:
        if req.swap:
            raise InferUsageError("`rectify` knows which camera is which from the rig: pass the left camera's views "
                                  "first, without `swap`")
        if req.calib is not None and req.calib.resolve() != req.rectify.resolve():
            raise InferUsageError(f"`rectify` {req.rectify} gives the rectified views' calibration too; drop `calib` "
                                  f"{req.calib}")
    geometry = [f for f in req.formats if f in GEOMETRY_FORMATS]
    if geometry and req.calib is None and req.rectify is None and not is_bag(req.left):
        raise InferUsageError(f"`formats` {','.join(geometry)} needs the pair's calibration: pass `calib` FILE")
    if req.calib is not None and not geometry and req.rerun is None and req.bag_out is None:
        raise InferUsageError("`calib` is used by `formats` depth and ply (and `rerun`, `bag_out`); add one of them")
    if req.interval is not None and not req.wants_interval:
        raise InferUsageError("`interval` sets the level of `formats` interval; add it (e.g. `formats` png16,interval)")
    if req.max_depth_uncertainty is not None and not (req.wants_interval and "ply" in req.formats):
        raise InferUsageError("`max_depth_uncertainty` filters a point cloud by its depth interval: add `formats` "
                              "ply,interval")


def _check_rerun_file(target: str, force: bool) -> None:
    """--rerun: NAME.rrd (new, or --force), ``viewer`` or a rerun+http:// URL."""
    if target == "viewer" or target.startswith("rerun+http://"):
        return
    if not target.lower().endswith(".rrd"):
        raise InferUsageError(f"`rerun` {target}: a Rerun recording is written as NAME.rrd (or stream to a viewer: "
                              "`rerun` alone, or `rerun` rerun+http://HOST:PORT/proxy)")
    if (Path(target).exists() or Path(target).is_symlink()) and not force:
        raise InferUsageError(f"{target} exists already; pass `force` to overwrite or choose another `rerun`")


def _check_bag_out(req: InferRequest) -> None:
    """--bag-out: a new path (or --force), never the input bag or a path inside it."""
    out, src = req.bag_out.resolve(), Path(req.left).resolve()
    if out == src or src in out.parents or out in src.parents:
        raise InferUsageError(f"`bag_out` {req.bag_out} is (or holds, or lies in) the input bag; write it elsewhere")
    if (req.bag_out.exists() or req.bag_out.is_symlink()) and not req.force:
        raise InferUsageError(f"`bag_out` {req.bag_out} exists already; pass `force` to replace it or choose another path")
    from stereorisk.infer.bagout import partial_folder

    partial = partial_folder(req.bag_out)
    if req.resume and not (partial / "bag").is_dir():
        raise InferUsageError(f"`resume`: no unfinished bag at {partial} to continue; run without `resume`")
    if partial.exists() and not (req.resume or req.force):
        raise InferUsageError(f"{partial} holds an unfinished run of `bag_out` {req.bag_out}: pass `resume` to continue "
                              "it or `force` to start over")


def _check_ray(req: InferRequest) -> None:
    """Options a --ray run cannot take; Ray itself must be installed."""
    address = req.ray
    if address not in ("local", "auto") and not address.startswith("ray://") and ":" not in address:
        hint = " (it looks like an input: put `ray` after the inputs, or write `ray` local)" if Path(address).exists() else ""
        raise InferUsageError(f"`ray` {address}: not an address{hint}; use local, auto, HOST:PORT or ray://HOST:10001")
    if req.video is not None:
        raise InferUsageError("`video` writes one file in frame order, which a Ray run does not keep; run it without `ray`")
    if req.resume and req.force:
        raise InferUsageError("`resume` keeps what an earlier run wrote and `force` replaces it; pass one of them")
    require_ray()


def _find(req: InferRequest) -> tuple[list[Pair], Callable | None, float, list | None]:
    """``(pairs, load, fps, remote)`` of the request's inputs (see :class:`InferPlan`)."""
    if req.ray is not None and (is_uri(req.left) or (req.right is not None and is_uri(req.right))):
        from stereorisk.infer.ray.store import uri_pairs

        if req.right is None or not (is_uri(req.left) and is_uri(req.right)):
            raise InferUsageError("with a URI, pass both views as URIs (two files or two folders)")
        remote = uri_pairs(req.left, req.right)
        return [Pair(Path(k), Path(k), k) for k, _, _ in remote], None, 10.0, remote  # names only: actors fetch
    if is_video(req.left):
        pairs, load, fps = video_pairs(Path(req.left), Path(req.right) if req.right is not None else None, req.sbs)
        return pairs, load, fps, None
    if req.sbs:
        raise InferUsageError("`sbs` reads a side-by-side video file")
    if req.right is None:
        raise PairError("pass the right image, folder or glob (or `sbs` for a side-by-side video)")
    pairs = find_pairs(req.left, req.right)
    if req.swap:  # RIGHT holds the true left view: a pair of two files is named after it
        pairs = [Pair(p.left, p.right, p.right.name) if p.key == p.left.name else p for p in pairs]
    return pairs, None, 10.0, None


def _bag(req: InferRequest) -> BagPairs:
    """A bag's pairs by stamp (:func:`~stereorisk.pairs.rosbag.bag_pairs`)."""
    return bag_pairs(req.left, req.left_topic, req.right_topic, tolerance_s=req.stamp_tolerance,
                     left_info=req.left_info, right_info=req.right_info)


def _geometry(plan: InferPlan) -> None:
    """The rectifier (at the first pair's size: a ZED file holds one calibration per resolution)
    and the calibration that depth and point clouds use (a rig's rectified P1/P2 with --rectify)."""
    req = plan.request
    wants_geometry = any(f in GEOMETRY_FORMATS for f in req.formats) or req.bag_out is not None
    if req.rerun is not None and plan.bag is not None and plan.bag.left_info and plan.bag.right_info:
        wants_geometry = True  # the recording's camera and depth, where the bag says them
    if req.rectify is not None:
        plan.rectifier = Rectifier(read_rig(req.rectify, size=first_size(plan)), str(req.rectify))
        if wants_geometry:
            plan.calibration, plan.calib_file = plan.rectifier.rig.rectified(str(req.rectify)), req.rectify
    elif req.calib is not None:
        plan.calibration, plan.calib_file = read_calibration(req.calib), req.calib
    elif wants_geometry and plan.bag is not None:  # the bag's own CameraInfo topics
        left, right = plan.bag.left_info, plan.bag.right_info
        if left is None or right is None:
            wants = ",".join(f for f in req.formats if f in GEOMETRY_FORMATS)
            raise InferUsageError(f"{'`formats` ' + wants if wants else '`bag_out`'}: {req.left} has no CameraInfo beside "
                                  "its image topics; name them with `left_info` and `right_info` or pass `calib` FILE")
        with np.errstate(all="ignore"):  # a zero focal length: refused as non-finite, in one line
            plan.calibration = ros_pair_calibration(left.P, left.size, right.P, right.size, left.topic, right.topic)
        plan.calib_file = f"{left.topic},{right.topic}"


def _check_declared_sizes(plan: InferPlan) -> None:
    """Every image pair's header sizes agree with each other and with the calibration / rig."""
    for pair in plan.pairs:
        try:
            h, w = declared_pair_size(pair)
            if plan.calibration is not None:
                plan.calibration.check_size(w, h, str(pair.left))
            if plan.rectifier is not None:
                plan.rectifier.check_size(w, h, str(pair.left))
        except StereoRiskError as exc:
            if "differ in size" not in str(exc):
                raise
            raise PairError(f"{pair.left.name}: {exc}") from None


def first_size(plan: InferPlan) -> tuple[int, int]:
    """``(width, height)`` px of the plan's first pair, from its headers (a video's: one view's)."""
    pair = plan.pairs[0]
    if plan.bag is not None:
        return plan.bag.size
    if plan.load is not None:
        w, h = frame_size(pair.left)
        return (w // 2, h) if plan.request.sbs else (w, h)
    h, w = declared_pair_size(pair)
    return w, h


__all__ = ["FRAME_NOTE", "InferPlan", "InferRequest", "InferUsageError", "first_size", "plan_infer"]
