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
    left: Path = typer.Argument(..., help="Left image."),
    right: Path = typer.Argument(..., help="Right image."),
    rectify: Optional[Path] = typer.Option(None, "--rectify", help="Check the pair as infer --rectify will see it: undistorted and rectified with this rig file (stereorisk calibrate's YAML)."),
    max_disp: float = typer.Option(192.0, "--max-disp", callback=number_in(1.0, 4096.0), help="The model's largest disparity, px (the shipped model and the paper's: 192)."),
) -> None:
    """Check a pair for what makes stereo networks fail: size and channel mismatch, gray / IR input,
    exposure difference, rectification (the vertical offset of ORB matches: its median and how far rows drift across the frame), swapped views (most
    matches with negative disparity) and the pair's disparity range against the model's; one row per
    check with the fix. Exit code 1 when a check fails.

    Example: stereorisk doctor samples/synthetic/left/0007_000000.png samples/synthetic/right/0007_000000.png
    """
    from stereorisk.camera.doctor import diagnose
    from stereorisk.io import ImageReadError, read_image

    try:  # one checked decode per file, which also says how many channels it stores
        read = [read_image(p, stored_channels=True) for p in (left, right)]
    except ImageReadError as exc:
        raise UserError(str(exc)) from None
    images = [im[..., 0] if channels == 1 else im for im, channels in read]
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
    table = Table(title=f"{left.name} / {right.name}")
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
