"""Regenerate samples/ (run from the repository root): python samples/make_samples.py

- samples/synthetic/: 3 scenes of the procedural generator (seed 7, never a training seed),
  256x512, disparities 0-192 px (the shipped model's range), in the layout `stereorisk synthetic` writes.
- samples/kitti15/testing/image_2|image_3/00000N_10.png: a tiny tree in the KITTI 2015 test layout
  (3 synthetic pairs of KITTI-like shapes, 188x621 and 176x608, sizes that are not multiples of 32;
  disparities below 96 px, KITTI's range at half its resolution),
  for `stereorisk submit kitti15 samples/kitti15 --limit 3`.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from stereorisk.data.synthetic import SyntheticConfig, render_scene
from stereorisk.io import write_image

ROOT = Path(__file__).resolve().parent


def main() -> None:
    subprocess.run([sys.executable, "-m", "stereorisk.cli.app", "synthetic", "--out", str(ROOT / "synthetic"),
                    "--count", "3", "--seed", "7", "--size", "256x512", "--force"], check=True)
    for i, (h, w) in enumerate([(188, 621), (176, 608), (188, 621)]):
        s = render_scene(SyntheticConfig(height=h, width=w, max_disp=96.0), np.random.default_rng([77, i]))
        write_image(ROOT / "kitti15/testing/image_2" / f"{i:06d}_10.png", s["left"])
        write_image(ROOT / "kitti15/testing/image_3" / f"{i:06d}_10.png", s["right"])


if __name__ == "__main__":
    main()
