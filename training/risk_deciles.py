"""The calibrated risk against the error, per decile of risk (issue 51, point 5), on a held-out draw.

For a model (default: the shipped one) on ``N`` synthetic scenes and ``N`` photo pairs of ``SEED``
at 256x512, as ``tests/test_shipped_risk.py`` draws them: per decile of the calibrated risk (1 = the
lowest), the ratio of its mean risk to its pixels' mean absolute error, per kind and pooled (1.00
is a calibrated decile). Different seeds show how much a decile moves between draws; the last
rows say it for this draw: each pooled decile's 5-95 % range over resamplings of whole scenes (a
scene bootstrap: a scene's errors are correlated, a pixel bootstrap would understate the spread).
Usage::

    python training/risk_deciles.py 4051 24 [MODEL]
"""

from __future__ import annotations

import sys

import numpy as np

from stereorisk.evaluation.evaluate import open_dataset
from stereorisk.runtime.predict import DEFAULT_MODEL, Predictor


def deciles(risk: np.ndarray) -> list[np.ndarray]:
    """The pixel indices of each decile of ``risk`` (1-D), lowest first."""
    return np.array_split(np.argsort(risk, kind="stable"), 10)


def ratios(err: np.ndarray, risk: np.ndarray, parts: list[np.ndarray] | None = None,
           weight: np.ndarray | None = None) -> list[float]:
    """Mean risk / mean error in each decile of ``risk`` (1-D arrays over the same pixels; ``parts``:
    :func:`deciles`, computed when not given), with per-pixel ``weight`` where given."""
    parts = deciles(risk) if parts is None else parts
    w = np.ones_like(err, dtype=np.float64) if weight is None else weight
    return [float((risk[q] * w[q]).sum() / max((err[q] * w[q]).sum(), 1e-12)) for q in parts]


def scene_bootstrap(err: np.ndarray, risk: np.ndarray, scene: np.ndarray, rounds: int = 400,
                    seed: int = 0) -> np.ndarray:
    """``[2, 10]``: the 5th and 95th percentiles of each decile's risk / error ratio when the scenes
    (``scene``: each pixel's scene index, 0..S-1) are drawn again with replacement; the deciles stay
    those of the whole draw."""
    rng = np.random.default_rng(seed)
    n = int(scene.max()) + 1
    parts = deciles(risk)
    out = np.empty((rounds, 10))
    for k in range(rounds):
        drawn = np.bincount(rng.integers(0, n, n), minlength=n).astype(np.float64)  # each scene's count
        out[k] = ratios(err, risk, parts, drawn[scene])
    return np.percentile(out, [5, 95], axis=0)


def main() -> None:
    seed, n = int(sys.argv[1]), int(sys.argv[2])
    predictor = Predictor.from_path(sys.argv[3] if len(sys.argv) > 3 else DEFAULT_MODEL, risk=True)
    kinds, scenes = {}, []
    for name in ("synthetic", "photopairs"):
        errs, risks = [], []
        for s in open_dataset(name, None, limit=n, seed=seed, size=(256, 512)):
            gt = np.where(s["valid"] > 0, s["disp"], np.nan)
            disp, risk = predictor.predict(s["left"], s["right"])
            ok = np.isfinite(gt) & (gt > 0)
            errs.append(np.abs(disp - gt)[ok]), risks.append(risk[ok])
            scenes.append(np.full(int(ok.sum()), len(scenes)))
        kinds[name] = (np.concatenate(errs), np.concatenate(risks))
    kinds["pooled"] = tuple(np.concatenate([kinds[k][i] for k in ("synthetic", "photopairs")]) for i in (0, 1))
    for name, (err, risk) in kinds.items():
        print(f"{name:10s} " + " ".join(f"{r:.2f}" for r in ratios(err, risk))
              + f" | mean {risk.mean() / err.mean():.2f}")
    lo, hi = scene_bootstrap(*kinds["pooled"], np.concatenate(scenes))
    for name, row in (("pooled p5", lo), ("pooled p95", hi)):
        print(f"{name:10s} " + " ".join(f"{r:.2f}" for r in row))


if __name__ == "__main__":
    main()
