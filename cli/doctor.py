"""``stereorisk doctor``: check a stereo pair before trusting a result on it."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from .common import UserError, command, console, number_in, styled

STYLES = {"ok": "green", "warn": "yellow", "fail": "red", "unchecked": "yellow"}


@command()
def doctor(
    left: Path = typer.Argument(..., help="Left image, or a ROS 2 bag folder (with --left-topic and --right-topic: its first pair is checked)."),
    right: Optional[Path] = typer.Argument(None, help="Right image (none with a bag)."),
    rectify: Optional[Path] = typer.Option(None, "--rectify", help="Check the pair as infer --rectify will see it: undistorted and rectified with this rig file (stereorisk calibrate's YAML)."),
    max_disp: float = typer.Option(192.0, "--max-disp", callback=number_in(1.0, 4096.0), help="The model's largest disparity, px (the shipped model and the paper's: 192)."),
    left_topic: Optional[str] = typer.Option(None, "--left-topic", help="A bag's left image topic."),
    right_topic: Optional[str] = typer.Option(None, "--right-topic", help="A bag's right image topic."),
    stamp_tolerance: float = typer.Option(0.005, "--stamp-tolerance", callback=number_in(0.0, 1.0), help="A bag: the largest stamp difference (s) within a pair."),
) -> None:
    """Check a pair for what makes stereo networks fail: size and channel mismatch, gray / IR input,
    exposure difference, rectification (the vertical offset of ORB matches: its median and how far rows drift across the frame), swapped views (most
    matches with negative disparity) and the pair's disparity range against the model's; one row per
    check with the fix. Exit code 1 when a check fails.

    Example: stereorisk doctor samples/synthetic/left/0007_000000.png samples/synthetic/right/0007_000000.png
    """
    from stereorisk.camera.doctor import diagnose

    images = _first_pair(left, right, left_topic, right_topic, stamp_tolerance)
    if rectify is not None:
        from stereorisk.camera.rig import Rectifier, RigError
        from stereorisk.camera.rigfiles import read_rig

        try:
            size = (images[0].shape[1], images[0].shape[0])  # a ZED file holds one calibration per resolution
            images = list(Rectifier(read_rig(rectify, size=size), str(rectify))(*images))
        except RigError as exc:
            raise UserError(str(exc)) from None
        console.print(f"checking the pair rectified with {rectify}")
    checks = diagnose(*images, max_disp=max_disp)
    table = Table(title=f"{left.name} / {right.name}" if right is not None else f"{left.name}: {left_topic} / {right_topic}")
    for col in ("check", "measured", "verdict", "fix"):
        table.add_column(col)
    for c in checks:
        table.add_row(c.name, c.value, styled(c.status.upper() if c.status == "fail" else c.status, STYLES[c.status]), c.fix)
    console.print(table)
    failed = [c.name for c in checks if c.status == "fail"]
    if failed:
        console.print(styled(f"fix before trusting a result: {', '.join(failed)}", "red"))
        raise typer.Exit(1)
    unchecked = [c.name for c in checks if c.status == "unchecked"]
    if unchecked:  # too little evidence is not a pass: a script must not read it as one
        console.print(f"could not check {', '.join(unchecked)}: too few feature matches; nothing says the pair is fine")
        raise typer.Exit(1)
    console.print("the pair looks like a rectified stereo pair within the model's range")


def _first_pair(left: Path, right: Optional[Path], left_topic: Optional[str], right_topic: Optional[str],
                tolerance: float) -> list:
    """The pair to check: two image files (gray ones as stored: one channel), or a bag's first pair."""
    from stereorisk.io import read_image
    from stereorisk.pairs.rosbag import bag_pairs, is_bag

    if is_bag(left):
        if left_topic is None or right_topic is None or right is not None:
            raise UserError(f"{left} is a ROS 2 bag: pass it alone, with --left-topic and --right-topic")
        bag = bag_pairs(left, left_topic, right_topic, tolerance_s=tolerance)
        console.print(f"{left}: {bag.describe()}; checking the first pair")
        return list(bag.first())
    if right is None:
        raise typer.BadParameter("missing: pass the right image (or a bag with --left-topic and --right-topic)",
                                 param_hint="RIGHT")
    if left_topic is not None or right_topic is not None:
        raise UserError(f"--left-topic and --right-topic name a ROS 2 bag's topics; {left} is not a bag")
    # one checked decode per file, which also says how many channels it stores
    read = [read_image(p, stored_channels=True) for p in (left, right)]
    return [im[..., 0] if channels == 1 else im for im, channels in read]

