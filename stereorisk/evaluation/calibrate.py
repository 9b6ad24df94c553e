"""Calibrating a network's risk map and interval on held-out scenes (what ``export --calibrate-risk``
and ``--calibrate-interval`` store in a model file): the risk's strictly increasing table and scale
on synthetic scenes and photo pairs, the interval's split-conformal tail widths on synthetic scenes.
"""

from __future__ import annotations

import numpy as np

from stereorisk.evaluation import confidence
from stereorisk.evaluation.evaluate import evaluate, open_dataset


def calibrate(model, scenes: int = 64, *, risk: bool = True, interval: float | None = None,
              seed: int = confidence.CALIBRATION_SEED, size: tuple[int, int] = (256, 512), progress=None) -> dict:
    """Fit a network's calibrations on held-out scenes: with ``risk``, the risk map's (``{"risk":
    calibrate_risk's dict}``) on ``scenes`` synthetic scenes and as many photo pairs, the held-out
    mix a shipped model is scored on (issue 51: a fit on a harder draw than that mix made the
    calibrated risk conservative, 5.2 px of mean risk against 3.2 px of error on the card's scenes);
    with ``interval`` (a central level), the interval's (``{"interval": calibrate_interval's dict}``)
    on the synthetic scenes, whose ground truth covers every pixel of the model's range.

    ``model``: a :class:`~stereorisk.nn.model.StereoRisk` configured as it will be exported (it is
    copied, not changed). Scenes cover the model's ``max_disp`` at ``size`` (H, W), seed
    :data:`~stereorisk.evaluation.confidence.CALIBRATION_SEED` (no training, validation or model-card scene).
    """
    import copy

    from stereorisk.runtime.predict import Predictor  # imports torch where the model is a checkpoint's

    predictor = Predictor(copy.deepcopy(model).eval(), risk=risk, interval=interval)
    data = open_dataset("synthetic", None, limit=scenes, seed=seed, size=size, max_disp=float(model.cfg.max_disp))
    # the scenes scored exactly as `stereorisk eval synthetic` scores them, so eval re-measures the fit
    pairs: list = []
    tails: list = []
    result = evaluate("synthetic", data, predictor=predictor, max_disp=float(model.cfg.max_disp), progress=progress,
                      risk_pairs=pairs if risk else None, residuals=tails if interval is not None else None)
    where = {"scenes": scenes, "seed": seed, "size": list(size)}
    out: dict = {}
    if risk:
        photos = open_dataset("photopairs", None, limit=scenes, seed=seed, size=size, max_disp=float(model.cfg.max_disp))
        evaluate("photopairs", photos, predictor=predictor, max_disp=float(model.cfg.max_disp), progress=progress,
                 risk_pairs=pairs)
        raw, err = (np.concatenate([f[i] for f in pairs]) for i in (0, 1))
        # the scale and the table from the same pixels (both sets); the report's AUSE / AURG are the synthetic scenes'
        summary = {**result["confidence"], "mean_error_px": float(err.mean()), "mean_risk_px": float(raw.mean())}
        scale = confidence.fit_risk_scale(summary["mean_error_px"], summary["mean_risk_px"])
        table = confidence.fit_risk_table(raw, err)
        out["risk"] = {"risk_scale": scale, "risk_table": [table[0], table[1]], **where, "photo_pairs": scenes,
                       "mean_error_px": summary["mean_error_px"], "mean_risk_raw_px": summary["mean_risk_px"],
                       "mean_risk_calibrated_px": summary["mean_risk_px"] * scale,
                       "ause_px": summary["ause"], "aurg_px": summary["aurg"]}
    if interval is not None:
        raw = result["interval"]["all"]
        down, up = (np.concatenate([r[i] for r in tails]) for i in (0, 1))
        widths = confidence.fit_interval_scale(down, up, interval)
        inside = float(np.mean((down <= widths[0]) & (up <= widths[1])))  # the fit's own pixels, after it
        levels = confidence.fit_interval_levels(down, up, interval)
        out["interval"] = {"level": float(interval), "interval_scale": list(widths), **where,
                           "levels": [list(row) for row in levels],
                           "raw": {k: raw[k] for k in ("coverage", "below", "above", "mean_width", "pixels")},
                           "calibrated_coverage_on_fit": 100.0 * inside}
    return out


def calibrate_risk(model, scenes: int = 64, *, seed: int = confidence.CALIBRATION_SEED, size: tuple[int, int] = (256, 512),
                   progress=None) -> dict:
    """Fit ``risk_scale`` for a network on held-out synthetic scenes (:func:`calibrate`); returns the fit
    and its report: the mean risk and mean absolute error before the fit (raw risk) and the mean risk
    after, AUSE / AURG (unchanged by the scale: scaling keeps the ranking), and ``risk_table``: the
    monotone map from raw risk to the expected absolute error on these pixels
    (:func:`~stereorisk.evaluation.confidence.fit_risk_table`), which a runtime applies in place of the scale.
    """
    return calibrate(model, scenes, seed=seed, size=size, progress=progress)["risk"]


def calibrate_interval(model, level: float = 0.9, scenes: int = 64, *, seed: int = confidence.CALIBRATION_SEED,
                       size: tuple[int, int] = (256, 512), progress=None) -> dict:
    """Fit the two tail widths of the central ``level`` interval (split conformal,
    :func:`~stereorisk.evaluation.confidence.fit_interval_scale`) on held-out synthetic scenes
    (:func:`calibrate`). Returns ``{"level", "interval_scale": [lower, upper], "scenes", "seed",
    "size", "raw": coverage on these scenes before the fit, "calibrated_coverage_on_fit"}``.
    """
    return calibrate(model, scenes, risk=False, interval=level, seed=seed, size=size, progress=progress)["interval"]
