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

import torch

from stereorisk.evaluation.evaluate import open_dataset
from stereorisk.evaluation.metrics import by_disparity_band
from stereorisk.runtime.predict import Predictor

SEED = 2029


def reach(path: str, scenes: list[dict]) -> dict:
    """The checkpoint's largest disparity per scene (px) and its EPE / bad-3 per ground-truth band
    (:func:`~stereorisk.evaluation.metrics.by_disparity_band`, as `stereorisk eval` scores bands)."""
    predictor = Predictor.from_path(path)
    samples = [{"pred": predictor.predict(s["left"], s["right"])[0], "gt": s["disp"], "mask": s["valid"] > 0}
               for s in scenes]
    bands = {name: {"share": round(b["share"], 1), "EPE": round(b["EPE"], 2), "bad-3": round(b["bad-3"], 1)}
             for name, b in by_disparity_band(samples, thresholds=(3,)).items()}
    return {"max_disparity": [round(float(s["pred"].max()), 1) for s in samples], "bands": bands}


def main() -> None:
    n, paths = int(sys.argv[1]), sys.argv[2:]
    torch.set_num_threads(int(os.environ.get("THREADS", "1")))
    scenes = list(open_dataset("synthetic", None, limit=n, seed=SEED, size=(256, 512)))
    for path in paths:
        print(json.dumps({"checkpoint": path, **reach(path, scenes)}), flush=True)


if __name__ == "__main__":
    main()
