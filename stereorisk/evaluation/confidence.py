"""The risk map as a confidence: sparsification curves, AUSE / AURG, and the risk-scale calibration.

The network's minimum L1 risk (``stereorisk infer --format risk``) is each pixel's expected absolute
disparity error under its own distribution. Two questions decide whether it is useful:

* **Does it rank errors?** Sparsification (Ilg et al., ECCV 2018; Poggi et al., CVPR 2020): remove
  the fraction ``f`` of pixels the risk calls worst and measure the EPE of the rest, for
  ``f = 0, 0.05, ..., 0.95``. The *oracle* removes the truly largest errors first, a *random* order
  keeps the EPE at its full-image value. AUSE is the area between the risk curve and the oracle's
  (0 = perfect ranking), AURG the area between the random curve and the risk curve (> 0 = better
  than chance). Both are computed per image and averaged over images, as Poggi et al. do; areas use
  the trapezoid rule over ``f`` in ``[0, 0.95]``, so they are in pixels.
* **Is its scale right?** ``risk_scale`` (:func:`fit_risk_scale`) makes the mean risk equal the mean
  absolute error on held-out synthetic scenes; scaling never changes the ranking, so AUSE and AURG
  are the same before and after.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stereorisk.errors import StereoRiskError
from stereorisk.runtime.contract import MAX_RISK_SCALE

FRACTIONS = np.round(np.arange(0.0, 1.0, 0.05), 2)  # removed fraction of pixels: 0, 0.05, ..., 0.95
PLOTS_EXTRA_HINT = "pip install 'stereorisk[plots]'"


def _kept_epe(err_sorted_desc: np.ndarray) -> np.ndarray:
    """EPE of what remains after removing the first ``f * n`` entries, for every ``f`` in FRACTIONS."""
    n = err_sorted_desc.size
    tail = np.cumsum(err_sorted_desc[::-1], dtype=np.float64)[::-1]  # tail[i] = sum of entries i..n-1
    out = []
    for f in FRACTIONS:
        i = min(int(round(f * n)), n - 1)
        out.append(tail[i] / (n - i))
    return np.asarray(out)


def sparsification(err: np.ndarray, risk: np.ndarray) -> dict[str, np.ndarray | float]:
    """Curves and areas for one image: ``err`` and ``risk`` are 1-D arrays over its evaluated pixels (px).

    Returns ``{"risk", "oracle", "random"}`` curves (EPE of the kept pixels at each of
    :data:`FRACTIONS`) and ``ause`` / ``aurg`` (px). A non-finite risk counts as the worst (removed
    first); ties keep the pixel order (a stable sort), so a constant risk map scores like random
    order of the image's raster.
    """
    err = np.asarray(err, np.float64).ravel()
    risk = np.asarray(risk, np.float64).ravel()
    if err.shape != risk.shape or err.size == 0:
        raise StereoRiskError(f"sparsification needs matching non-empty error and risk arrays, got {err.shape} and {risk.shape}")
    risk = np.where(np.isfinite(risk), risk, np.inf)
    by_risk = err[np.argsort(-risk, kind="stable")]
    by_err = np.sort(err)[::-1]
    curves = {"risk": _kept_epe(by_risk), "oracle": _kept_epe(by_err), "random": np.full(len(FRACTIONS), err.mean())}
    step = float(FRACTIONS[1] - FRACTIONS[0])
    area = lambda y: float(step * (y.sum() - 0.5 * (y[0] + y[-1])))  # noqa: E731 - the trapezoid rule
    return {**curves, "ause": area(curves["risk"] - curves["oracle"]), "aurg": area(curves["random"] - curves["risk"])}


def summarise(per_image: list[dict]) -> dict:
    """Mean curves and mean AUSE / AURG over images (each a :func:`sparsification` result), plus the
    mean risk and mean absolute error over all pixels (``mean_risk_px``, ``mean_error_px``) when the
    entries carry ``risk_sum`` / ``err_sum`` / ``pixels``."""
    if not per_image:
        raise StereoRiskError("no image with a risk map and ground truth to build sparsification curves from")
    out = {"fractions": FRACTIONS.tolist(), "images": len(per_image)}
    for k in ("risk", "oracle", "random"):
        out[k] = np.mean([p[k] for p in per_image], axis=0).tolist()
    out["ause"] = float(np.mean([p["ause"] for p in per_image]))
    out["aurg"] = float(np.mean([p["aurg"] for p in per_image]))
    pixels = sum(p.get("pixels", 0) for p in per_image)
    if pixels:
        out["pixels"] = pixels  # so that means of several sets can be pooled
        out["mean_risk_px"] = sum(p["risk_sum"] for p in per_image) / pixels
        out["mean_error_px"] = sum(p["err_sum"] for p in per_image) / pixels
    if pixels and all("kept" in p for p in per_image):  # what --max-risk T keeps, pooled over pixels
        out["max_risk"] = {}
        for t in RISK_THRESHOLDS:
            n, e = (sum(p["kept"][t][i] for p in per_image) for i in (0, 1))
            out["max_risk"][f"{t:g}"] = {"density": 100.0 * n / pixels, "EPE": e / n if n else float("nan")}
    return out


# --max-risk thresholds (px) whose kept density and EPE eval reports
RISK_THRESHOLDS = (0.5, 1.0, 2.0, 3.0)


def image_entry(err: np.ndarray, risk: np.ndarray) -> dict:
    """:func:`sparsification` of one image plus the sums :func:`summarise` needs for the means and
    for what ``--max-risk T`` keeps (:data:`RISK_THRESHOLDS`)."""
    entry = sparsification(err, risk)
    finite = np.isfinite(risk)
    entry.update(pixels=int(err.size), err_sum=float(np.sum(err, dtype=np.float64)),
                 risk_sum=float(np.sum(np.where(finite, risk, 0.0), dtype=np.float64)),
                 kept={t: (int(np.sum(k := finite & (risk <= t))), float(np.sum(err[k], dtype=np.float64)))
                       for t in RISK_THRESHOLDS})
    return entry


def fit_risk_scale(err_sum: float, risk_sum: float) -> float:
    """The factor that makes the mean risk equal the mean absolute error (sums over the same pixels)."""
    if not (np.isfinite(err_sum) and np.isfinite(risk_sum)) or risk_sum <= 0 or err_sum < 0:
        raise StereoRiskError(f"cannot fit a risk scale from error sum {err_sum} and risk sum {risk_sum}")
    return float(err_sum / risk_sum)


RISK_TABLE_KNOTS = 64  # equal-count bins of the raw risk: 131k pixels each on 64 scenes of 256x512


def isotonic(y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The non-decreasing sequence closest to ``y`` in weighted least squares (weights ``w`` > 0):
    pool-adjacent-violators, ``O(n)`` merges."""
    vals, wts, sizes = [], [], []
    for yi, wi in zip(np.asarray(y, np.float64), np.asarray(w, np.float64)):
        vals.append(yi), wts.append(wi), sizes.append(1)
        while len(vals) > 1 and vals[-2] > vals[-1]:  # a violation: pool the last two blocks
            v, ww, n = vals.pop(), wts.pop(), sizes.pop()
            vals[-1] = (vals[-1] * wts[-1] + v * ww) / (wts[-1] + ww)
            wts[-1] += ww
            sizes[-1] += n
    return np.repeat(vals, sizes)


def fit_risk_table(risk: np.ndarray, err: np.ndarray, knots: int = RISK_TABLE_KNOTS) -> tuple[list[float], list[float]]:
    """A strictly increasing map from the raw risk (px) to the expected absolute error (px), so that
    the calibrated risk ranks pixels exactly as the raw risk does; returns ``(raw, error)`` knots,
    both strictly increasing, applied with :func:`apply_risk_table` (linear between knots).

    The pixels split into ``knots`` equal-count bins of raw risk; each bin's mean error is made
    non-decreasing by :func:`isotonic` (weighted by its pixels). Isotonic regression is a step
    function: a run of bins it pools gets one value, and read as knots it would give every pixel
    of that run the same calibrated risk (21 of 64 knots at one value on the second shipped model,
    65 % of a sample pair's pixels at exactly 4.11 px). So each pooled block becomes one knot, at
    its pixels' mean raw risk and its mean error, and the map interpolates linearly between block
    centres (a monotone piecewise-linear fit: strictly increasing, the block means kept). Beyond the
    first and last centres it continues with the end segments' slopes, to raw risk 0 (floored at
    half the first value) and to twice the largest raw risk seen (capped at ``MAX_DISP_LIMIT``),
    so the pixels of the end blocks are not all one value either."""
    from stereorisk.runtime.contract import MAX_DISP_LIMIT

    ok = np.isfinite(risk) & np.isfinite(err)
    risk, err = np.asarray(risk, np.float64)[ok], np.asarray(err, np.float64)[ok]
    if risk.size < knots:
        raise StereoRiskError(f"{risk.size} scored pixels are too few to fit a {knots}-knot risk table")
    order = np.argsort(risk, kind="stable")
    bins = np.array_split(order, knots)
    x = np.array([risk[b].mean() for b in bins])
    w = np.array([b.size for b in bins], np.float64)
    y = isotonic(np.array([err[b].mean() for b in bins]), w)
    # pooled blocks (equal values after the fit) -> one knot each, at the weighted mean raw risk
    starts = np.flatnonzero(np.concatenate([[True], np.diff(y) > 1e-12]))
    bx = np.add.reduceat(x * w, starts) / np.add.reduceat(w, starts)
    by = y[starts]
    keep = np.concatenate([[True], np.diff(bx) > 1e-6])  # ties in raw risk: one knot
    bx, by = bx[keep], by[keep]
    if bx.size < 2:  # the error does not grow with the raw risk anywhere: one value is all the fit can say
        return [float(risk.min()), float(max(risk.max(), risk.min() + 1e-3))], [float(by[0])] * 2
    lo_slope, hi_slope = (by[1] - by[0]) / (bx[1] - bx[0]), (by[-1] - by[-2]) / (bx[-1] - bx[-2])
    if bx[0] > 1e-6:
        bx, by = np.concatenate([[0.0], bx]), np.concatenate([[max(by[0] - lo_slope * bx[0], 0.5 * by[0])], by])
    top = min(2.0 * float(risk.max()), MAX_DISP_LIMIT)
    if top > bx[-1] + 1e-6:
        bx, by = np.append(bx, top), np.append(by, min(by[-1] + hi_slope * (top - bx[-1]), MAX_DISP_LIMIT))
    return bx.tolist(), by.tolist()


def apply_risk_table(risk: np.ndarray, table: tuple) -> np.ndarray:
    """Raw risk ``[H,W]`` (px) -> expected absolute error (px) through a :func:`fit_risk_table` table:
    linear between knots, the end values beyond them; float32."""
    raw, error = table
    return np.interp(risk, raw, error).astype(np.float32)


def tail_residuals(median: np.ndarray, lower: np.ndarray, upper: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each tail's conformity scores over scored pixels (1-D arrays, px / px): how many of the raw
    half-widths the ground truth lies beyond the median, ``(median - gt) / (median - lower)`` below
    and ``(gt - median) / (upper - median)`` above (half-widths clamped to at least 1e-3 px)."""
    down = (median - gt) / np.maximum(median - lower, 1e-3)
    up = (gt - median) / np.maximum(upper - median, 1e-3)
    return down.astype(np.float32), up.astype(np.float32)


def fit_interval_scale(down: np.ndarray, up: np.ndarray, level: float) -> tuple[float, float]:
    """Split conformal widths of the two tails for a central ``level``: ``s`` such that at most
    ``(1 - level) / 2`` of the calibration pixels lie beyond ``median -+ s * half-width`` on each side
    (the ``ceil((n + 1)(1 - a)) / n`` empirical quantile of each tail's scores, a = (1 - level) / 2;
    Vovk et al., split conformal prediction), floored at 1e-3 and capped at ``MAX_RISK_SCALE``."""
    a = 0.5 * (1.0 - level)
    out = []
    for scores in (down, up):
        scores = scores[np.isfinite(scores)]
        if scores.size == 0:
            raise StereoRiskError("no scored pixel to calibrate the interval on")
        k = min(scores.size, int(np.ceil((scores.size + 1) * (1.0 - a)))) - 1
        out.append(float(np.clip(np.partition(scores, k)[k], 1e-3, MAX_RISK_SCALE)))
    return out[0], out[1]


RELIABILITY_LEVELS = (0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99)  # the levels a calibration tabulates


def fit_interval_levels(down: np.ndarray, up: np.ndarray, level: float,
                        levels: tuple[float, ...] = RELIABILITY_LEVELS) -> list[tuple[float, float, float]]:
    """``(level, lower width, upper width)`` for each of ``levels`` and the model's own ``level``:
    the calibrated central interval at each, as widths of the same raw half-widths (those of the
    ``level`` quantile maps the tail scores ``down``/``up`` were computed from, :func:`tail_residuals`).
    Fitted like :func:`fit_interval_scale`; sorted by level, widths non-decreasing with it."""
    grid = sorted({round(float(v), 6) for v in (*levels, level)})
    return [(v, *fit_interval_scale(down, up, v)) for v in grid]


def level_ratios(levels, scale: tuple[float, float]) -> list[tuple[float, float, float]]:
    """A level table (:func:`fit_interval_levels`) relative to the widths ``scale`` a run already
    applied to its ``lower``/``upper`` maps: ``(level, lower factor, upper factor)`` on those maps."""
    return [(float(v), float(lo) / scale[0], float(hi) / scale[1]) for v, lo, hi in levels]


def plot_reliability(levels: list[dict] | None, risk_bins: list[dict] | None, path: Path, title: str,
                     exclusive: bool = False) -> Path:
    """A reliability diagram as a PNG at ``path``: the interval's stated level against the share of
    ground truth inside it (``levels``: ``{"level", "coverage" %}`` rows, from
    :func:`~stereorisk.evaluation.metrics.level_coverage`), and the risk map's stated expected error
    against the mean error of the pixels given it (``risk_bins``, from
    :func:`~stereorisk.evaluation.metrics.risk_reliability`); on the diagonal = calibrated."""
    plt = _pyplot()
    from stereorisk.io import atomic_path

    panels = [p for p in (("levels", levels), ("risk", risk_bins)) if p[1]]
    if not panels:
        raise StereoRiskError("`plots`: no interval and no finite risk to draw a reliability diagram from")
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 4.2), dpi=120, squeeze=False)
    for ax, (kind, rows) in zip(axes[0], panels):
        if kind == "levels":
            x = [100 * r["level"] for r in rows]
            ax.plot([0, 100], [0, 100], "--", color="0.5", label="calibrated")
            ax.plot(x, [r["coverage"] for r in rows], "-o", color="tab:blue", label="observed")
            ax.set_xlim(min(x) - 10, 100)
            ax.set_ylim(min(min(x) - 10, min(r["coverage"] for r in rows) - 5), 100)
            ax.set_xlabel("stated level of the central interval (%)")
            ax.set_ylabel("ground truth inside it (%)")
        else:
            pred, err = [r["mean_risk"] for r in rows], [r["mean_error"] for r in rows]
            # log-log: risks span 0.1-50 px, and the small ones are the ones --max-risk keeps
            lo = max(min(min(pred), min(err)) * 0.7, 1e-3)
            top = max(max(pred), max(err)) * 1.4
            ax.plot([lo, top], [lo, top], "--", color="0.5", label="calibrated")
            ax.plot(pred, err, "-o", color="tab:orange", label="observed (bins of the risk)")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("stated risk = expected |error| (px)")
            ax.set_ylabel("mean |error| of those pixels (px)")
            ax.set_xlim(lo, top)
            ax.set_ylim(lo, top)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left")
    fig.suptitle(title)
    fig.tight_layout()
    with atomic_path(path, exclusive=exclusive) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")  # files only, never a window
        import matplotlib.pyplot as plt
    except ImportError:
        raise StereoRiskError(f"`plots` needs matplotlib: {PLOTS_EXTRA_HINT}") from None
    return plt


def plot_sparsification(summary: dict, path: Path, title: str, exclusive: bool = False) -> Path:
    """Write the mean sparsification curves of ``summary`` (:func:`summarise`) as a PNG at ``path``
    (``exclusive``: a file created there meanwhile is a ``FileExistsError``, never replaced)."""
    plt = _pyplot()
    from stereorisk.io import atomic_path

    x = 100 * np.asarray(summary["fractions"])
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    ax.plot(x, summary["random"], "--", color="0.5", label="random order")
    ax.plot(x, summary["risk"], "-o", ms=3, color="tab:blue", label=f"risk map (AUSE {summary['ause']:.2f}, AURG {summary['aurg']:.2f} px)")
    ax.plot(x, summary["oracle"], "-", color="tab:green", label="oracle (true errors)")
    ax.set_xlabel("pixels removed, riskiest first (%)")
    ax.set_ylabel("EPE of the remaining pixels (px)")
    ax.set_title(title)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    with atomic_path(path, exclusive=exclusive) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path


CALIBRATION_SEED = 7_000_001  # synthetic scenes of its own: not training (2024), validation or the model card (2026)
