"""What ``stereorisk infer`` does to one stereo pair, in one place: rectify (a rig), swap and scale
(what ``doctor`` suggested), predict the maps it asked for, keep only confident pixels
(``--max-risk``), then write each format. A local run (:func:`~stereorisk.infer.loop.run_pairs`)
and a Ray actor (:mod:`stereorisk.infer.ray`) run the same :class:`PairProcessor`, so their
files are the same bytes for the same model and runtime.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from stereorisk.camera.calibration import StereoCalibration
from stereorisk.camera.rig import Rectifier
from stereorisk.infer.outputs import Geometry, sparsify, write_outputs
from stereorisk.runtime.protocol import StereoModel, as_stereo_model


def scaled_size(height: int, width: int, scale: float) -> tuple[int, int]:
    """``(height, width)`` px the model runs at for an input of that size under ``--scale``."""
    return (height, width) if scale == 1.0 else (max(16, round(height * scale)), max(16, round(width * scale)))


def adapted(predict: Callable[[np.ndarray, np.ndarray], tuple], *, swap: bool = False, scale: float = 1.0):
    """``predict`` for pairs that need it (``stereorisk doctor`` says which): ``swap`` exchanges the
    views (the files given as left are the right camera's); ``scale`` < 1 runs the model on the pair
    downscaled by ``scale`` (area filter) and returns maps at the input size in input-resolution
    pixels (disparity and risk divided by ``scale``), for disparities beyond the model's range."""
    import cv2

    def run(left: np.ndarray, right: np.ndarray):
        if swap:
            left, right = right, left
        if scale == 1.0:
            return predict(left, right)
        h, w = left.shape[:2]
        sh, sw = scaled_size(h, w, scale)
        small = [cv2.resize(im, (sw, sh), interpolation=cv2.INTER_AREA) for im in (left, right)]
        out = predict(*small)
        return tuple(None if m is None else cv2.resize(m, (w, h), interpolation=cv2.INTER_LINEAR) / np.float32(scale)
                     for m in out)

    return run



@dataclass(frozen=True)
class InferSettings:
    """The per-pair options of ``infer`` (picklable: a Ray actor gets a copy).

    ``formats``: output formats (:data:`~stereorisk.infer.outputs.FORMATS`); ``swap``, ``scale``: see
    :func:`adapted`; ``max_risk``: px of risk above which a pixel is
    invalid; ``color_max``: px drawn white in colour maps (None: each frame's robust maximum);
    ``max_depth`` (m) and ``max_depth_uncertainty`` (a share of the depth): the point-cloud filters.
    """

    formats: tuple[str, ...]
    swap: bool = False
    scale: float = 1.0
    max_risk: float | None = None
    color_max: float | None = None
    max_depth: float = 100.0
    max_depth_uncertainty: float | None = None

    @property
    def wants_interval(self) -> bool:
        return "interval" in self.formats


@dataclass
class Written:
    """What writing one pair's maps gave: the disparity written ``[H,W]`` px (NaN where ``max_risk``
    dropped a pixel), the density (% of pixels kept by ``max_risk``) and the pair's lowest risk
    (px), both None without ``max_risk``."""

    disparity: np.ndarray
    density: float | None = None
    floor: float | None = None


class PairProcessor:
    """One pair through ``infer``'s steps: :meth:`compute` (images to maps) then :meth:`write`.

    ``predictor``: a :class:`~stereorisk.runtime.predict.Predictor` (or ``--model sgbm``'s);
    ``calibration``: a :class:`~stereorisk.camera.calibration.StereoCalibration` for depth and
    point clouds; ``rectifier``: a :class:`~stereorisk.camera.rig.Rectifier` applied to raw views first.
    """

    def __init__(self, predictor: StereoModel | Any, settings: InferSettings, calibration: StereoCalibration | None = None,
                 rectifier: Rectifier | None = None) -> None:
        self.predictor, self.settings = as_stereo_model(predictor), settings
        self.calibration, self.rectifier = calibration, rectifier
        self._run = adapted(self._maps, swap=settings.swap, scale=settings.scale)

    def size_check(self) -> Callable[[int, int], None] | None:
        """``check(height, width)`` of an input pair (px) against the model's limits at ``--scale``:
        refuses a pair before it is decoded."""
        fits, scale = self.predictor.check_size, self.settings.scale
        return lambda h, w: fits(*scaled_size(h, w, scale))

    def _maps(self, left: np.ndarray, right: np.ndarray) -> tuple:
        """(disparity, risk, lower, upper) ``[H,W]`` px; None where not asked for."""
        if not self.settings.wants_interval:
            return (*self.predictor.predict(left, right), None, None)
        m = self.predictor.predict_maps(left, right)
        return m["disparity"], m.get("risk"), m["lower"], m["upper"]

    def compute(self, left: np.ndarray, right: np.ndarray) -> tuple:
        """``(disparity, risk, lower, upper, left_rgb)`` for one pair of RGB uint8 ``[H,W,3]`` views:
        maps ``[H,W]`` in px at the input's (or the rectified view's) resolution, and the left view
        as the model saw it (the point cloud's colours)."""
        if self.rectifier is not None:
            left, right = self.rectifier(left, right)
        return (*self._run(left, right), right if self.settings.swap else left)

    def write(self, label: str, maps: tuple, paths: dict[str, Path], exclusive: bool = True) -> Written:
        """Write :meth:`compute`'s ``maps`` to ``paths`` (``{format: path}``, see
        :func:`~stereorisk.infer.outputs.output_paths`; a subset writes only those files), each
        atomically; ``exclusive``: fail where a file exists. ``label`` names the pair in errors."""
        s = self.settings
        disp, risk, lower, upper, left_rgb = maps
        written = Written(disp)
        if s.max_risk is not None:
            if lower is not None:  # the interval of a dropped pixel is dropped with it
                lower, upper = (sparsify(m, risk, s.max_risk)[0] for m in (lower, upper))
            disp, written.density = sparsify(disp, risk, s.max_risk)
            written.disparity = disp
            written.floor = float(np.min(risk)) if risk.size else float("nan")
        geometry = None
        if self.calibration is not None:
            self.calibration.check_size(disp.shape[1], disp.shape[0], label)
            geometry = Geometry(self.calibration, s.max_depth, left_rgb, s.max_depth_uncertainty)
        write_outputs(disp, paths, s.color_max, risk=risk if "risk" in s.formats else None, exclusive=exclusive,
                      geometry=geometry, interval=(lower, upper) if s.wants_interval else None)
        return written
