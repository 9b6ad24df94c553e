"""How good a cascade's coarse stage is on its own, beside the fast network (issue 56: is it a
teacher worth distilling, ``stereorisk.train.distill``?).

EPE and bad-2 of (1) the cascade's 1/4-resolution coarse stage alone (its L1-risk head on the
coarse distribution, bilinearly upsampled as its training output is), (2) the whole cascade and
(3) the fast network, eager fp32, on ``N`` held-out synthetic scenes and ``N`` photo pairs of seed
2028 at 256x512 (the ablation rule's sets, never trained on; not the card's seed 2026).

Usage, from the repository root (``THREADS``, default 1: one beside a training segment)::

    python training/coarse_stage.py 12 stereorisk/models/default.pt stereorisk/models/fast.pt
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np
import torch
import torch.nn.functional as F

from stereorisk.nn.checkpoint import model_from_checkpoint

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from range_opening import held_out_sets  # (the same scenes as the other selection scripts)

RULE_SEED = 2028


def coarse_disparity(model, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """``[B, H, W]`` (px): the coarse stage's head on its distribution, upsampled x4 bilinearly."""
    prob4, hyp4 = model.coarse_probabilities(left, right)
    y = model.head(prob4, hyp4)
    return F.interpolate(y.unsqueeze(1), scale_factor=4.0, mode="bilinear", align_corners=False)[:, 0]


def main() -> None:
    torch.set_num_threads(int(os.environ.get("THREADS", "1")))
    n, cascade_path, fast_path = int(sys.argv[1]), sys.argv[2], sys.argv[3]
    cascade, _ = model_from_checkpoint(cascade_path)
    fast, _ = model_from_checkpoint(fast_path)
    cascade.eval(), fast.eval()
    runs = {"cascade coarse stage": lambda a, b: coarse_disparity(cascade, a, b), "cascade": cascade, "fast": fast}
    for name, samples in held_out_sets(n, RULE_SEED).items():
        scores: dict[str, list[tuple[float, float]]] = {k: [] for k in runs}
        for s in samples:
            left, right = (torch.from_numpy(s[k]).permute(2, 0, 1)[None].float() for k in ("left", "right"))
            valid = s["valid"].astype(bool)
            for label, run in runs.items():
                with torch.no_grad():
                    disp = run(left, right)[0].numpy()
                err = np.abs(disp - s["disp"])[valid]
                scores[label].append((float(err.mean()), float((err > 2).mean() * 100)))
        for label, rows in scores.items():
            epe, bad2 = np.mean(rows, axis=0)
            print(json.dumps({"set": name, "model": label, "scenes": n, "EPE": round(float(epe), 3),
                              "bad-2": round(float(bad2), 2)}), flush=True)


if __name__ == "__main__":
    main()
