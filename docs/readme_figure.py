"""Write docs/readme_pair.jpg, the README's picture: the sample pair's left image | the shipped
model's disparity | its risk map (inferno, 0-4 px), from the torch-free runtime.

Run from the repository root: python docs/readme_figure.py.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from stereorisk.colormap import disparity_to_color, risk_to_color
from stereorisk.io import read_image
from stereorisk.runtime.predict import DEFAULT_MODEL, Predictor

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "readme_pair.jpg"


def main() -> None:
    pair = [read_image(ROOT / "samples/synthetic" / side / "0007_000000.png") for side in ("left", "right")]
    predictor = Predictor.from_path(DEFAULT_MODEL, risk=True)
    disparity, risk = predictor.predict(*pair)
    row = np.concatenate([pair[0], disparity_to_color(disparity, predictor.info["max_disp"]), risk_to_color(risk)], axis=1)
    assert cv2.imwrite(str(OUT), row[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 85])
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
