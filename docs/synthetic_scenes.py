"""Write docs/synthetic_scenes.jpg: training-generator scenes (left | right | ground truth | non-occluded).

Run from the repository root: python docs/synthetic_scenes.py. Seed 7 is never a training seed.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from stereorisk.colormap import disparity_to_color
from stereorisk.data.synthetic import SyntheticConfig, render_scene

OUT = Path(__file__).resolve().parent / "synthetic_scenes.jpg"


def main(rows: int = 5) -> None:
    cfg = SyntheticConfig(height=192, width=384)  # the shipped model's training size and 0-192 px range
    sheet = []
    for i in range(rows):
        s = render_scene(cfg, np.random.default_rng([7, i]))
        noc = np.repeat((s["noc"] * 255).astype(np.uint8)[..., None], 3, axis=-1)
        sheet.append(np.concatenate([s["left"], s["right"], disparity_to_color(s["disp"], cfg.max_disp), noc], axis=1))
    img = np.concatenate(sheet, axis=0)
    assert cv2.imwrite(str(OUT), img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 88])
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
