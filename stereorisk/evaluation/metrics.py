"""Benchmark metrics, computed the way each benchmark computes them. Pure functions over arrays.

All disparities are ``[H,W]`` float arrays in pixels of the evaluated resolution; masks are bool.

- KITTI 2015 (devkit): outlier = ``|d - gt| > 3`` AND ``|d - gt| / |gt| > 0.05``; D1-bg / D1-fg /
  D1-all (``obj_map`` 0 = background, > 0 = foreground) for Noc (``disp_noc_0``) and All
  (``disp_occ_0``); errors and pixel counts are **pooled over all images**, then divided. Invalid
  predictions are filled first as the devkit's ``interpolateBackground`` does; the density of the
  original prediction is reported as the devkit does: the share of ground-truth (All) pixels that
  hold a valid estimate.
- KITTI 2012 (devkit): Out-Noc / Out-All at 2, 3, 4, 5 px (``|d - gt| > t``) and Avg-Noc / Avg-All
  (mean absolute error); **each image's value first, then the mean over images**; same hole filling.
- SceneFlow: EPE and > 0.5 / 1 / 2 / 3 px over ``0 < gt < max_disp``; per-image values averaged over
  images, as the public SceneFlow test loops (PSMNet, GwcNet, ACVNet) do.
- Middlebury 2014: bad 0.5 / 1 / 2 / 4 (%) and avgerr, Noc (non-occluded mask) and All (finite GT),
  per image then averaged, at the resolution that was evaluated (Q/H/F), with no rescaling; and as
  the v3 server scores it (``eval middlebury --official``, :func:`middlebury_sdk`): upsampled to full
  resolution by the SDK's rules, invalid pixels bad, the table's scene weights.
- ETH3D two-view: as its evaluation program scores each image (:func:`eth3d_image`: coverage,
  bad 0.5 / 1 / 2 / 4 % of the estimated pixels, avgerr, rms, A50-A99), averaged over images.
- Synthetic: EPE, bad-1/2/3 (%), Noc and All, pooled over pixels.
- A sparse method (SGBM) also reports its own matches before hole filling: their density among
  the scored pixels (All) and EPE / bad-1/2/3 over them (``own_matches``).
- Every dataset, beside its own metrics: EPE and bad-1/2/3 by ground-truth disparity band (0-32,
  32-64, 64-128, 128-192 and 192+ px), pooled over the pixels each benchmark scores (All) and the
  non-occluded ones (Noc, where the dataset has the mask). No benchmark defines this; it shows where in the range a model fails (the range of a grid, near objects).
- Every dataset: the share of phantom near points (``phantoms``), pixels predicted more than 1.25x
  + 5 px beyond the nearest surface of the scene's ground truth (issue 34; no benchmark defines it):
  what a robot would brake for that is not there.

Non-finite predictions (NaN, inf) are errors everywhere: KITTI fills them as holes (and counts them
against the density, as the devkit does); ETH3D leaves them out and reports ``coverage``, as its
program does; the other benchmarks count them as bad at every threshold, leave them out of the mean
error and report their share as ``invalid`` (%), the Middlebury SDK's rule.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from stereorisk.errors import StereoRiskError
from stereorisk.holefill import is_valid_prediction, kitti_fill_holes  # also metrics' API

KITTI_ABS, KITTI_REL = 3.0, 0.05


def kitti_outliers(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """KITTI 2015 outlier map: ``|d-gt| > 3`` and ``|d-gt| / |gt| > 5 %`` (both strict)."""
    err = np.abs(pred - gt)
    return (err > KITTI_ABS) & (err > KITTI_REL * np.abs(gt))


def kitti15(samples: Iterable[dict]) -> dict:
    """KITTI 2015 D1 metrics.

    Each sample: ``pred`` (may hold invalid values: <= 0 or non-finite), ``gt_occ``, ``gt_noc``
    (0 = no GT) and ``obj_map``; optionally ``filled``, ``kitti_fill_holes(pred)`` where the caller
    already has it. Returns ``{"metrics": {"noc": {"D1-bg", "D1-fg", "D1-all"},
    "all": {...}}, "density": %, "pixels": {...}}`` with D1 in percent, pooled over images.
    """
    counts = {r: {k: [0, 0] for k in ("bg", "fg", "all")} for r in ("noc", "all")}
    density = [0, 0]
    for s in samples:
        filled = _kitti_prepare(s, density)
        fg = np.asarray(s["obj_map"]) > 0
        for region, gt in (("noc", s["gt_noc"]), ("all", s["gt_occ"])):
            gt = np.asarray(gt, np.float32)
            has = gt > 0
            out = kitti_outliers(filled, gt) & has
            for key, sel in (("bg", has & ~fg), ("fg", has & fg), ("all", has)):
                counts[region][key][0] += int((out & sel).sum())
                counts[region][key][1] += int(sel.sum())
    names = {"bg": "D1-bg", "fg": "D1-fg", "all": "D1-all"}
    metrics = {r: {names[k]: _pct(*counts[r][k]) for k in names} for r in counts}
    return {"metrics": metrics, "density": _pct(*density),
            "pixels": {r: {names[k]: counts[r][k][1] for k in names} for r in counts}}


def kitti12(samples: Iterable[dict], thresholds: tuple[int, ...] = (2, 3, 4, 5)) -> dict:
    """KITTI 2012: ``Out-t`` (%) and ``Avg`` (px) for ``noc`` and ``all``; per image, then averaged.

    Each sample: ``pred``, ``gt_occ``, ``gt_noc`` (0 = no GT); optionally ``filled`` as for :func:`kitti15`.
    """
    per_image: dict[str, dict[str, list[float]]] = {r: {} for r in ("noc", "all")}
    density = [0, 0]
    for s in samples:
        filled = _kitti_prepare(s, density)
        for region, gt in (("noc", s["gt_noc"]), ("all", s["gt_occ"])):
            gt = np.asarray(gt, np.float32)
            has = gt > 0
            if not has.any():
                continue
            err = np.abs(filled - gt)[has]
            for t in thresholds:
                per_image[region].setdefault(f"Out-{t}", []).append(100.0 * float((err > t).mean()))
            per_image[region].setdefault("Avg", []).append(float(err.mean()))
    metrics = {r: {k: float(np.mean(v)) for k, v in m.items()} for r, m in per_image.items()}
    return {"metrics": metrics, "density": _pct(*density)}


def _bad_and_avg(samples: Iterable[dict], thresholds: tuple[float, ...], *, pooled: bool, rms: bool,
                 epe_name: str, regions: tuple[str, ...]) -> dict:
    """Shared by SceneFlow, Middlebury, ETH3D and synthetic: ``bad-t`` (%) and mean error per region.

    Each sample: ``pred``, ``gt`` and one bool mask per region name (``mask_<region>``).
    """
    sums: dict[str, dict[str, float]] = {r: {} for r in regions}
    per: dict[str, dict[str, list[float]]] = {r: {} for r in regions}
    for s in samples:
        pred, gt = np.asarray(s["pred"], np.float64), np.asarray(s["gt"], np.float64)
        for r in regions:
            mask = np.asarray(s[f"mask_{r}"], bool)
            if not mask.any():
                continue
            err = np.abs(pred - gt)[mask]
            # A non-finite prediction is a wrong one (NaN > t is False, which would score it as
            # perfect): the Middlebury SDK's rule, bad at every threshold and left out of the mean
            # error, with its share reported as "invalid".
            finite = np.isfinite(err)
            ok = err[finite]
            vals = {epe_name: ok.sum(), "n": err.size, "n_valid": ok.size, "invalid": float((~finite).sum())}
            for t in thresholds:
                vals[f"bad-{t:g}"] = float((~finite).sum() + (ok > t).sum())
            if rms:
                vals["rms"] = float((ok**2).sum())
            for k, v in vals.items():
                sums[r][k] = sums[r].get(k, 0.0) + float(v)
                if k not in ("n", "n_valid"):
                    per[r].setdefault(k, []).append(_finish(k, float(v), err.size, ok.size, epe_name))
    out: dict[str, dict[str, float]] = {}
    for r in regions:
        if pooled:
            n, n_valid = sums[r].get("n", 0.0), sums[r].get("n_valid", 0.0)
            out[r] = {k: _finish(k, v, n, n_valid, epe_name) for k, v in sums[r].items() if k not in ("n", "n_valid")}
        else:
            out[r] = {k: float(np.nanmean(v)) if not np.isnan(v).all() else float("nan") for k, v in per[r].items()}
        keys = [epe_name] + [f"bad-{t:g}" for t in thresholds] + (["rms"] if rms else []) + ["invalid"]
        out[r] = {k: out[r][k] for k in keys if k in out[r]}
    return {"metrics": out}


def _finish(key: str, total: float, n: float, n_valid: float, epe_name: str) -> float:
    """Mean error and rms over the finite predictions (NaN when there is none), counts as % of all."""
    if key in (epe_name, "rms"):
        if n_valid == 0:
            return float("nan")
        return total / n_valid if key == epe_name else float(np.sqrt(total / n_valid))
    return 100.0 * total / n if n else float("nan")


def sceneflow_mask(gt: np.ndarray, max_disp: float = 192.0) -> np.ndarray:
    """The pixels SceneFlow scores: ``0 < gt < max_disp`` (px), finite."""
    return np.isfinite(gt) & (gt > 0) & (gt < max_disp)


def sceneflow(samples: Iterable[dict], max_disp: float = 192.0) -> dict:
    """SceneFlow: ``EPE`` (px) and ``bad-0.5/1/2/3`` (%) over ``0 < gt < max_disp``; per-image mean.

    Each sample: ``pred``, ``gt``.
    """
    def prep(s):
        gt = np.asarray(s["gt"], np.float32)
        return {"pred": s["pred"], "gt": gt, "mask_all": sceneflow_mask(gt, max_disp)}

    return _bad_and_avg((prep(s) for s in samples), (0.5, 1, 2, 3), pooled=False, rms=False, epe_name="EPE",
                        regions=("all",))


def middlebury(samples: Iterable[dict]) -> dict:
    """Middlebury 2014: ``avgerr`` (px) and ``bad-0.5/1/2/4`` (%) for ``noc`` and ``all``; per-image mean.
    Plus ``bad-3``, which the online table does not list but stereo papers often report.

    Each sample: ``pred``, ``gt`` (inf = unknown), ``noc`` (bool non-occluded mask).
    """
    return _bad_and_avg((_noc_all(s) for s in samples), (0.5, 1, 2, 3, 4), pooled=False, rms=False,
                        epe_name="avgerr", regions=("noc", "all"))


QUANTILES = (0.5, 0.9, 0.95, 0.99)  # A50, A90, A95, A99: the error quantiles of both servers' tables
SERVER_THRESHOLDS = (0.5, 1.0, 2.0, 4.0)  # px; Middlebury: at full resolution


def error_quantiles(abs_err: np.ndarray) -> dict[str, float]:
    """``A50 ... A99`` (px) of absolute errors as ETH3D's two-view program takes them: the sorted
    errors at index ``floor(n * q)``, ``n * q`` in float32 as it computes it (``size() * 0.9f``)."""
    e = np.sort(np.asarray(abs_err, np.float32).ravel())
    n = np.float32(e.size)
    return {f"A{round(100 * q)}": float(e[int(np.floor(n * np.float32(q)))]) for q in QUANTILES}


def eth3d_image(pred: np.ndarray, gt: np.ndarray, nocc: np.ndarray) -> dict[str, dict[str, float]]:
    """One image as ETH3D's two-view evaluation program scores it (github.com/ETH3D/two-view-evaluation,
    ``src/main.cc``, ``ComputeMetrics``), for ``noc`` (``mask0nocc.png`` == 255) and ``all``:

    - a pixel has ground truth where ``gt`` is finite (and, for ``noc``, the mask is 255);
    - of those, the prediction counts where it is finite and ``|d| <= width``; the others are left
      out of every metric and lower ``coverage`` (estimated / ground-truth pixels, exactly 1 when all);
    - ``bad-T`` (%): the share of the *estimated* pixels with ``|d - gt| > T`` (float32, as the
      program compares), T = 0.5, 1, 2, 4; ``avgerr`` and ``rms`` (px) over them, and
      :func:`error_quantiles`; no estimate at all: bad 100 %, the others inf (its "worst result").

    ``pred``, ``gt``: float ``[H,W]`` px; ``nocc``: the mask's values (uint8) or bool (True = 255)."""
    pred, gt = np.asarray(pred, np.float32), np.asarray(gt, np.float32)
    nocc = np.asarray(nocc) == (True if np.asarray(nocc).dtype == bool else 255)
    width = pred.shape[1]
    out = {}
    for region, mask in (("noc", nocc), ("all", None)):
        has = np.isfinite(gt) if mask is None else np.isfinite(gt) & mask
        est = has & np.isfinite(pred) & (np.abs(pred) <= width)
        err = np.abs(pred[est] - gt[est])
        n_gt, n = int(has.sum()), int(est.sum())
        m: dict[str, float] = {"coverage": 1.0 if n == n_gt else (n / n_gt if n_gt else float("nan"))}
        if n:
            m.update({f"bad-{t:g}": 100.0 * float((err > np.float32(t)).sum()) / n for t in SERVER_THRESHOLDS})
            m["avgerr"] = float(err.astype(np.float64).sum() / n)
            m["rms"] = float(np.sqrt((err * err).astype(np.float64).sum() / n))
            m.update(error_quantiles(err))
        else:
            m.update({f"bad-{t:g}": 100.0 for t in SERVER_THRESHOLDS})
            m.update({k: float("inf") for k in ("avgerr", "rms", *(f"A{round(100 * q)}" for q in QUANTILES))})
        out[region] = m
    return out


def eth3d(samples: Iterable[dict]) -> dict:
    """ETH3D two-view as its evaluation program scores each image (:func:`eth3d_image`): coverage,
    ``bad-0.5/1/2/4`` (%), ``avgerr``, ``rms`` and A50-A99 for ``noc`` and ``all``, each the mean of
    the images' values (the leaderboard's average over its scenes). Each sample: ``pred``, ``gt``
    (inf = unknown), ``noc`` (bool non-occluded mask)."""
    per: dict[str, list[dict[str, float]]] = {"noc": [], "all": []}
    for s in samples:
        for region, m in eth3d_image(s["pred"], s["gt"], s["noc"]).items():
            per[region].append(m)
    return {"metrics": {r: {k: float(np.mean([m[k] for m in ms])) for k in ms[0]} for r, ms in per.items() if ms}}


def middlebury_sdk(pred: np.ndarray, gt: np.ndarray, nocc: np.ndarray, ndisp: float) -> dict[str, dict[str, float]]:
    """One MiddEval3 scene scored as the v3 evaluation scores every resolution, at **full** resolution,
    with the SDK's rules (``MiddEval3/code/evaldisp.cpp``):

    - ``pred`` at F, H or Q (``[h,w]`` px of that resolution), ``gt`` and ``nocc`` at F: the full
      size must be exactly 1, 2 or 4 times the prediction's (else a StereoRiskError, as the SDK refuses);
      the prediction is upsampled by pixel replication and its values multiplied by that scale
      (``scale * disp(x / scale, y / scale)``);
    - a valid (non-inf) value is clipped to ``[0, scale * ndisp]`` (``ndisp`` of the prediction's
      resolution, from its ``calib.txt``); ``+inf`` is invalid (a sparse map's hole); NaN, which the
      server refuses in a submission, counts as invalid here;
    - ground truth ``inf`` is not scored; ``noc`` scores where ``mask0nocc`` is 255, ``all`` every pixel;
    - ``bad-T`` (%, T = 0.5, 1, 2, 4 px at full resolution): the SDK's "totbad", bad valid pixels
      plus invalid ones over all scored pixels; ``invalid`` (%) their share; ``avgerr`` and ``rms``
      (px at full resolution) over the valid pixels (``serr / (n - invalid)``); A50-A99 over them
      too (:func:`error_quantiles`; the SDK prints no quantiles, ETH3D's rule, whose table copies
      Middlebury's)."""
    pred, gt = np.asarray(pred, np.float32), np.asarray(gt, np.float32)
    (h, w), (H, W) = pred.shape, gt.shape
    scale = W // w if w else 0
    if scale not in (1, 2, 4) or scale * w != W or scale * h != H:
        raise StereoRiskError(f"a {w}x{h} map cannot be scored against {W}x{H} ground truth: the full size must be "
                              "exactly 1, 2 or 4 times the map's (MiddEval3's F, H, Q)")
    d = np.float32(scale) * np.repeat(np.repeat(pred, scale, axis=0), scale, axis=1)
    valid = np.isfinite(d) | np.isneginf(d)  # -inf is a value (clipped to 0), +inf and NaN are not
    d = np.where(valid, np.clip(np.where(valid, d, 0), 0, np.float32(scale * ndisp)), np.inf).astype(np.float32)
    nocc = np.asarray(nocc) == (True if np.asarray(nocc).dtype == bool else 255)
    out = {}
    for region, mask in (("noc", nocc), ("all", None)):
        scored = gt != np.inf if mask is None else (gt != np.inf) & mask
        n = int(scored.sum())
        ok = scored & valid
        invalid = n - int(ok.sum())
        err = np.abs(d[ok] - gt[ok])
        m = {f"bad-{t:g}": 100.0 * (float((err > np.float32(t)).sum()) + invalid) / n if n else float("nan")
             for t in SERVER_THRESHOLDS}
        m["invalid"] = 100.0 * invalid / n if n else float("nan")
        m["avgerr"] = float(err.astype(np.float64).mean()) if err.size else float("nan")
        m["rms"] = float(np.sqrt((err.astype(np.float64) ** 2).mean())) if err.size else float("nan")
        m.update(error_quantiles(err) if err.size else {f"A{round(100 * q)}": float("nan") for q in QUANTILES})
        out[region] = m
    return out


def weighted_mean(per_scene: dict[str, dict[str, dict[str, float]]], weights: dict[str, float]) -> dict[str, dict[str, float]]:
    """``{region: {metric: sum_s w_s m_s / sum_s w_s}}`` over the scenes of ``per_scene`` (the v3
    table's weighted average; scenes absent from ``weights`` weigh 0, a subset is renormalised)."""
    names = [s for s in per_scene if weights.get(s, 0) > 0]
    total = sum(weights[s] for s in names)
    if not names:
        return {}
    first = per_scene[names[0]]
    return {r: {k: sum(weights[s] * per_scene[s][r][k] for s in names) / total for k in first[r]} for r in first}


def synthetic(samples: Iterable[dict]) -> dict:
    """Synthetic: ``EPE`` (px) and ``bad-1/2/3`` (%) for ``noc`` and ``all``, pooled over pixels."""
    return _bad_and_avg((_noc_all(s) for s in samples), (1, 2, 3), pooled=True, rms=False, epe_name="EPE",
                        regions=("noc", "all"))


def scored_pixels(s: dict) -> tuple[np.ndarray, np.ndarray]:
    """``(gt float32, scored bool)`` of a band / own-match sample: its ``mask`` where the ground truth
    is finite and > 0 (never scored otherwise)."""
    gt = np.asarray(s["gt"], np.float32)
    return gt, np.asarray(s["mask"], bool) & np.isfinite(gt) & (gt > 0)


def own_matches(samples: Iterable[dict], thresholds: tuple[float, ...] = (1, 2, 3)) -> dict:
    """A sparse method's own matches, before its holes were filled: ``density`` (% of the scored
    pixels it matched) and ``EPE`` (px) / ``bad-t`` (%) over those matched pixels, pooled.

    Each sample: ``pred``, ``gt`` ``[H,W]`` (px), ``mask`` (the scored pixels) and ``matched`` (bool:
    the method produced a value there). Shows what hole filling hides in a dense score (SGBM).
    """
    counts = [0, 0]

    def split(s):
        gt, scored = scored_pixels(s)
        matched = scored & np.asarray(s["matched"], bool)
        counts[0] += int(matched.sum())
        counts[1] += int(scored.sum())
        return {"pred": s["pred"], "gt": np.where(scored, gt, 0), "mask_matched": matched}

    scored = _bad_and_avg((split(s) for s in samples), thresholds, pooled=True, rms=False, epe_name="EPE",
                          regions=("matched",))["metrics"]["matched"]
    keys = ["EPE", *(f"bad-{t:g}" for t in thresholds)]  # NaN where nothing was matched
    return {"density": _pct(*counts), **{k: scored.get(k, float("nan")) for k in keys}, "pixels": counts[0]}


DISPARITY_BANDS = (0.0, 32.0, 64.0, 128.0, 192.0)  # px; the last band is open: 192+


def band_names(edges: tuple[float, ...] = DISPARITY_BANDS) -> list[str]:
    """``["0-32", "32-64", "64-128", "128-192", "192+"]`` for the default edges."""
    return [f"{lo:g}-{hi:g}" for lo, hi in zip(edges, edges[1:])] + [f"{edges[-1]:g}+"]


def by_disparity_band(samples: Iterable[dict], edges: tuple[float, ...] = DISPARITY_BANDS,
                      thresholds: tuple[float, ...] = (1, 2, 3)) -> dict:
    """EPE (px) and ``bad-t`` (%) by ground-truth disparity band ``lo <= gt < hi``, pooled over pixels.

    Each sample: ``pred`` and ``gt`` ``[H,W]`` (px) and ``mask`` (bool, the pixels to score; pixels
    with non-finite or non-positive ground truth are never scored). A non-finite prediction is bad at
    every threshold and left out of the EPE (as everywhere here). Returns ``{band: {"EPE", "bad-1",
    ..., "invalid", "pixels", "share"}}`` (share: % of all scored pixels) for the bands that hold pixels.
    """
    names = band_names(edges)
    bounds = list(zip(edges, (*edges[1:], np.inf)))
    counts = dict.fromkeys(names, 0)

    def split(s):
        gt, scored = scored_pixels(s)
        out = {"pred": s["pred"], "gt": np.where(scored, gt, 0)}
        for name, (lo, hi) in zip(names, bounds):
            out[f"mask_{name}"] = m = scored & (gt >= lo) & (gt < hi)
            counts[name] += int(m.sum())
        return out

    scored = _bad_and_avg((split(s) for s in samples), thresholds, pooled=True, rms=False, epe_name="EPE",
                          regions=tuple(names))["metrics"]
    total = sum(counts.values())
    return {n: {**scored[n], "pixels": counts[n], "share": _pct(counts[n], total)} for n in names if counts[n]}


def interval_coverage(samples: Iterable[dict], edges: tuple[float, ...] = DISPARITY_BANDS) -> dict:
    """How often the ground truth lies inside a predicted interval, pooled over pixels.

    Each sample: ``lower``, ``upper``, ``gt`` ``[H,W]`` (px) and ``mask`` (the scored pixels; as for
    :func:`by_disparity_band`, ground truth that is not finite and > 0 is never scored). A pixel is
    covered when ``lower <= gt <= upper``; a non-finite end covers nothing. Returns
    ``{"coverage": %, "mean_width": px, "below": %, "above": %, "pixels": n, "bands": {band: {...}}}``
    (below/above: the ground truth beyond the lower/upper end, the two tails' misses)."""
    names = band_names(edges)
    bounds = list(zip(edges, (*edges[1:], np.inf)))
    acc = {n: np.zeros(5) for n in ("all", *names)}  # covered, below, above, width sum (finite), pixels

    for s in samples:
        gt, scored = scored_pixels(s)
        lo, hi = np.asarray(s["lower"], np.float64), np.asarray(s["upper"], np.float64)
        finite = np.isfinite(lo) & np.isfinite(hi)
        inside, below, above = (lo <= gt) & (gt <= hi) & finite, finite & (gt < lo), finite & (gt > hi)
        width = np.where(finite, hi - lo, 0.0)
        for name, m in (("all", scored), *((n, scored & (gt >= a) & (gt < b)) for n, (a, b) in zip(names, bounds))):
            acc[name] += (inside[m].sum(), below[m].sum(), above[m].sum(), width[m].sum(), m.sum())

    def summary(a: np.ndarray) -> dict:
        covered, below, above, width, n = a
        return {"coverage": _pct(covered, n), "below": _pct(below, n), "above": _pct(above, n),
                "mean_width": float(width / n) if n else float("nan"), "pixels": int(n)}

    return {**summary(acc["all"]), "bands": {n: summary(acc[n]) for n in names if acc[n][4]}}


def level_coverage(samples: Iterable[dict], ratios: list[tuple[float, float, float]]) -> list[dict]:
    """The share of ground truth inside the central interval at each of several levels, pooled over
    pixels (a reliability diagram's points).

    Each sample: ``median``, ``lower``, ``upper``, ``gt`` ``[H,W]`` (px) and ``mask`` (the scored
    pixels, as for :func:`interval_coverage`). ``ratios``: ``(level, lower factor, upper factor)``
    rows; the interval at a level is ``[median - f_lo * (median - lower), median + f_hi * (upper -
    median)]`` (:func:`~stereorisk.evaluation.confidence.level_ratios`). Returns ``[{"level",
    "coverage": %, "pixels"}]`` in the order of ``ratios``."""
    covered = np.zeros(len(ratios))
    total = 0
    for s in samples:
        gt, scored = scored_pixels(s)
        m = np.asarray(s["median"], np.float64)[scored]
        down, up = m - np.asarray(s["lower"], np.float64)[scored], np.asarray(s["upper"], np.float64)[scored] - m
        g = gt[scored].astype(np.float64)
        for k, (_, f_lo, f_hi) in enumerate(ratios):
            covered[k] += np.count_nonzero((m - f_lo * down <= g) & (g <= m + f_hi * up))  # NaN ends cover nothing
        total += int(scored.sum())
    return [{"level": float(r[0]), "coverage": _pct(c, total), "pixels": total} for r, c in zip(ratios, covered)]


RELIABILITY_EDGES = (0.0, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0)  # px of stated risk: finer where errors are small


def risk_reliability(samples: Iterable[dict], edges: tuple[float, ...] = RELIABILITY_EDGES) -> list[dict]:
    """A risk map's reliability, pooled over pixels: the scored pixels binned by their stated risk
    (``[a, b)`` for consecutive ``edges``, the last bin open), and in each bin the mean stated risk
    against the mean absolute error. Each sample: ``pred``, ``risk``, ``gt`` ``[H,W]`` (px) and
    ``mask``. Returns ``[{"lo", "hi", "mean_risk", "mean_error" (px), "share" (%), "pixels"}]`` for
    the non-empty bins; non-finite risks are not binned."""
    bounds = list(zip(edges, (*edges[1:], np.inf)))
    acc = np.zeros((len(bounds), 3))  # risk sum, error sum, pixels
    for s in samples:
        gt, scored = scored_pixels(s)
        risk = np.asarray(s["risk"], np.float64)[scored]
        err = np.abs(np.asarray(s["pred"], np.float64)[scored] - gt[scored])
        ok = np.isfinite(risk) & np.isfinite(err)
        risk, err = risk[ok], err[ok]
        for k, (a, b) in enumerate(bounds):
            m = (risk >= a) & (risk < b)
            acc[k] += (risk[m].sum(), err[m].sum(), m.sum())
    total = acc[:, 2].sum()
    return [{"lo": a, "hi": b, "mean_risk": float(r / n), "mean_error": float(e / n), "share": _pct(n, total), "pixels": int(n)}
            for (a, b), (r, e, n) in zip(bounds, acc) if n]


PHANTOM_FACTOR, PHANTOM_PX = 1.25, 5.0


def phantoms(samples: Iterable[dict]) -> dict:
    """Phantom near points, pooled over pixels: among each sample's scored pixels (``pred``,
    ``gt``, ``mask`` as for :func:`by_disparity_band`), those predicted above ``1.25 * gt_max + 5``
    px, where ``gt_max`` is the largest scored ground-truth disparity of that sample (the scene's
    nearest surface). Returns ``{"share": %, "pixels": count, "scored": count}``; a non-finite
    prediction is not a phantom (it is counted as invalid by the benchmark's own metrics)."""
    hits = total = 0
    for s in samples:
        gt, scored = scored_pixels(s)
        if not scored.any():
            continue
        limit = PHANTOM_FACTOR * float(gt[scored].max()) + PHANTOM_PX
        pred = np.asarray(s["pred"], np.float64)[scored]
        hits += int((np.isfinite(pred) & (pred > limit)).sum())
        total += int(scored.sum())
    return {"share": _pct(hits, total), "pixels": hits, "scored": total}


def _noc_all(s: dict) -> dict:
    gt = np.asarray(s["gt"], np.float32)
    finite = np.isfinite(gt) & (gt > 0)
    return {"pred": s["pred"], "gt": np.where(finite, gt, 0), "mask_all": finite,
            "mask_noc": finite & np.asarray(s["noc"], bool)}


def _kitti_prepare(s: dict, density: list[int]) -> np.ndarray:
    """The devkit's first steps for one image: count its density (valid estimates among pixels with
    All ground truth, accumulated into ``density = [valid, total]``) and fill its holes."""
    pred = np.asarray(s["pred"], np.float32)
    valid_pred = is_valid_prediction(pred)
    has = np.asarray(s["gt_occ"]) > 0
    density[0] += int((valid_pred & has).sum())
    density[1] += int(has.sum())
    # A caller that scores the filled map elsewhere too (eval's band tables) fills it once and passes it.
    return np.asarray(s["filled"], np.float32) if "filled" in s else kitti_fill_holes(pred, valid_pred)


def _pct(num: int, den: int) -> float:
    return 100.0 * num / den if den else float("nan")
