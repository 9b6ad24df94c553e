"""``stereorisk synthetic``: write procedurally generated pairs with exact ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .common import FLAG, MAX_GENERATED_PIXELS, MAX_SYNTHETIC_COUNT, UserError, number_in, command, console, make_out_dir, parse_size, renamed, choice


@command()
def synthetic(
    out: Path = typer.Option(..., "--out", "-o", help="Folder to write the pairs into (created)."),
    count: int = typer.Option(8, "--count", "-n", min=1, max=MAX_SYNTHETIC_COUNT, help="Number of pairs (at most 100,000: SceneFlow has 39,000)."),
    seed: int = typer.Option(0, "--seed", help="Scene seed: the same seed and index give the same scene."),
    size: str = typer.Option("256x512", "--size", help="Image size HEIGHTxWIDTH."),
    scene_max_disp: float = typer.Option(192.0, "--scene-max-disp", callback=number_in(1.0, 1024.0), help="Exclusive upper bound of the scenes' disparities (px)."),
    old_max_disp: Optional[str] = typer.Option(None, "--max-disp", hidden=True, callback=renamed("--max-disp", "--scene-max-disp", "the scenes' disparity bound")),
    textures: str = typer.Option("photos", "--textures", callback=choice("photos", "procedural"), help="photos (scikit-image's photographs as textures; needs scikit-image) or procedural (no scikit-image)."),
    force: bool = typer.Option(False, "--force", metavar=FLAG, help="Overwrite existing files."),
) -> None:
    """Write procedurally generated stereo pairs with exact ground truth.

    Layout (names match across folders, so `stereorisk infer OUT/left OUT/right` pairs them):
    OUT/left/NAME.png, OUT/right/NAME.png, OUT/disp/NAME.png (KITTI 16-bit: value/256 px),
    OUT/disp/NAME.pfm (float px) and OUT/noc/NAME.png (255 = visible in the right view).

    Example: stereorisk synthetic --out samples/synthetic --count 4 --seed 0
    """
    import numpy as np

    from stereorisk.data import SyntheticStereo
    from stereorisk.io import write_image, write_kitti_disparity, write_pfm

    h, w = parse_size(size, "--size", MAX_GENERATED_PIXELS, min_side=16)
    ds = SyntheticStereo(count, seed=seed, height=h, width=w, max_disp=scene_max_disp, photos=textures == "photos")
    names = [ds.sample_name(i) for i in range(count)]  # as eval synthetic names them; at most MAX_SYNTHETIC_COUNT
    parts = ("left/{}.png", "right/{}.png", "disp/{}.png", "disp/{}.pfm", "noc/{}.png")
    existing = next((out / p.format(n) for n in names for p in parts if (out / p.format(n)).exists()), None)
    if existing is not None and not force:
        raise UserError(f"{existing} exists; pass --force to overwrite")
    for sub in ("left", "right", "disp", "noc"):
        make_out_dir(out / sub)
    for i, name in enumerate(names):
        s = ds[i]
        targets = [out / p.format(name) for p in parts]
        once = not force  # exclusive: a file another run created meanwhile is an error, never replaced
        write_image(targets[0], s["left"], once)
        write_image(targets[1], s["right"], once)
        write_kitti_disparity(targets[2], s["disp"], once)
        write_pfm(targets[3], s["disp"], once)
        write_image(targets[4], (s["noc"] * 255).astype(np.uint8), once)
    console.print(f"wrote {count} pairs to {out}")
