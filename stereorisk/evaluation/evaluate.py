"""``stereorisk eval``: run a predictor (or read precomputed maps) over a benchmark and score it
with :mod:`stereorisk.evaluation.metrics` exactly as the benchmark does."""

from __future__ import annotations

import itertools
import math
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from stereorisk.errors import StereoRiskError
from stereorisk.evaluation import confidence, metrics
from stereorisk.runtime.protocol import StereoModel, as_stereo_model

EVAL_DATASETS = ("sceneflow", "kitti15", "kitti12", "middlebury", "eth3d", "synthetic", "photopairs", "folder")


def open_dataset(name: str, root: str | Path | None, *, split: str | None = None, max_disp: float = 192.0,
                 resolution: str = "Q", limit: int | None = None, seed: int = 2026,
                 size: tuple[int, int] = (256, 512), sceneflow_pass: str = "clean", photos: bool = True):
    """The evaluation split of a benchmark (training splits where GT exists only there).

    ``sceneflow_pass``: clean | final | both, SceneFlow's rendering pass (other datasets: must be clean).
    """
    from stereorisk.data import ETH3D, KITTI2012, KITTI2015, FolderStereo, Middlebury, SceneFlow, SyntheticStereo

    if name != "sceneflow" and sceneflow_pass != "clean":
        raise StereoRiskError(f"`sceneflow_pass` chooses SceneFlow's rendering pass; {name} has none")
    if name == "synthetic":
        h, w = size
        return SyntheticStereo(limit or 50, seed=seed, height=h, width=w, max_disp=max_disp, photos=photos)
    if name == "photopairs":  # stereo from single photographs (scikit-image's; ROOT: a folder of more)
        from stereorisk.data.photopairs import PhotoStereo

        h, w = size
        return PhotoStereo(limit or 50, seed=seed, height=h, width=w, max_disp=max_disp,
                           photo_dir=str(root) if root is not None else None)
    if root is None:
        raise StereoRiskError(f"eval {name} needs the dataset ROOT folder")
    if name == "sceneflow":
        return SceneFlow(root, split or "test", pass_=sceneflow_pass, max_disp=max_disp)
    if name == "kitti15":
        return KITTI2015(root, split or "training")
    if name == "kitti12":
        return KITTI2012(root, split or "training")
    if name == "middlebury":
        return Middlebury(root, split or "training", resolution=resolution)
    if name == "eth3d":
        return ETH3D(root, split or "training")
    if name == "folder":
        if split is not None:
            raise StereoRiskError("eval folder has no splits: point ROOT at the folder holding left/, right/ and disp/")
        return FolderStereo(root, max_disp=max_disp)
    raise StereoRiskError(f"unknown dataset {name!r}; choose one of {', '.join(EVAL_DATASETS)}")


def read_prediction(folder: Path, name: str) -> np.ndarray:
    """A precomputed map named after the left image: ``NAME.png`` (KITTI 16-bit), ``.pfm`` or ``.npy``,
    or what ``stereorisk infer`` writes for it (``NAME_disp.png`` / ``.pfm`` / ``.npy``)."""
    from stereorisk.io import read_kitti_disparity, read_npy_disparity, read_pfm

    for stem, ext in ((s, e) for s in (name, f"{name}_disp") for e in (".png", ".pfm", ".npy")):
        p = folder / f"{stem}{ext}"
        if p.is_file():
            if ext == ".png":
                disp, valid = read_kitti_disparity(p)
                return np.where(valid, disp, 0.0).astype(np.float32)
            if ext == ".pfm":
                return read_pfm(p)
            return read_npy_disparity(p)
    raise StereoRiskError(f"no prediction for {name} in {folder} (expected {name}.png, .pfm or .npy, "
                          f"or {name}_disp.png/.pfm/.npy as stereorisk infer writes them)")


def read_risk(folder: Path, name: str) -> np.ndarray | None:
    """The risk map ``stereorisk infer --format risk`` wrote for ``name`` (``NAME_risk.pfm``), if any."""
    from stereorisk.io import read_pfm

    p = folder / f"{name}_risk.pfm"
    return read_pfm(p) if p.is_file() else None


def _confidence_entry(s: dict, pred: np.ndarray, risk: np.ndarray, gt: np.ndarray, scored: np.ndarray) -> dict | None:
    """Sparsification of one pair over its ``scored`` pixels (those the band tables score, all with
    ground truth ``gt``; ``[H,W]``, px)."""
    if risk.shape != pred.shape:
        raise StereoRiskError(f"risk map for {s['name']} is {risk.shape[1]}x{risk.shape[0]}, disparity {pred.shape[1]}x{pred.shape[0]}")
    if not scored.any():
        return None
    return confidence.image_entry(np.abs(pred[scored] - gt[scored]), risk[scored])


def _metric_sample(name: str, s: dict, pred: np.ndarray) -> dict:
    if pred.shape != s["disp"].shape:
        raise StereoRiskError(f"prediction for {s['name']} is {pred.shape[1]}x{pred.shape[0]}, "
                              f"ground truth {s['disp'].shape[1]}x{s['disp'].shape[0]}")
    if name in ("kitti15", "kitti12"):
        out = {"pred": pred, "filled": metrics.kitti_fill_holes(pred),  # the devkit's view, also the band tables
               "gt_occ": np.where(s["valid"], s["disp"], 0), "gt_noc": np.where(s["noc"], s["disp"], 0)}
        if name == "kitti15":
            out["obj_map"] = s["obj_map"]
        return out
    if name == "sceneflow":
        return {"pred": pred, "gt": np.where(s["valid"], s["disp"], 0)}
    return {"pred": pred, "gt": np.where(s["valid"], s["disp"], np.inf), "noc": s["noc"]}


def _band_samples(name: str, s: dict, pred: np.ndarray, max_disp: float) -> dict[str, dict]:
    """The pixels of one pair that the band tables score, per region: ``all`` (what its benchmark
    scores) and ``noc`` (those non-occluded, where the dataset has the mask). ``pred`` is the
    prediction as the benchmark sees it (KITTI: the metric sample's ``filled`` map)."""
    gt = np.asarray(s["disp"], np.float32)
    mask = np.asarray(s["valid"], bool)
    if name == "sceneflow":
        mask = mask & metrics.sceneflow_mask(gt, max_disp)
    out = {"all": {"pred": pred, "gt": gt, "mask": mask}}
    if "noc" in s:
        out["noc"] = {"pred": pred, "gt": gt, "mask": mask & np.asarray(s["noc"], bool)}
    return out


_END = object()


def stream_to(consumers: dict[str, Callable[[Any], Any]], items) -> dict[str, Any]:
    """``{name: fn(iterator of item[name])}`` for every consumer, computed in one pass over
    ``items`` (dicts keyed like ``consumers``; a missing key skips that consumer for the item).

    Each consumer runs on its own thread fed through a queue of two items, so a pass keeps a few
    pairs in memory, not all of them: the metric functions take iterables and accumulate counts,
    and eval of SceneFlow's 4,370 test pairs would otherwise hold ~38 GB of maps. An exception in
    ``items`` or in a consumer is re-raised here after every thread has stopped."""
    import queue
    import threading

    queues = {k: queue.Queue(maxsize=2) for k in consumers}
    results: dict[str, Any] = {}
    errors: list[BaseException] = []

    def run(key: str, fn) -> None:
        q, ended = queues[key], [False]

        def feed():
            while True:
                x = q.get()
                if x is _END:
                    ended[0] = True
                    return
                yield x

        try:
            results[key] = fn(feed())
        except BaseException as exc:  # noqa: BLE001 - handed to the caller
            errors.append(exc)
        while not ended[0]:  # a consumer that stopped early must not block the producer
            ended[0] = q.get() is _END

    threads = [threading.Thread(target=run, args=(k, fn), daemon=True) for k, fn in consumers.items()]
    for t in threads:
        t.start()
    try:
        for item in items:
            for k, q in queues.items():
                if k in item:
                    q.put(item[k])
            if errors:
                break
    finally:
        for q in queues.values():
            q.put(_END)
        for t in threads:
            t.join()
    if errors:
        raise errors[0]
    return results


def evaluate(name: str, dataset, *, predictor: StereoModel | Callable | None = None, predictions: Path | None = None,
             limit: int | None = None, max_disp: float = 192.0, progress: Callable[[int, int], None] | None = None,
             residuals: list | None = None, risk_pairs: list | None = None,
             visit: Callable[[int, dict, np.ndarray], None] | None = None) -> dict[str, Any]:
    """Score ``dataset`` (from :func:`open_dataset`); returns the metric dict plus counts and timing.

    A predictor that fills its own holes (SGBM) and exposes ``last_matched`` also gets
    ``result["own_matches"]``: the density and accuracy of its matches before the fill.
    Where a risk map comes with each prediction (a predictor built with ``risk``, or ``NAME_risk.pfm``
    beside saved maps), ``result["confidence"]`` holds its sparsification curves, AUSE and AURG and
    the mean risk against the mean error (:mod:`stereorisk.evaluation.confidence`).
    Where the predictor has an interval (built with ``interval``), ``result["interval"]`` holds its
    level and the share of ground-truth pixels inside it, with its mean width, over all scored
    pixels, the non-occluded ones and by disparity band (:func:`~stereorisk.evaluation.metrics.interval_coverage`);
    ``result["interval"]["levels"]`` holds the reliability diagram's points: the coverage at each
    level of the model's calibration table (:func:`~stereorisk.evaluation.metrics.level_coverage`),
    and ``result["confidence"]["reliability"]`` the risk map's, by bins of stated risk
    (:func:`~stereorisk.evaluation.metrics.risk_reliability`).
    ``residuals``, a list, then receives each pair's tail scores (:func:`~stereorisk.evaluation.confidence.tail_residuals`).
    ``risk_pairs``, a list, receives each pair's ``(risk, |error|)`` over its scored pixels (1-D, px).
    Pairs are scored as they are predicted (:func:`stream_to`): memory does not grow with their number.
    ``visit(index, sample, prediction)`` sees each pair as it is scored (``eval --rerun``).
    """
    predictor = as_stereo_model(predictor) if predictor is not None else None
    n = min(len(dataset), limit) if limit else len(dataset)
    tally = {"seconds": 0.0, "scored": False, "matches": 0}
    conf: list[dict] = []  # per-pair sparsification curves: a few hundred numbers each
    # A model's memory check from the files' headers, before a pair is decoded (file datasets;
    # synthetic scenes are rendered at the size their config says).
    check = predictor.check_size if predictor is not None and hasattr(dataset, "declared_size") else None

    def pairs():
        for i in range(n):
            if check is not None:
                check(*dataset.declared_size(i))
            s = dataset[i]
            if "disp" not in s:
                raise StereoRiskError(f"{s.get('name', i)} has no ground truth: evaluate a training split")
            pred, risk, maps = _predicted(s, predictor, predictions, tally)
            if visit is not None:
                visit(i, s, pred)
            item = _scored_pair(name, s, pred, risk, maps, max_disp, predictor, tally, conf, residuals, risk_pairs)
            if progress:
                progress(i + 1, n)
            yield item

    stream = pairs()
    first = next(stream, None)
    if first is None:
        raise StereoRiskError(f"{name}: no pair to evaluate")
    out = stream_to(_consumers(name, first, predictor, max_disp), itertools.chain([first], stream))
    if not tally["scored"]:  # an empty table is not a score
        raise StereoRiskError(f"none of the {n} pair(s) has a ground-truth pixel to score (every disparity is missing, "
                              f"invalid or at/above the {max_disp:g} px cut-off); check the ground-truth files")
    score = out["metrics"]
    regions = [k[len("band_"):] for k in first if k.startswith("band_")]
    score.update(pairs=n, bands={r: out[f"band_{r}"] for r in regions}, phantoms=out["phantoms"])
    if tally["matches"]:
        score["own_matches"] = out["own_matches"]
    if conf:
        score["confidence"] = confidence.summarise(conf)
        if "risk_bins" in out:
            score["confidence"]["reliability"] = out["risk_bins"]
    if predictor is not None and predictor.interval is not None:
        score["interval"] = {"level": float(predictor.interval), "calibrated": bool(predictor.info.interval_calibrated),
                             **{r: out[f"interval_{r}"] for r in regions}, "levels": out["levels"]}
    score["seconds_per_pair"] = tally["seconds"] / n if predictor is not None and n else None
    return score


def _predicted(s: dict, predictor: StereoModel | None, predictions: Path | None, tally: dict) -> tuple:
    """``(disparity, risk or None, interval maps or None)`` of one sample: the model's (timed into
    ``tally``) or the saved maps'."""
    if predictor is None:
        return read_prediction(predictions, s["name"]), read_risk(predictions, s["name"]), None
    t = time.perf_counter()
    maps = None
    if predictor.interval is not None:
        maps = predictor.predict_maps(s["left"], s["right"])
        pred, risk = maps["disparity"], maps.get("risk")
    elif predictor.risk:
        pred, risk = predictor.predict(s["left"], s["right"])
    else:
        pred, risk = predictor(s["left"], s["right"]), None
    tally["seconds"] += time.perf_counter() - t
    return pred, risk, maps


def _scored_pair(name: str, s: dict, pred, risk, maps, max_disp: float, predictor, tally: dict, conf: list,
                 residuals: list | None, risk_pairs: list | None) -> dict:
    """One pair's samples for every consumer of :func:`_consumers` (metrics, bands, interval,
    own matches, the risk's bins), and its sparsification entry appended to ``conf``."""
    sample = _metric_sample(name, s, pred)
    band = _band_samples(name, s, sample.get("filled", pred), max_disp)
    tally["scored"] |= bool(band["all"]["mask"].any())
    item = {"metrics": sample, "phantoms": band["all"], **{f"band_{r}": b for r, b in band.items()}}
    gt, scored = metrics.scored_pixels(band["all"])  # the calibrations and the risk score these
    if maps is not None:  # the interval, over the pixels the band tables score
        item.update({f"interval_{r}": {**b, "lower": maps["lower"], "upper": maps["upper"]} for r, b in band.items()})
        item["levels"] = {**band["all"], "median": pred, "lower": maps["lower"], "upper": maps["upper"]}
        if residuals is not None:
            residuals.append(confidence.tail_residuals(pred[scored], maps["lower"][scored], maps["upper"][scored],
                                                       gt[scored]))
    matched = predictor.last_matched if predictor is not None else None
    if matched is not None:  # a sparse method's own matches (SGBM), scored like the All band table
        item["own_matches"] = {**band["all"], "matched": matched}
        tally["matches"] += 1
    if risk is not None:
        entry = _confidence_entry(s, pred, risk, gt, scored)
        item["risk_bins"] = {"pred": pred, "gt": gt, "mask": scored, "risk": risk}
        if risk_pairs is not None:
            risk_pairs.append((risk[scored], np.abs(pred[scored] - gt[scored])))
        if entry is not None:
            conf.append(entry)
    return item


def _consumers(name: str, first: dict, predictor: StereoModel | None, max_disp: float) -> dict[str, Callable]:
    """``{sample key: the function that scores the stream of those samples}`` for a benchmark."""
    benchmark = {
        "sceneflow": lambda xs: metrics.sceneflow(xs, max_disp=max_disp),
        "kitti15": metrics.kitti15, "kitti12": metrics.kitti12, "middlebury": metrics.middlebury,
        "eth3d": metrics.eth3d, "synthetic": metrics.synthetic, "photopairs": metrics.synthetic,
        "folder": metrics.synthetic,  # a user's data: EPE and bad-1/2/3, pooled over pixels, as for synthetic scenes
    }[name]
    consumers: dict[str, Callable] = {"metrics": benchmark, "phantoms": metrics.phantoms,
                                      "own_matches": metrics.own_matches}
    regions = [k[len("band_"):] for k in first if k.startswith("band_")]
    consumers.update({f"band_{r}": metrics.by_disparity_band for r in regions})
    if predictor is not None and predictor.interval is not None:
        consumers.update({f"interval_{r}": metrics.interval_coverage for r in regions})
        # the reliability diagram's levels: the model's table (export --calibrate-interval), else its one level
        table = predictor.info.interval_levels or ((predictor.interval, *predictor.interval_scale),)
        ratios = confidence.level_ratios(table, predictor.interval_scale)
        consumers["levels"] = lambda items: metrics.level_coverage(items, ratios)
    if "risk_bins" in first:
        consumers["risk_bins"] = metrics.risk_reliability
    return consumers


def middlebury_official(root: str | Path, resolution: str = "Q", *, predictor: StereoModel | Callable | None = None,
                        predictions: Path | None = None, limit: int | None = None,
                        progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """MiddEval3's training scenes scored as the v3 server scores them: the maps at ``resolution``
    (from ``predictor`` on ``ROOT/training<R>/<scene>/im0.png, im1.png``, or ``predictions/<scene>.pfm``
    ...), each upsampled to full resolution and scored against ``ROOT/trainingF/<scene>/disp0GT.pfm``
    and ``mask0nocc.png`` by the SDK's rules (:func:`~stereorisk.evaluation.metrics.middlebury_sdk`,
    ``ndisp`` from the scene's ``calib.txt`` at ``resolution``), then the table's weighted average
    (:data:`~stereorisk.evaluation.middlebury_eth3d.MIDDLEBURY_WEIGHTS`). Returns ``metrics`` (``noc`` /
    ``all``), ``per_scene``, ``weights``, ``pairs``, ``resolution`` and ``seconds_per_pair``."""
    from stereorisk.data.middlebury import read_calib
    from stereorisk.evaluation.middlebury_eth3d import MIDDLEBURY_WEIGHTS, middlebury_scenes
    from stereorisk.io import ImageReadError, _imread, declared_pair_size, read_image, read_pfm
    import cv2

    root = Path(root)
    scenes = middlebury_scenes(root, resolution, splits=("training",))[: limit or None]
    if not scenes:
        raise StereoRiskError(f"{root / ('training' + resolution)}: no scenes")
    missing = [f"trainingF/{s.name}/{f}" for s in scenes for f in ("disp0GT.pfm", "mask0nocc.png")
               if not (root / "trainingF" / s.name / f).is_file()]
    if missing:
        raise StereoRiskError(f"`official` scores at full resolution, as the server does: {root} has no {missing[0]} "
                              f"({len(missing)} files missing); add MiddEval3-GT0-F.zip's trainingF/ to the tree")
    predictor = as_stereo_model(predictor) if predictor is not None else None
    check = predictor.check_size if predictor is not None else None
    per_scene, seconds = {}, 0.0
    for i, s in enumerate(scenes):
        calib = s.left.parent / "calib.txt"
        try:
            ndisp = float(read_calib(calib)["ndisp"]) if calib.is_file() else float("nan")
        except (KeyError, ValueError):
            ndisp = float("nan")
        if not (math.isfinite(ndisp) and 0 < ndisp <= 4096):
            raise StereoRiskError(f"{calib}: no ndisp=N (the disparity levels the SDK clips to); restore the scene's calib.txt")
        if predictor is not None:
            if check is not None:
                check(*declared_pair_size(s.left, s.right))
            left, right = read_image(s.left), read_image(s.right)
            t = time.perf_counter()
            pred = predictor(left, right)
            seconds += time.perf_counter() - t
        else:
            pred = read_prediction(predictions, s.name)
        gt = read_pfm(root / "trainingF" / s.name / "disp0GT.pfm")
        try:
            nocc = _imread(root / "trainingF" / s.name / "mask0nocc.png", cv2.IMREAD_GRAYSCALE)
        except ImageReadError as exc:
            raise StereoRiskError(str(exc)) from None
        if nocc.shape != gt.shape:
            raise StereoRiskError(f"trainingF/{s.name}: mask0nocc.png is {nocc.shape[1]}x{nocc.shape[0]}, disp0GT.pfm "
                                  f"{gt.shape[1]}x{gt.shape[0]}")
        try:
            per_scene[s.name] = metrics.middlebury_sdk(pred, gt, nocc, ndisp)
        except ValueError as exc:
            raise StereoRiskError(f"{s.name}: {exc}") from None
        if progress:
            progress(i + 1, len(scenes))
    weights = {s: MIDDLEBURY_WEIGHTS.get(s, 0.0) for s in per_scene}
    if not any(weights.values()):  # a tree of other scenes (not the benchmark's): equal weights, said
        weights = {s: 1.0 for s in per_scene}
    return {"metrics": metrics.weighted_mean(per_scene, weights), "per_scene": per_scene, "weights": weights,
            "pairs": len(per_scene), "resolution": resolution,
            "seconds_per_pair": seconds / len(per_scene) if predictor is not None else None}


# Moved to stereorisk.evaluation.calibrate (issue 52); the old path works one more release.
_MOVED = {"calibrate", "calibrate_risk", "calibrate_interval"}


def __getattr__(name: str):
    if name in _MOVED:
        import importlib
        import warnings

        # Looked up by name when the old attribute is read, after both modules have loaded: no import
        # edge (calibrate imports this module), and it goes with the deprecated path next release.
        _calibrate = importlib.import_module("stereorisk.evaluation.calibrate")
        warnings.warn(f"stereorisk.evaluation.evaluate.{name} moved to stereorisk.evaluation.calibrate.{name}",
                      DeprecationWarning, stacklevel=2)
        return getattr(_calibrate, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
