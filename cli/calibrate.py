"""``stereorisk calibrate``: calibrate and rectify a stereo rig from chessboard or ChArUco views."""

from __future__ import annotations

import os

from pathlib import Path
from typing import Optional

import typer
from rich.progress import Progress
from rich.table import Table

from .common import FLAG, UserError, command, console, err_console


@command()
def calibrate(
    left: str = typer.Argument(..., help="The left camera's views: a folder, a glob ('left*.png', quoted) or a video."),
    right: str = typer.Argument(..., help="The right camera's views, paired with the left ones by name (as infer pairs them), else by name with the side's word removed (left01.jpg / right01.jpg: left/right, cam0/cam1, l/r, 0/1), else in sorted order when the counts match; videos frame by frame. The pairs used are listed."),
    square: float = typer.Option(..., "--square", help="A board square's side in metres (e.g. 0.025); the baseline and T come out in metres."),
    board: str = typer.Option("9x6", "--board", help="Chessboard: inner corners COLSxROWS (a 10x7-square board is 9x6). ChArUco: squares COLSxROWS."),
    charuco: bool = typer.Option(False, "--charuco", metavar=FLAG, help="The board is a ChArUco board (cv2.aruco); needs --marker."),
    marker: Optional[float] = typer.Option(None, "--marker", help="ChArUco: the markers' side in metres (smaller than --square)."),
    dictionary: str = typer.Option("DICT_5X5_100", "--dictionary", help="ChArUco: the markers' ArUco dictionary."),
    every: int = typer.Option(15, "--every", min=1, max=100_000, help="Videos: use every Nth frame pair."),
    out: Path = typer.Option(..., "--out", help="The OpenCV YAML to write (image size, K1 D1 K2 D2 R T, R1 R2 P1 P2 Q); --calib reads it."),
    force: bool = typer.Option(False, "--force", metavar=FLAG, help="Overwrite --out."),
) -> None:
    """Calibrate a stereo rig from pairs of views of a board: detect the corners (sub-pixel), calibrate
    each camera and the pair (OpenCV), drop views whose reprojection error is an outlier (named),
    rectify, and write an OpenCV YAML that --calib reads. Prints each view's error, the overall RMS
    reprojection error, the baseline and the rectified focal length.

    Example: stereorisk calibrate 'calib/left*.jpg' 'calib/right*.jpg' --board 9x6 --square 0.025 --out rig.yaml
    """
    from stereorisk.camera.rig import calibrate_rig, parse_board, write_rig
    from stereorisk.camera.views import calibration_views

    spec = parse_board(board, square, "charuco" if charuco else "chessboard", marker, dictionary)
    # the output checked before the work (a dangling link is not `exists()`, and the write would meet it last)
    if out.is_symlink() and not out.exists():
        raise UserError(f"--out {out}: a dangling symbolic link is in the way; remove it or choose another --out")
    if out.exists() and not force:
        raise UserError(f"{out} exists already; pass --force to overwrite or choose another --out")
    if out.exists() and not out.is_file():
        raise UserError(f"--out {out}: exists and is not a file; choose a file path")
    if out.suffix.lower() not in (".yaml", ".yml"):
        raise UserError(f"--out {out}: write the rig as .yaml (OpenCV YAML, which --calib reads)")
    parent = next((p for p in out.parents if p.exists()), Path("."))
    if not parent.is_dir() or not os.access(parent, os.W_OK):
        raise UserError(f"--out {out}: {parent} is not a writable folder; choose another --out")
    views = calibration_views(left, right, every)  # paired and checked from the headers; decoded one pair at a time
    shown = ", ".join(f"{a} + {b}" for a, b in views.pairs[:8]) + (f", ... ({len(views)} in all)" if len(views) > 8 else "")
    console.print(f"{len(views)} pair(s), paired {views.pairing}: {shown}")
    with Progress(console=err_console, transient=True) as bar:
        task = bar.add_task("finding the board", total=len(views))
        rig = calibrate_rig(views, spec, progress=lambda i, n: bar.update(task, completed=i))
    # the title on a line of its own: as a table title it wraps to the narrow table's width
    console.print(f"reprojection error per view (px), {len(rig.views)} of {len(views)} pairs kept:")
    table = Table()
    for col in ("view", "left", "right"):
        table.add_column(col, justify="left" if col == "view" else "right")
    for name, (a, b) in zip(rig.views, rig.view_errors):
        table.add_row(name, f"{a:.3f}", f"{b:.3f}")
    console.print(table)
    for why in rig.dropped:
        console.print(f"left out: {why}")
    fx = (rig.K1[0, 0], rig.K2[0, 0])
    console.print(f"RMS reprojection error {rig.rms:.3f} px; baseline {rig.baseline:.4f} m; focal length "
                  f"{fx[0]:.1f} / {fx[1]:.1f} px (left / right), rectified {rig.focal:.1f} px; image {rig.size[0]}x{rig.size[1]}")
    if rig.rms > 1.0:
        console.print("warning: an RMS error above 1 px is a poor calibration; check --square and --board, and use "
                      "sharp views with the board tilted and at several distances")
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        write_rig(out, rig, exclusive=not force)
    except FileExistsError:
        raise UserError(f"{out} appeared meanwhile; nothing was overwritten") from None
    console.print(f"wrote {out}: raw views of this rig: stereorisk infer LEFT RIGHT --rectify {out} (rectifies each pair; "
                  f"depth and point clouds from the same file); pairs already rectified: --calib {out} for --format depth,ply")
