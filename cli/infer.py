"""``stereorisk infer``: disparity maps for stereo pairs, files, folders, globs or videos.

The command parses its flags into one :class:`~stereorisk.infer.request.InferRequest`, runs it with
:func:`~stereorisk.infer.run.run_infer` (which checks every combination before any work) and prints
the report.
"""

from __future__ import annotations

import inspect
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from .common import FLAG, ConsoleReporter, ModelOption, UserError, command, console, err_console, gather, model_options
from .common import number_in, parse_formats, renamed

REQUIRED = inspect.Parameter.empty

PARAMETERS = (  # (parameter, annotation, default), in --help order; each is the InferRequest field of its name
    ("left", Annotated[str, typer.Argument(help="Left image, a folder of left images, a quoted glob such as 'seq/left/*.png', a video (.mp4, .avi, .mov, .mkv), or a ROS 2 bag folder (with --left-topic and --right-topic).")], REQUIRED),
    ("right", Annotated[Optional[str], typer.Argument(help="Right image / folder / glob (paired with the left by file name; globs by relative path) or video; none with --sbs.")], None),
    ("model", ModelOption, None),
    ("out", Annotated[str, typer.Option("--out", "-o", help="Output folder (with --ray also a URI: s3://, gs://, file://).")], "disparity"),
    ("format_", Annotated[list[str], typer.Option("--format", "-f", help="png16, pfm, npy, color, risk, interval, depth, ply (comma-separated or repeated; depth and ply need --calib).")], ["png16", "color"]),
    ("color_max", Annotated[Optional[float], typer.Option("--color-max", callback=number_in(1.0, 1024.0), help="Disparity (px) drawn white in color maps (default: each frame's 99th percentile, so that a few outliers cannot set the scale; with --video the model's range, for every frame).")], None),
    ("swap", Annotated[bool, typer.Option("--swap", metavar=FLAG, help="The views are swapped (stereorisk doctor says so): LEFT holds the right camera's images. The maps are the true left view's and named after it (two files: RIGHT's name; folders and globs pair by name, so the names are the same).")], False),
    ("scale", Annotated[float, typer.Option("--scale", callback=number_in(0.05, 1.0), help="Run the model on the pair downscaled by this factor (for disparities beyond its range; stereorisk doctor suggests one); maps come back at the input size in its pixels.")], 1.0),
    ("sbs", Annotated[bool, typer.Option("--sbs", metavar=FLAG, help="LEFT is one side-by-side video (left view in the left half).")], False),
    ("video", Annotated[Optional[Path], typer.Option("--video", help="Also write a colour video (.mp4) of the disparity, one colour scale for every frame (--color-max, default the model's range).")], None),
    ("fps", Annotated[Optional[float], typer.Option("--fps", callback=number_in(0.1, 1000.0), help="Frame rate of --video (default: the input video's, 10 for image sequences).")], None),
    ("calib", Annotated[Optional[Path], typer.Option("--calib", help="The pair's calibration for --format depth,ply: KITTI calib_cam_to_cam.txt (or calib/NNNNNN.txt), Middlebury calib.txt, OpenCV stereo YAML/XML (Q or P1/P2; stereorisk calibrate writes one), or the ROS CameraInfo YAMLs of both cameras as left.yaml,right.yaml.")], None),
    ("rectify", Annotated[Optional[Path], typer.Option("--rectify", help="Undistort and rectify each raw pair with this rig file (stereorisk calibrate's YAML, Kalibr's camchain.yaml or a ZED SN*.conf) before the model runs; the maps are in the rectified left view's frame, and depth / point clouds use the same file.")], None),
    ("max_depth", Annotated[float, typer.Option("--max-depth", callback=number_in(0.01, 1e5), help="Farthest point (m) kept in a point cloud (--format ply).")], 100.0),
    ("max_depth_uncertainty", Annotated[Optional[float], typer.Option("--max-depth-uncertainty", callback=number_in(0.001, 100.0), help="With --format ply,interval: drop points whose depth interval is wider than this times their depth (e.g. 0.1; flying pixels at depth edges, phantom points).")], None),
    ("max_risk", Annotated[Optional[float], typer.Option("--max-risk", callback=number_in(0.0, 1024.0), help="Sparse maps: pixels whose risk (expected |error|, px) is above this are invalid (0 in KITTI PNG, NaN in PFM/NPY); prints the density.")], None),
    ("quantile", Annotated[Optional[float], typer.Option("--quantile", callback=number_in(0.001, 0.999), help="Write the density's TAU-quantile as the disparity instead of its median (e.g. 0.9: the near side, for obstacle avoidance; an export needs it among the ends of the intervals it serves).")], None),
    ("interval", Annotated[Optional[float], typer.Option("--interval", callback=number_in(0.01, 0.99), help="Central level of --format interval (default 0.9, or the export's own; a calibrated export also serves the levels of its calibration table: 0.5, 0.6, 0.7, 0.8, 0.95, 0.99).")], None),
    ("sgbm_range", Annotated[Optional[float], typer.Option("--sgbm-range", callback=number_in(1.0, 1024.0), help="--model sgbm only: its search range, px (default: fitted to each pair's feature matches).")], None),
    ("old_max_disp", Annotated[Optional[str], typer.Option("--max-disp", hidden=True, callback=renamed("--max-disp", "--sgbm-range", "SGBM's search range"))], None),
    ("no_check", Annotated[bool, typer.Option("--no-check", metavar=FLAG, help="Skip the checks run on the first pair (swapped views, rows not rectified, disparities beyond the model's range, gray input, identical views), which warn with the fix.")], False),
    ("force", Annotated[bool, typer.Option("--force", metavar=FLAG, help="Overwrite existing output files.")], False),
    ("left_topic", Annotated[Optional[str], typer.Option("--left-topic", help="A ROS 2 bag's left image topic (sensor_msgs/Image or CompressedImage), e.g. /left/image_rect.")], None),
    ("right_topic", Annotated[Optional[str], typer.Option("--right-topic", help="A bag's right image topic; frames are paired with the left ones by header stamp.")], None),
    ("left_info", Annotated[Optional[str], typer.Option("--left-info", help="A bag's left CameraInfo topic, for depth and ply (default: .../camera_info beside the image topic, where the bag has it).")], None),
    ("right_info", Annotated[Optional[str], typer.Option("--right-info", help="A bag's right CameraInfo topic (default: beside the right image topic).")], None),
    ("stamp_tolerance", Annotated[float, typer.Option("--stamp-tolerance", callback=number_in(0.0, 1.0), help="A bag: the largest stamp difference (s) between a left and a right frame of one pair; frames farther apart are dropped and counted.")], 0.005),
    ("bag_out", Annotated[Optional[Path], typer.Option("--bag-out", help="A bag run: also write the results as a ROS 2 bag (MCAP) at this path: DisparityImage, depth (32FC1 m), risk, the depth interval's ends and PointCloud2 as --format asks, each with its left frame's stamp and frame id.")], None),
    ("rerun", Annotated[Optional[str], typer.Option("--rerun", metavar="[FILE.rrd]", help="Also log the run to Rerun (the rerun extra): the left view, disparity, risk, depth, the point cloud and the camera, on a timeline of frames (a bag's: of stamps). FILE.rrd: a recording ('rerun FILE.rrd' opens it); --rerun alone: stream to the viewer running on localhost (or --rerun rerun+http://HOST:PORT/proxy).")], None),
    ("ray", Annotated[Optional[str], typer.Option("--ray", metavar="[ADDRESS]", help="Run on Ray Data (the ray extra of the install): an actor pool of models over the pairs, the same files as a local run. ADDRESS: local (a Ray instance on this machine; the default of a bare --ray), auto (the cluster this machine belongs to) or ray://HOST:10001. LEFT, RIGHT and --out may then be URIs (s3://, gs://, file://).")], None),
    ("ray_actors", Annotated[Optional[int], typer.Option("--ray-actors", min=1, max=4096, help="--ray: actors in the pool (default: one per GPU, else the cluster's CPUs / --ray-cpus-per-actor).")], None),
    ("ray_cpus_per_actor", Annotated[float, typer.Option("--ray-cpus-per-actor", min=0.1, max=1024, help="--ray on CPUs: CPUs each actor holds (its runtime's threads).")], 1.0),
    ("resume", Annotated[bool, typer.Option("--resume", metavar=FLAG, help="--ray: continue the run whose manifest (infer-manifest.json) is in --out, skipping pairs whose outputs are complete; --bag-out: continue its unfinished bag (.OUT.partial), copying the pairs it holds.")], False),
)


def _request(format_: list[str], no_check: bool, old_max_disp: Optional[str], **fields: Any):
    """The flags as an InferRequest (the shared model options are added by the command)."""
    from stereorisk.infer.request import InferRequest

    return InferRequest(formats=tuple(parse_formats(format_)), check=not no_check, **fields)


@command()
@model_options
@gather(PARAMETERS, _request, "request")
def infer(request: Any = None, options: Any = None) -> None:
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
    from stereorisk.infer.run import run_infer
    from stereorisk.pairs import is_video
    from stereorisk.pairs.rosbag import is_bag

    request = replace(request, options=options)
    if request.right is None and not (request.sbs or is_video(request.left) or is_bag(request.left)):  # a usage error
        raise typer.BadParameter("missing: pass the right image, folder or glob (or --sbs for a side-by-side video)",
                                 param_hint="RIGHT")
    with ConsoleReporter("infer --ray" if request.ray is not None else "infer") as reporter:
        report = run_infer(request, reporter)
    for to_stderr, line in report.lines():
        (err_console if to_stderr else console).print(line)
    if report.failure is not None:
        raise UserError(report.failure)
