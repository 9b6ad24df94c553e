"""Choose ``range_opening`` for a checkpoint on held-out scenes (issue 34, point 4: phantom near points).

For each opening size (1 = off, the trained behaviour), the checkpoint's eager fp32 forward on
``N`` held-out synthetic scenes and ``N`` photo pairs (seed 2026 at 256x512, `stereorisk eval`'s
defaults, never trained on; no real pair): EPE and bad-3 over every pixel with ground truth, and the
phantom share (predicted above 1.25 x the scene's nearest ground truth + 5 px, `metrics.phantoms`).
Usage, from the repository root (``THREADS``, default 1: it runs beside a training segment)::

    python training/range_opening.py stereorisk/models/default.pt 30 1,3,5 [SEED]

SEED (default 2026, the card's scenes, as the first measurement ran): the campaign's final choice
runs on the selection seed of ``training/select_checkpoint.py`` (2027), so that the card's scenes
stay out of every choice.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np
import torch

from stereorisk.evaluation import metrics
from stereorisk.evaluation.evaluate import open_dataset
from stereorisk.nn.checkpoint import model_from_checkpoint


def measure(model, samples: list[dict]) -> dict:
    """EPE / bad-3 over every pixel with ground truth (:func:`metrics.synthetic`, "all") and the
    phantom share (:func:`metrics.phantoms`, % of those pixels) of ``model`` on ``samples``."""
    scored = []
    for s in samples:
        left, right = (torch.from_numpy(s[k]).permute(2, 0, 1)[None].float() for k in ("left", "right"))
        with torch.no_grad():
            out = model(left, right)
        pred = (out[0] if isinstance(out, tuple) else out)[0].numpy()
        scored.append({"pred": pred, "gt": s["disp"], "noc": np.ones(pred.shape, bool), "mask": np.ones(pred.shape, bool)})
    every = metrics.synthetic(scored)["metrics"]["all"]
    ph = metrics.phantoms(scored)
    return {"EPE": every["EPE"], "bad-3": every["bad-3"], "phantom_pct": ph["share"], "phantom_px": ph["pixels"]}


def held_out_sets(n: int, seed: int) -> dict[str, list[dict]]:
    """``n`` held-out synthetic scenes and ``n`` photo pairs of ``seed`` at 256x512 (`stereorisk
    eval`'s scenes), by set name."""
    return {name: [open_dataset(name, None, limit=n, seed=seed, size=(256, 512))[i] for i in range(n)]
            for name in ("synthetic", "photopairs")}


def main() -> None:
    torch.set_num_threads(int(os.environ.get("THREADS", "1")))  # one beside a training segment
    path, n = sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 30
    sizes = [int(k) for k in (sys.argv[3] if len(sys.argv) > 3 else "1,3,5").split(",")]
    seed = int(sys.argv[4]) if len(sys.argv) > 4 else 2026
    model, _ = model_from_checkpoint(path)
    model.eval()
    sets = held_out_sets(n, seed)
    base = model.cfg
    for k in sizes:
        model.cfg = base.replace(range_opening=k)
        for name, samples in sets.items():
            print(json.dumps({"range_opening": k, "set": name, **{m: round(v, 4) for m, v in measure(model, samples).items()}}), flush=True)


if __name__ == "__main__":
    main()
