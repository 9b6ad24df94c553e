"""The model card's one real-data row (issue 34, point 6): scikit-image's Motorcycle pair (Middlebury
2014, 741x500, ground truth 7-60 px), a model and the fair SGBM side by side.

Independent evaluation only: this pair is never used to train, validate or choose anything (the
campaign selects on synthetic scenes and photo pairs); run it once, on the model that ships.
The pair is written in ``stereorisk eval folder``'s layout (left/right PNG, disp PFM with inf where
the ground truth has none) to a temporary folder, and each column is one ``stereorisk eval folder``
run, whose metrics (EPE, bad-1/2/3 over every pixel with ground truth, the phantom share) are the
card's. Usage, from the repository root::

    python training/real_row.py --model stereorisk/models/default.pt [--json row.json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
from pathlib import Path

import numpy as np


def write_pair(root: Path) -> Path:
    """scikit-image's Motorcycle in ``root/{left,right,disp}``; returns ``root``."""
    from skimage import data

    from stereorisk.io import write_image, write_pfm

    left, right, disp = data.stereo_motorcycle()
    for sub in ("left", "right", "disp"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    write_image(root / "left" / "motorcycle.png", left)
    write_image(root / "right" / "motorcycle.png", right)
    write_pfm(root / "disp" / "motorcycle.pfm", np.where(np.isfinite(disp), disp, np.inf).astype(np.float32))
    return root


def evaluate(root: Path, model: str, out: Path) -> dict:
    """One ``stereorisk eval folder`` run; its JSON report."""
    cmd = ["stereorisk", "eval", "folder", str(root), "--model", model, "--json", str(out)]
    subprocess.run(cmd, check=True)
    return json.loads(out.read_text())


def markdown(rows: dict, model: str) -> str:
    """The card's table: one line per column of :func:`main` (all pixels with ground truth)."""
    lines = ["| Motorcycle (741x500, real) | EPE px | bad-1 | bad-2 | bad-3 | phantom share |", "|---|---:|---:|---:|---:|---:|"]
    for name, r in rows.items():
        m, ph = r["metrics"]["all"], r["phantoms"]
        label = model if name == "model" else "sgbm (range fitted to the pair: 0-" + ", ".join(map(str, r.get("sgbm_ranges", []))) + " px)"
        lines.append(f"| {label} | {m['EPE']:.2f} | {m['bad-1']:.1f} % | {m['bad-2']:.1f} % | {m['bad-3']:.1f} % | {ph['share']:.2f} % |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="stereorisk/models/default.pt", help="the model that ships (.pt or .onnx)")
    ap.add_argument("--json", type=Path, default=None, help="also write the row here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = write_pair(Path(tmp) / "motorcycle")
        rows = {name: evaluate(root, model, Path(tmp) / f"{name}.json") for name, model in (("model", args.model), ("sgbm", "sgbm"))}
    print(markdown(rows, args.model))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
