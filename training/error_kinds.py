"""What kind of errors a model makes on held-out scenes (issue 56: why the fast network's synthetic
bad-2 is twice the cascade's): at depth edges or inside surfaces, and how large.

For each checkpoint, its eager fp32 forward on ``N`` held-out synthetic scenes and ``N`` photo pairs
of seed 2028 at 256x512 (the ablation rule's sets, never trained on, not the card's seed 2026):

- ``edge`` / ``flat``: bad-2 and EPE of the pixels within 3 px of a ground-truth disparity step of
  more than 1 px (a 7x7 dilation of the steps) and of the others; ``*_points`` is each group's
  share of all pixels' bad-2 (the two sum to ``bad2``);
- ``flat_errors``: the share of the flat pixels whose error is 0-2, 2-4, 4-8, 8-16 and over 16 px;
  a local refinement can mend the middle bins, not the last (wrong matches);
- for the ``fast`` network, ``flat_quarter_nearest``: the bad-2 of its 1/4-resolution disparity taken
  to full resolution by nearest-neighbour instead of its convex upsampling (what the upsampling adds).

Usage, from the repository root (``THREADS``, default 1: one beside a training segment)::

    python training/error_kinds.py 16 runs/fast-filter-model/ckpt_0012500.pt stereorisk/models/default.pt
"""

from __future__ import annotations

import json
import os
import sys

import cv2
import numpy as np
import torch

from stereorisk.nn.checkpoint import model_from_checkpoint

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from range_opening import held_out_sets  # (the same scenes as the other selection scripts)

RULE_SEED = 2028
BINS = (0, 2, 4, 8, 16, np.inf)


def edge_mask(gt: np.ndarray) -> np.ndarray:
    """``[H, W]`` bool: within 3 px of a step of more than 1 px between neighbouring ground-truth pixels."""
    steps = np.zeros(gt.shape, np.uint8)
    steps[:, 1:] |= np.abs(np.diff(gt, axis=1)) > 1
    steps[1:] |= np.abs(np.diff(gt, axis=0)) > 1
    return cv2.dilate(steps, np.ones((7, 7), np.uint8)) > 0


def predict(model, sample: dict) -> tuple[np.ndarray, np.ndarray | None]:
    """The full-resolution disparity ``[H, W]`` and, for the fast network, its 1/4-resolution map."""
    left, right = (torch.from_numpy(sample[k]).permute(2, 0, 1)[None].float() for k in ("left", "right"))
    quarter = []
    upsample = getattr(model, "upsample", None)
    if upsample is not None:  # the first map upsampled is the disparity (StereoNet.head_outputs)
        combine = upsample.combine
        upsample.combine = lambda x, w: quarter.append(x[0].numpy()) or combine(x, w)
    try:
        with torch.no_grad():
            out = model(left, right)
    finally:
        if upsample is not None:
            del upsample.combine
    pred = (out[0] if isinstance(out, tuple) else out)[0].numpy()
    return pred, (quarter[0] if quarter else None)


def kinds(model, samples: list[dict]) -> dict:
    """The counts above, summed over ``samples``, as percentages."""
    n = {"edge": 0, "flat": 0}
    bad = {"edge": 0, "flat": 0, "quarter": 0}
    abs_sum = {"edge": 0.0, "flat": 0.0}
    hist = np.zeros(len(BINS) - 1)
    for s in samples:
        pred, quarter = predict(model, s)
        gt = s["disp"]
        valid = np.isfinite(gt) & (gt > 0)
        gt = np.where(valid, gt, 0.0)
        edge = edge_mask(gt)
        err = np.abs(pred - gt)
        for name, m in (("edge", edge & valid), ("flat", ~edge & valid)):
            n[name] += int(m.sum())
            bad[name] += int((err[m] > 2).sum())
            abs_sum[name] += float(err[m].sum())
        flat = ~edge & valid
        hist += np.histogram(err[flat], BINS)[0]
        if quarter is not None:
            near = np.kron(quarter, np.ones((4, 4)))[:gt.shape[0], :gt.shape[1]]
            bad["quarter"] += int((np.abs(near - gt)[flat] > 2).sum())
    total = n["edge"] + n["flat"]
    row = {"pixels_edge_pct": round(100 * n["edge"] / total, 2), "bad2": round(100 * (bad["edge"] + bad["flat"]) / total, 2)}
    for name in ("edge", "flat"):
        row[name] = {"bad2": round(100 * bad[name] / n[name], 2), "EPE": round(abs_sum[name] / n[name], 3),
                     "bad2_points": round(100 * bad[name] / total, 2)}
    row["flat_errors_pct_0-2-4-8-16-inf"] = [round(100 * h / hist.sum(), 2) for h in hist]
    if getattr(model, "upsample", None) is not None:
        row["flat_quarter_nearest_bad2"] = round(100 * bad["quarter"] / n["flat"], 2)
    return row


def main() -> None:
    torch.set_num_threads(int(os.environ.get("THREADS", "1")))
    n, paths = int(sys.argv[1]), sys.argv[2:]
    sets = held_out_sets(n, RULE_SEED)
    for path in paths:
        model, ckpt = model_from_checkpoint(path)
        model.eval()
        for name, samples in sets.items():
            print(json.dumps({"checkpoint": path, "step": ckpt.get("step"), "set": name, **kinds(model, samples)}), flush=True)


if __name__ == "__main__":
    main()
