"""Validation during training: EPE and bad-3 of the refined output on held-out pairs."""

from __future__ import annotations

import numpy as np
import torch

from stereorisk.train.loss import training_mask
from stereorisk.nn.model import StereoRisk
from stereorisk.runtime.predict import Predictor


@torch.no_grad()
def validate(model: StereoRisk, data, device: torch.device, max_disp: float) -> dict[str, float]:
    """EPE (px) and bad-3 (%) of the refined output over valid pixels, pooled over the set; where
    the set mixes scene kinds (the sample name's prefix: ``synthetic_``, ``photo_``), also
    ``epe_<kind>`` / ``bad3_<kind>`` per kind."""
    was_training = model.training
    predictor = Predictor(model, device=str(device))  # pads to 32 and crops back, as eval does
    sums: dict[str, list[float]] = {}  # kind -> [error sum, bad count, pixel count]
    for i in range(len(data)):
        s = data[i]
        pred = torch.from_numpy(predictor(s["left"], s["right"]))
        gt = torch.from_numpy(np.ascontiguousarray(s["disp"], dtype=np.float32))
        mask = training_mask(gt, torch.from_numpy(np.asarray(s["valid"], bool)), max_disp)
        err = (pred - gt).abs()[mask]
        acc = sums.setdefault(str(s.get("name", "")).split("_")[0], [0.0, 0, 0])
        acc[0] += float(err.sum())
        acc[1] += int((err > 3).sum())
        acc[2] += int(mask.sum())
    model.train(was_training)

    def rates(e: float, b: int, n: int) -> tuple[float, float]:
        return e / max(n, 1), 100.0 * b / max(n, 1)

    total = [sum(v[j] for v in sums.values()) for j in range(3)]
    epe, bad3 = rates(*total)
    out = {"epe": epe, "bad3": bad3}
    if len(sums) > 1:
        for kind, v in sorted(sums.items()):
            out[f"epe_{kind}"], out[f"bad3_{kind}"] = rates(*v)
    return out
