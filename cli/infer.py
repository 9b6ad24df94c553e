"""``stereorisk infer``: disparity maps for stereo pairs, files, folders or globs."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import numpy as np
import typer


from stereorisk.errors import StereoRiskError

from .common import FLAG, number_in, UserError, command, console, err_console, load_predictor, make_out_dir, parse_formats
from .common import ModelOption, model_options, renamed


@command()
@model_options
def infer(
    left: str = typer.Argument(..., help="Left image, a folder of left images, a quoted glob such as 'seq/left/*.png', or a video (.mp4, .avi, .mov, .mkv)."),
    right: Optional[str] = typer.Argument(None, help="Right image / folder / glob (paired with the left by file name; globs by relative path) or video; none with --sbs."),
    model: ModelOption = None,
    out: str = typer.Option("disparity", "--out", "-o", help="Output folder (with --ray also a URI: s3://, gs://, file://)."),
    format_: list[str] = typer.Option(["png16", "color"], "--format", "-f", help="png16, pfm, npy, color, risk, interval, depth, ply (comma-separated or repeated; depth and ply need --calib)."),
    color_max: Optional[float] = typer.Option(None, "--color-max", callback=number_in(1.0, 1024.0), help="Disparity (px) drawn white in color maps (default: each frame's 99th percentile, so that a few outliers cannot set the scale; with --video the model's range, for every frame)."),
    swap: bool = typer.Option(False, "--swap", metavar=FLAG, help="The views are swapped (stereorisk doctor says so): LEFT holds the right camera's images. The maps are the true left view's and named after it (two files: RIGHT's name; folders and globs pair by name, so the names are the same)."),
    scale: float = typer.Option(1.0, "--scale", callback=number_in(0.05, 1.0), help="Run the model on the pair downscaled by this factor (for disparities beyond its range; stereorisk doctor suggests one); maps come back at the input size in its pixels."),
    sbs: bool = typer.Option(False, "--sbs", metavar=FLAG, help="LEFT is one side-by-side video (left view in the left half)."),
    video: Optional[Path] = typer.Option(None, "--video", help="Also write a colour video (.mp4) of the disparity, one colour scale for every frame (--color-max, default the model's range)."),
    fps: Optional[float] = typer.Option(None, "--fps", callback=number_in(0.1, 1000.0), help="Frame rate of --video (default: the input video's, 10 for image sequences)."),
    calib: Optional[Path] = typer.Option(None, "--calib", help="The pair's calibration for --format depth,ply: KITTI calib_cam_to_cam.txt (or calib/NNNNNN.txt), Middlebury calib.txt, OpenCV stereo YAML/XML (Q or P1/P2; stereorisk calibrate writes one), or the ROS CameraInfo YAMLs of both cameras as left.yaml,right.yaml."),
    rectify: Optional[Path] = typer.Option(None, "--rectify", help="Undistort and rectify each raw pair with this rig file (stereorisk calibrate's YAML, Kalibr's camchain.yaml or a ZED SN*.conf) before the model runs; the maps are in the rectified left view's frame, and depth / point clouds use the same file."),
    max_depth: float = typer.Option(100.0, "--max-depth", callback=number_in(0.01, 1e5), help="Farthest point (m) kept in a point cloud (--format ply)."),
    max_depth_uncertainty: Optional[float] = typer.Option(None, "--max-depth-uncertainty", callback=number_in(0.001, 100.0), help="With --format ply,interval: drop points whose depth interval is wider than this times their depth (e.g. 0.1; flying pixels at depth edges, phantom points)."),
    max_risk: Optional[float] = typer.Option(None, "--max-risk", callback=number_in(0.0, 1024.0), help="Sparse maps: pixels whose risk (expected |error|, px) is above this are invalid (0 in KITTI PNG, NaN in PFM/NPY); prints the density."),
    quantile: Optional[float] = typer.Option(None, "--quantile", callback=number_in(0.001, 0.999), help="Write the density's TAU-quantile as the disparity instead of its median (e.g. 0.9: the near side, for obstacle avoidance; an export needs it among the ends of the intervals it serves)."),
    interval: Optional[float] = typer.Option(None, "--interval", callback=number_in(0.01, 0.99), help="Central level of --format interval (default 0.9, or the export's own; a calibrated export also serves the levels of its calibration table: 0.5, 0.6, 0.7, 0.8, 0.95, 0.99)."),
    sgbm_range: Optional[float] = typer.Option(None, "--sgbm-range", callback=number_in(1.0, 1024.0), help="--model sgbm only: its search range, px (default: fitted to each pair's feature matches)."),
    old_max_disp: Optional[str] = typer.Option(None, "--max-disp", hidden=True, callback=renamed("--max-disp", "--sgbm-range", "SGBM's search range")),
    no_check: bool = typer.Option(False, "--no-check", metavar=FLAG, help="Skip the checks run on the first pair (swapped views, rows not rectified, disparities beyond the model's range, gray input, identical views), which warn with the fix."),
    force: bool = typer.Option(False, "--force", metavar=FLAG, help="Overwrite existing output files."),
    ray: Optional[str] = typer.Option(None, "--ray", metavar="[ADDRESS]", help="Run on Ray Data (the ray extra of the install): an actor pool of models over the pairs, the same files as a local run. ADDRESS: local (a Ray instance on this machine; the default of a bare --ray), auto (the cluster this machine belongs to) or ray://HOST:10001. LEFT, RIGHT and --out may then be URIs (s3://, gs://, file://)."),
    ray_actors: Optional[int] = typer.Option(None, "--ray-actors", min=1, max=4096, help="--ray: actors in the pool (default: one per GPU, else the cluster's CPUs / --ray-cpus-per-actor)."),
    ray_cpus_per_actor: float = typer.Option(1.0, "--ray-cpus-per-actor", min=0.1, max=1024, help="--ray on CPUs: CPUs each actor holds (its runtime's threads)."),
    resume: bool = typer.Option(False, "--resume", metavar=FLAG, help="--ray: continue the run whose manifest (infer-manifest.json) is in --out, skipping pairs whose outputs are complete."),
    options: Any = None,  # the shared model options (model_options)
) -> None:
    """Predict disparity maps for one stereo pair or many (folders or globs matched by file name).

    Outputs per pair (names from the left image): NAME_disp.png (KITTI 16-bit, disparity * 256),
    NAME_disp.pfm, NAME_disp.npy (float32 px), NAME_color.png (KITTI devkit colours), with --calib
    NAME_depth.pfm (metres, NaN where none) and NAME_depth.png (16-bit millimetres, 0 where none)
    for depth and NAME.ply (binary coloured point cloud in metres, camera frame x right, y down, z
    forward; depth = f * baseline / (disparity + doffs)) for ply, NAME_risk.pfm
    and NAME_risk_color.png (risk: each pixel's minimum L1 risk in px, the expected absolute error
    under the network's own distribution, scaled by the model's calibration; needs a .pt checkpoint
    or a model exported with --risk). --max-risk T keeps only pixels with risk <= T px.
    NAME_lower.pfm and NAME_upper.pfm (interval: the ends of the density's central interval,
    --interval 0.9: its 5 % and 95 % quantiles, px; a .pt checkpoint or an export --interval);
    with depth too NAME_depth_lower.pfm / NAME_depth_upper.pfm (the depth interval, m), with ply a
    per-point uncertainty (its width, m).

    Examples:

      stereorisk infer samples/synthetic/left/0007_000000.png samples/synthetic/right/0007_000000.png

      stereorisk infer seq/left seq/right --model model.onnx --format png16,pfm --out seq/disp

      stereorisk infer left.png right.png --format png16,risk --max-risk 3

      stereorisk infer left.png right.png --model acvnet:sceneflow.ckpt --head risk

      stereorisk infer left.png right.png --model model.pt --format pfm,interval --interval 0.9

      stereorisk infer left.png right.png --calib calib_cam_to_cam.txt --format depth,ply --max-depth 80
      stereorisk infer raw/left raw/right --rectify rig.yaml --format png16,depth,ply   (raw views of a rig from stereorisk calibrate)

      stereorisk infer drive.mp4 --sbs --format png16 --video drive_disp.mp4 --out drive

      stereorisk infer seq/left seq/right --out seq/disp --ray   (Ray Data on this machine; --ray auto: the cluster; --resume continues)
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from stereorisk.camera.calibration import read_calibration
    from stereorisk.camera.infer import GEOMETRY_FORMATS, Pair, check_targets, find_pairs, output_paths, run_pairs
    from stereorisk.camera.processing import InferSettings, PairProcessor

    from stereorisk.camera.video import ColourVideo, is_video, video_pairs

    formats = parse_formats(format_)
    from stereorisk.camera.ray import is_uri

    uris = [x for x in (left, right, out) if x is not None and is_uri(x)]
    if ray is None:
        if uris:
            raise UserError(f"{uris[0]}: URIs (s3://, gs://, file://) are read and written by --ray runs; add --ray or pass local paths")
        if resume or ray_actors is not None or ray_cpus_per_actor != 1.0:
            raise UserError("--resume, --ray-actors and --ray-cpus-per-actor go with --ray; add --ray (a local Ray instance: --ray local)")
    else:
        _check_ray(ray, video, resume, force)
    out_dir = Path(out) if not is_uri(out) else None
    if video is not None:
        if video.suffix.lower() != ".mp4":
            raise UserError(f"--video {video}: the colour video is written as .mp4; name it NAME.mp4")
        if video.exists() and not force:
            raise UserError(f"{video} exists already; pass --force to overwrite or choose another --video")
    wants_geometry = [f for f in formats if f in GEOMETRY_FORMATS]
    load, source_fps, remote_pairs = None, 10.0, None
    try:
        if ray is not None and (is_uri(left) or (right is not None and is_uri(right))):
            from stereorisk.camera.ray import uri_pairs

            if right is None or not (is_uri(left) and is_uri(right)):
                raise UserError("with a URI, pass both views as URIs (two files or two folders)")
            remote_pairs = uri_pairs(left, right)
            pairs = [Pair(Path(k), Path(k), k) for k, _, _ in remote_pairs]  # for the names only: the actors fetch the files
        elif is_video(left):
            pairs, load, source_fps = video_pairs(Path(left), Path(right) if right is not None else None, sbs)
        elif sbs:
            raise UserError("--sbs reads a side-by-side video file")
        elif right is None:  # a usage error (exit 2), like any missing argument
            raise typer.BadParameter("missing: pass the right image, folder or glob (or --sbs for a side-by-side video)",
                                     param_hint="RIGHT")
        else:
            pairs = find_pairs(left, right)
            if swap:  # RIGHT holds the true left view: a pair of two files is named after it
                pairs = [Pair(p.left, p.right, p.right.name) if p.key == p.left.name else p for p in pairs]
        targets = {p: output_paths(p, out_dir or Path("."), formats) for p in pairs}
        if not uris:  # --ray: the run checks existing outputs itself (its manifest knows what --resume may keep)
            check_targets(pairs, targets, force or ray is not None)
    except StereoRiskError as exc:  # PairError, VideoError
        raise UserError(str(exc)) from None
    rectifier = None
    if rectify is not None:
        from stereorisk.camera.rig import Rectifier, read_rig

        if swap:
            raise UserError("--rectify knows which camera is which from the rig: pass the left camera's views first, "
                            "without --swap")
        if calib is not None and calib.resolve() != rectify.resolve():
            raise UserError(f"--rectify {rectify} gives the rectified views' calibration too; drop --calib {calib}")
        # at the first pair's size (a ZED file holds one calibration per resolution)
        rectifier = Rectifier(read_rig(rectify, size=_first_size(pairs[0], load is not None, sbs)), str(rectify))
    if wants_geometry and calib is None and rectifier is None:
        raise UserError(f"--format {','.join(wants_geometry)} needs the pair's calibration: pass --calib FILE")
    if calib is not None and not wants_geometry:
        raise UserError("--calib is used by --format depth and ply; add one of them")
    if rectifier is not None:  # depth from the rectified views' P1/P2
        calibration = rectifier.rig.rectified(str(rectify)) if wants_geometry else None
        calib = rectify if wants_geometry else None
    else:
        calibration = read_calibration(calib) if calib is not None else None
    if calibration is not None:  # what was read, so a wrong file shows before the run, not in the depth
        console.print(f"calibration {calib}: f {calibration.f:.1f} px, baseline {calibration.baseline:.4f} m, "
                      f"doffs {calibration.doffs:.2f} px, principal point ({calibration.cx:.1f}, {calibration.cy:.1f})"
                      + (f", for {calibration.size[0]}x{calibration.size[1]} images" if calibration.size else ""))
    if load is None and remote_pairs is None:  # image files: what their headers say is checked before the model loads (seconds)
        from stereorisk.camera.infer import declared_pair_size

        try:
            for pair in pairs:
                h, w = declared_pair_size(pair)
                if calibration is not None:
                    calibration.check_size(w, h, str(pair.left))
                if rectifier is not None:
                    rectifier.check_size(w, h, str(pair.left))
        except StereoRiskError as exc:  # ImageReadError, CalibrationError, RigError, sizes that differ
            raise UserError(f"{pair.left.name}: {exc}" if "differ in size" in str(exc) else str(exc)) from None
    if interval is not None and "interval" not in formats:
        raise UserError("--interval sets the level of --format interval; add it (e.g. --format png16,interval)")
    wants_interval = "interval" in formats
    if max_depth_uncertainty is not None and not (wants_interval and "ply" in formats):
        raise UserError("--max-depth-uncertainty filters a point cloud by its depth interval: add --format ply,interval")
    if out_dir is not None:
        out_dir = make_out_dir(out_dir)
    frame_note = (out_dir or Path(".")) / "RECTIFIED.txt"  # says which frame the maps are in (--rectify)
    if rectifier is not None and frame_note.exists() and not force:
        raise UserError(f"{frame_note} exists already (an earlier --rectify run); pass --force or choose another --out")
    needs_risk = "risk" in formats or max_risk is not None
    options = options.with_(max_disp=sgbm_range, quantile=quantile, risk=needs_risk,
                            interval=(interval or "auto") if wants_interval else None)
    # --ray: this process only checks the model and the first pair; the actors run it where the GPUs are
    predictor = load_predictor(model, options.with_(device="cpu") if ray is not None and options.device in ("cuda", "tensorrt") else options)
    if wants_interval and predictor.interval is None:
        raise UserError(f"--format interval: {Path(str(predictor.info.get('model'))).name} has no interval outputs; re-export "
                        "it with 'stereorisk export --interval 0.9' or pass its .pt checkpoint")
    provider = predictor.info.get("provider", "?")
    if not no_check and remote_pairs is None:  # the first pair (a video's first frame), as the model will see it
        _warn_first_pair(pairs[0], predictor, rectifier, swap, scale, sbs if load is not None else None)
    densities: list[float] = []
    floors: list[float] = []  # each pair's lowest risk (px): what --max-risk below it cannot keep

    fixed_max = color_max if color_max is not None or video is None else float(predictor.info.get("max_disp") or 192.0)
    if video is not None:
        inputs = {q.resolve() for p in pairs for q in (Path(p.left), Path(p.right))}
        if video.resolve() in inputs:
            raise UserError(f"--video {video} is one of the inputs; name the colour video another file")
    settings = InferSettings(tuple(formats), swap=swap, scale=scale, max_risk=max_risk, color_max=fixed_max,
                             max_depth=max_depth, max_depth_uncertainty=max_depth_uncertainty)
    processor = PairProcessor(predictor, settings, calibration, rectifier)
    if ray is not None:
        from stereorisk.camera.ray import ClusterJob, image_rows, video_rows

        if load is not None:
            rows = video_rows(pairs, Path(left), Path(right) if right is not None else None, sbs, formats)
        else:
            rows = image_rows(remote_pairs if remote_pairs is not None else pairs, formats)
        del predictor, processor  # the actors hold their own
        job = ClusterJob(str(model) if model is not None else None, options.as_dict(),
                         settings, out, force, calibration, rectifier)
        _run_on_ray(rows, job, ray, ray_actors, ray_cpus_per_actor, resume)
        if rectifier is not None and out_dir is not None:
            _write_frame_note(frame_note, rectify, rectifier.rig, force or resume)
        return
    movie = ColourVideo(video, fps or source_fps, fixed_max, exclusive=not force) if video is not None else None

    def sink(pair, maps) -> None:
        # exclusive unless --force: a file another run created meanwhile is an error
        written = processor.write(str(pair.left), maps, targets[pair], exclusive=not force)
        if written.density is not None:
            densities.append(written.density)
            floors.append(written.floor)
        if movie is not None:
            movie.add(written.disparity)

    columns = (TextColumn("infer"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    try:
        with Progress(*columns, console=err_console, transient=True, disable=len(pairs) < 2) as bar:
            task = bar.add_task("infer", total=len(pairs))
            stats = run_pairs(processor.compute, pairs, sink,
                              progress=lambda n: bar.update(task, completed=n), load=load, check=processor.size_check())
        if movie is not None:
            movie.close()
            movie = None
    except FileExistsError as exc:
        if "symbolic link" in str(exc.strerror):
            raise UserError(f"{exc.filename}: {exc.strerror}; remove it or choose another --out") from None
        raise UserError(f"{exc.filename}: {exc.strerror}; another run writes into {out_dir}: give each run its own --out") from None
    except OSError as exc:
        where = f" ({exc.filename})" if exc.filename else ""
        raise UserError(f"cannot write to {out_dir}{where}: {exc.strerror or exc}; free space or choose another --out") from None
    finally:
        if movie is not None:  # an error or interruption: no video that looks complete
            movie.close(ok=False)
    done = pairs[:stats.frames]  # fewer than listed when a video held fewer frames than it declared
    if len(done) < len(pairs):
        err_console.print(f"note: {left} declares {len(pairs)} frames and holds {len(done)}; all {len(done)} were written")
    if video is not None:
        console.print(f"wrote {video} ({len(done)} frames, colour scale 0-{fixed_max:g} px)")
    if "color" in formats:
        console.print("colour maps: 0-" + (f"{fixed_max:g} px (--color-max)" if color_max is not None else
                                           f"{fixed_max:g} px (the model's range)" if fixed_max is not None else
                                           "each frame's 99th-percentile disparity (--color-max fixes one scale)"))
    if rectifier is not None:
        _write_frame_note(frame_note, rectify, rectifier.rig, force)
    if len(done) == 1:
        for path in targets[done[0]].values():
            console.print(f"wrote {path}")
    else:
        console.print(f"wrote {sum(len(targets[p]) for p in done)} files to {out_dir}")
    if densities:
        calibrated = ("calibrated (expected |error|)" if predictor.info.get("risk_table") else
                      "calibrated by one factor" if predictor.info.get("risk_scale", 1.0) != 1.0 else "uncalibrated")
        mean_density = sum(densities) / len(densities)
        console.print(f"density {mean_density:.1f} % (pixels with risk <= {max_risk:g} px, {calibrated} risk)"
                      + (f"; per pair {min(densities):.1f}-{max(densities):.1f} %" if len(densities) > 1 else ""))
        if mean_density < 5.0:
            err_console.print(f"warning: --max-risk {max_risk:g} keeps {mean_density:.1f} % of the pixels; this model's risk "
                              f"is at least {min(floors):.2f} px here: pass a larger --max-risk"
                              + ("" if predictor.info.get("risk_table") else
                                 ", or a model calibrated with 'stereorisk export --risk --calibrate-risk 64'"))
    if quantile is not None:
        console.print(f"disparity: the density's {quantile:g}-quantile (not its median)")
    if wants_interval:
        console.print(f"interval: the density's central {predictor.interval:g} (quantiles {0.5 * (1 - predictor.interval):g}"
                      f"-{0.5 * (1 + predictor.interval):g}), raw")
    console.print(f"{stats.frames} frame(s), {stats.ms_per_frame:.0f} ms/frame, {provider}")
    if predictor.describe():  # SGBM: the range it searched
        console.print(predictor.describe())


def _write_frame_note(frame_note: Path, rectify: Path, rig, force: bool) -> None:
    """RECTIFIED.txt beside the maps: they are in the rectified left view's frame (``--rectify``)."""
    from stereorisk.io import atomic_path

    with atomic_path(frame_note, exclusive=not force) as tmp:
        tmp.write_text(f"The maps in this folder are in the rectified left view's frame of {rectify.resolve()}:\n"
                       "raw left pixels were undistorted with K1/D1, rotated by R1 and projected with P1\n"
                       f"(P1 = {np.array2string(rig.P1.ravel(), precision=4, separator=', ')}); a pixel here is not the "
                       "same pixel of the raw image.\n")
    console.print(f"the maps are in the rectified left view's frame ({rectify}: R1, P1), not the raw image's; "
                  f"wrote {frame_note}")


def _check_ray(address: str, video: Optional[Path], resume: bool, force: bool) -> None:
    """Options a --ray run cannot take, refused before anything is read; Ray itself must be installed."""
    from stereorisk.camera.ray import ClusterError, require_ray

    if address not in ("local", "auto") and not address.startswith("ray://") and ":" not in address:
        hint = " (it looks like an input: put --ray after the inputs, or write --ray local)" if Path(address).exists() else ""
        raise UserError(f"--ray {address}: not an address{hint}; use local, auto, HOST:PORT or ray://HOST:10001")
    if video is not None:
        raise UserError("--video writes one file in frame order, which a Ray run does not keep; run it without --ray")
    if resume and force:
        raise UserError("--resume keeps what an earlier run wrote and --force replaces it; pass one of them")
    try:
        require_ray()
    except ClusterError as exc:
        raise UserError(str(exc)) from None


def _run_on_ray(rows: list[dict], job, address: str, actors: Optional[int], cpus_per_actor: float, resume: bool) -> None:
    """A --ray run with a progress bar fed from the cluster, then its summary (done / skipped /
    failed pairs, frames per second overall and per actor); exit 1 when a pair failed."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from stereorisk.camera.ray import MANIFEST, ClusterError, Store, run_on_ray

    columns = (TextColumn("infer --ray"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    try:
        with Progress(*columns, console=err_console, transient=True) as bar:
            task = bar.add_task("infer", total=None)
            summary = run_on_ray(rows, job, address=address, actors=actors, cpus_per_actor=cpus_per_actor, resume=resume,
                                 progress=lambda n, total: bar.update(task, completed=n, total=total))
    except ClusterError as exc:
        raise UserError(str(exc)) from None
    except OSError as exc:
        raise UserError(f"cannot write to {job.out}: {exc.strerror or exc}; free space or choose another --out") from None
    console.print(f"{summary.total} pair(s): {summary.done} done, {summary.skipped} skipped (complete before this run), "
                  f"{len(summary.failed)} failed" + (f", {summary.absent} frame(s) the video declared and did not hold"
                                                      if summary.absent else ""))
    if summary.done:
        console.print(f"{summary.fps:.2f} pairs/s overall on {summary.resources} ({summary.wall_s:.1f} s"
                      + (f"; {summary.steady_fps:.2f} pairs/s from the first pair's compute to the last write)"
                         if summary.steady_fps else ")"))
        for name, (n, seconds) in sorted(summary.actors.items()):
            if n:
                console.print(f"  actor {name}: {n} pair(s), {n / seconds if seconds > 0 else 0:.2f} pairs/s in the model")
    console.print(f"outputs in {job.out}; manifest {Store(job.out).path(MANIFEST)}")
    if summary.failed:
        for key, reason in list(summary.failed.items())[:10]:
            err_console.print(f"failed: {key}: {reason}")
        more = len(summary.failed) - 10
        raise UserError(f"{len(summary.failed)} pair(s) failed" + (f" ({more} more in the manifest)" if more > 0 else "")
                        + "; fix them and pass --resume to write only those")


def _warn_first_pair(pair, predictor, rectifier, swap: bool, scale: float, sbs: Optional[bool] = None) -> None:
    """doctor's fast checks on a run's first pair, one warning line per problem with its fix (--swap,
    --rectify, --scale); the run goes on. ``sbs``: None for image files, else the pair is a video's
    (one side-by-side file when True), whose first frame is read by readers of its own."""
    from stereorisk.camera.doctor import first_pair_warnings
    from stereorisk.camera.infer import read_pair, scaled_size
    from stereorisk.camera.video import first_frame

    fits = predictor.check_size  # never decode a pair the model cannot take
    try:
        if sbs is None:
            left, right = read_pair(pair, lambda h, w: fits(*scaled_size(h, w, scale)))
        else:
            w, h = _first_size(pair, True, sbs)
            fits(*scaled_size(h, w, scale))
            left, right = first_frame(pair.left, None if sbs else pair.right, sbs)
    except StereoRiskError:
        return  # the run itself says what is wrong with the pair, in one line
    if rectifier is not None:
        left, right = rectifier(left, right)
    if swap:
        left, right = right, left
    # the model's range at the input's resolution (SGBM fits its own to each pair unless --sgbm-range fixes it)
    fitted = predictor.info.get("fitted_range", False)
    limit = float("inf") if fitted else float(predictor.info.get("max_disp") or 192.0) / scale
    for line in first_pair_warnings(left, right, max_disp=limit):
        err_console.print(f"warning: {pair.key or pair.left.name}: {line} (--no-check skips these checks)")


def _first_size(pair, is_video: bool, sbs: bool) -> tuple[int, int]:
    """``(width, height)`` px of a run's first pair, from its headers (a video's: one view's)."""
    from stereorisk.camera.infer import declared_pair_size
    from stereorisk.camera.video import frame_size

    if is_video:
        w, h = frame_size(pair.left)
        return (w // 2, h) if sbs else (w, h)
    h, w = declared_pair_size(pair)
    return w, h
