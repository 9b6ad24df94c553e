"""How far up the disparity range a checkpoint reaches (issue 56: the fast network's run).

For each checkpoint, on ``N`` held-out synthetic scenes of seed 2029 at 256x512 (not the card's 2026
nor the selections' 2027 / 2028; no real pair): the largest disparity it predicts per scene, and the
EPE and bad-3 of the pixels in each ground-truth band (0-32 / 32-64 / 64-128 / 128-192 px). A network
whose hypotheses are channels (the fast one) learns each hypothesis on its own, so the rare large
disparities can lag; the cascade's 3-D aggregation shares its weights along the disparity axis.
Usage, from the repository root (``THREADS``, default 1, sets torch's threads)::

    python training/disparity_reach.py 8 runs/fast-model/ckpt_0003000.pt runs/fast-model/ckpt_0004000.pt
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np
import torch

from stereorisk.evaluation.evaluate import open_dataset
from stereorisk.runtime.predict import Predictor

SEED = 2029
BANDS = ((0, 32), (32, 64), (64, 128), (128, 192))


def reach(path: str, scenes: list[dict]) -> dict:
    """The checkpoint's largest disparity per scene (px) and its EPE / bad-3 per ground-truth band."""
    predictor = Predictor.from_path(path)
    tops, errs, gts = [], [], []
    for s in scenes:
        gt = np.where(s["valid"] > 0, s["disp"], np.nan)
        disp, _ = predictor.predict(s["left"], s["right"])
        tops.append(round(float(disp.max()), 1))
        ok = np.isfinite(gt)
        errs.append(np.abs(disp - gt)[ok]), gts.append(gt[ok])
    err, gt = np.concatenate(errs), np.concatenate(gts)
    bands = {f"{lo}-{hi}": {"share": round(100 * float(m.mean()), 1), "EPE": round(float(err[m].mean()), 2),
                            "bad-3": round(100 * float((err[m] > 3).mean()), 1)}
             for lo, hi in BANDS if (m := (gt >= lo) & (gt < hi)).any()}
    return {"max_disparity": tops, "bands": bands}


def main() -> None:
    n, paths = int(sys.argv[1]), sys.argv[2:]
    torch.set_num_threads(int(os.environ.get("THREADS", "1")))
    scenes = list(open_dataset("synthetic", None, limit=n, seed=SEED, size=(256, 512)))
    for path in paths:
        print(json.dumps({"checkpoint": path, **reach(path, scenes)}), flush=True)


if __name__ == "__main__":
    main()
