"""Write the docs' pictures of the sample pair, from the torch-free runtime and the shipped model:

- docs/readme_pair.jpg (the README's): the left image | the disparity | its risk map (inferno, 0-4 px);
- docs/interval_pair.jpg (docs/infer.md's): the left image | the disparity | the width of its
  calibrated 90 % interval (inferno, 0-16 px) | the points a cloud keeps with
  ``--max-depth-uncertainty 0.1`` (the disparity where the depth interval is at most 10 % of the
  depth, black elsewhere).

Run from the repository root: python docs/readme_figure.py.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from stereorisk.camera.calibration import read_calibration
from stereorisk.colormap import disparity_to_color, risk_to_color
from stereorisk.io import read_image
from stereorisk.runtime.predict import DEFAULT_MODEL, Predictor

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "readme_pair.jpg"
OUT_INTERVAL = ROOT / "docs" / "interval_pair.jpg"
WIDTH_MAX_PX = 16.0  # interval width drawn pale yellow
MAX_DEPTH_UNCERTAINTY = 0.1


def main() -> None:
    pair = [read_image(ROOT / "samples/synthetic" / side / "0007_000000.png") for side in ("left", "right")]
    predictor = Predictor.from_path(DEFAULT_MODEL, risk=True, interval="auto")
    maps = predictor.predict_maps(*pair)
    top = predictor.info.max_disp
    disparity = disparity_to_color(maps["disparity"], top)
    row = np.concatenate([pair[0], disparity, risk_to_color(maps["risk"])], axis=1)
    assert cv2.imwrite(str(OUT), row[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 85])
    print(f"wrote {OUT}")
    calib = read_calibration(ROOT / "samples/synthetic/calib.txt")
    depth, near, far = (calib.depth(maps[k]) for k in ("disparity", "upper", "lower"))
    kept = np.isfinite(far) & (far - near <= MAX_DEPTH_UNCERTAINTY * depth)
    shown = disparity_to_color(np.where(kept, maps["disparity"], np.nan).astype(np.float32), top)
    row = np.concatenate([pair[0], disparity, risk_to_color(maps["upper"] - maps["lower"], WIDTH_MAX_PX), shown], axis=1)
    assert cv2.imwrite(str(OUT_INTERVAL), row[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 85])
    print(f"wrote {OUT_INTERVAL}: {100 * kept.mean():.1f} % of the pixels kept")


if __name__ == "__main__":
    main()
