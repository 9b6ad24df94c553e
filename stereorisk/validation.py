"""Validation during training: EPE and bad-3 of the refined output on held-out pairs."""

from __future__ import annotations

import numpy as np
import torch

from .loss import training_mask
from .model import StereoRisk
from .predict import Predictor


@torch.no_grad()
def validate(model: StereoRisk, data, device: torch.device, max_disp: float) -> dict[str, float]:
    """EPE (px) and bad-3 (%) of the refined output over valid pixels, pooled over the set."""
    was_training = model.training
    predictor = Predictor(model, device=str(device))  # pads to 32 and crops back, as eval does
    err_sum, bad, count = 0.0, 0, 0
    for i in range(len(data)):
        s = data[i]
        pred = torch.from_numpy(predictor(s["left"], s["right"]))
        gt = torch.from_numpy(np.ascontiguousarray(s["disp"], dtype=np.float32))
        mask = training_mask(gt, torch.from_numpy(np.asarray(s["valid"], bool)), max_disp)
        err = (pred - gt).abs()[mask]
        err_sum += float(err.sum())
        bad += int((err > 3).sum())
        count += int(mask.sum())
    model.train(was_training)
    return {"epe": err_sum / max(count, 1), "bad3": 100.0 * bad / max(count, 1)}
