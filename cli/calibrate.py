"""``stereorisk calibrate``: calibrate and rectify a stereo rig from chessboard or ChArUco views."""

from __future__ import annotations

import os

from pathlib import Path
from typing import Optional

import typer
from rich.progress import Progress
from rich.table import Table

from .common import UserError, command, console, err_console

MAX_VIEWS = 300  # pairs held in memory (gray): 300 x 2 x 2 MP = 1.2 GB at most; more add nothing


@command()
def calibrate(
    left: str = typer.Argument(..., help="The left camera's views: a folder, a glob ('left*.png', quoted) or a video."),
    right: str = typer.Argument(..., help="The right camera's views, matched to the left ones as infer matches pairs (by name / relative path, or frame by frame)."),
    square: float = typer.Option(..., "--square", help="A board square's side in metres (e.g. 0.025); the baseline and T come out in metres."),
    board: str = typer.Option("9x6", "--board", help="Chessboard: inner corners COLSxROWS (a 10x7-square board is 9x6). ChArUco: squares COLSxROWS."),
    charuco: bool = typer.Option(False, "--charuco", help="The board is a ChArUco board (cv2.aruco); needs --marker."),
    marker: Optional[float] = typer.Option(None, "--marker", help="ChArUco: the markers' side in metres (smaller than --square)."),
    dictionary: str = typer.Option("DICT_5X5_100", "--dictionary", help="ChArUco: the markers' ArUco dictionary."),
    every: int = typer.Option(15, "--every", min=1, max=100_000, help="Videos: use every Nth frame pair."),
    out: Path = typer.Option(..., "--out", help="The OpenCV YAML to write (image size, K1 D1 K2 D2 R T, R1 R2 P1 P2 Q); --calib reads it."),
    force: bool = typer.Option(False, "--force", help="Overwrite --out."),
) -> None:
    """Calibrate a stereo rig from pairs of views of a board: detect the corners (sub-pixel), calibrate
    each camera and the pair (OpenCV), drop views whose reprojection error is an outlier (named),
    rectify, and write an OpenCV YAML that --calib reads. Prints each view's error, the overall RMS
    reprojection error, the baseline and the rectified focal length.

    Example: stereorisk calibrate 'calib/left*.png' 'calib/right*.png' --board 9x6 --square 0.025 --out rig.yaml
    """
    from stereorisk.camera.rig import RigError, calibrate_rig, parse_board, write_rig

    try:
        spec = parse_board(board, square, "charuco" if charuco else "chessboard", marker, dictionary)
    except RigError as exc:
        raise UserError(str(exc)) from None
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
    views = _read_views(left, right, every)
    with Progress(console=err_console, transient=True) as bar:
        task = bar.add_task("finding the board", total=len(views))
        try:
            rig = calibrate_rig(views, spec, progress=lambda i, n: bar.update(task, completed=i))
        except RigError as exc:
            raise UserError(str(exc)) from None
    table = Table(title=f"reprojection error per view (px), {len(rig.views)} of {len(views)} pairs kept")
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
    console.print(f"wrote {out}: use it with --calib {out} on rectified pairs")


def _read_views(left: str, right: str, every: int) -> list:
    """``(name, left, right)`` RGB views: image pairs as infer finds them, or every ``every``-th frame of
    two videos."""
    from stereorisk.camera.infer import PairError, find_pairs, read_pair
    from stereorisk.camera.video import VideoError, is_video, video_pairs
    from stereorisk.io import ImageReadError

    try:
        if is_video(left):
            pairs, load, _ = video_pairs(Path(left), Path(right))
            views = []
            for i, pair in enumerate(pairs):
                frames = load(pair)  # frames are read in order; only every Nth is kept
                if i % every == 0:
                    views.append((pair.key, *frames))
                if len(views) > MAX_VIEWS:
                    raise UserError(f"more than {MAX_VIEWS} frame pairs to calibrate from; pass a larger --every")
            return views
        pairs = find_pairs(left, right)
        if len(pairs) > MAX_VIEWS:
            raise UserError(f"{len(pairs)} pairs; calibrate from at most {MAX_VIEWS} (20-50 varied views are plenty)")
        return [(pair.key, *read_pair(pair)) for pair in pairs]
    except (PairError, VideoError, ImageReadError, ValueError) as exc:
        raise UserError(str(exc).splitlines()[0]) from None
