"""What every predictor offers (:class:`StereoModel`): the networks (exports and checkpoints,
:class:`~stereorisk.runtime.predict.Predictor`) and the classical baseline
(:class:`~stereorisk.runtime.sgbm.SGBM`), so that eval, infer and submit run either without asking
which one they hold."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from stereorisk.runtime.info import ModelInfo


@runtime_checkable
class StereoModel(Protocol):
    """A stereo predictor on rectified uint8 RGB pairs ``[H,W,3]``.

    - ``info``: what the model is (:class:`~stereorisk.runtime.info.ModelInfo`: ``model``,
      ``format``, ``provider``, ``max_disp`` px, ...);
    - ``risk``: whether :meth:`predict` returns a risk map; ``interval``: the central level of the
      lower/upper maps it returns, or None;
    - ``last_matched``: a sparse method's raw matches of the last pair (bool ``[H,W]``), None for a
      dense network.
    """

    info: ModelInfo
    risk: bool
    interval: float | None
    last_matched: np.ndarray | None

    def check_size(self, height: int, width: int) -> None:
        """A StereoRiskError (one line) unless a ``height`` x ``width`` px pair can run here; called
        from the files' headers, before a pair is decoded."""

    def predict(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """``(disparity, risk)``: float32 ``[H,W]`` px at the input resolution; risk None without one."""

    def __call__(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """The disparity alone, float32 ``[H,W]`` px."""

    def describe(self) -> str:
        """One line on what the model did that the user should know (SGBM: the ranges it searched),
        or an empty string."""


class FunctionModel:
    """A plain ``fn(left, right) -> disparity`` function as a :class:`StereoModel` (no risk, no
    interval, no size limit of its own): what a user's own matcher, or a test's, is run as."""

    risk = False
    interval = None
    last_matched = None

    def __init__(self, fn: Any, name: str | None = None) -> None:
        self.fn = fn
        self.info = ModelInfo(model=name or getattr(fn, "__name__", "function"), format="function", provider="python")

    def check_size(self, height: int, width: int) -> None:
        """No limit of its own."""

    def predict(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, None]:
        return np.asarray(self.fn(left, right), np.float32), None

    def __call__(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        return self.predict(left, right)[0]

    def describe(self) -> str:
        return ""


def as_stereo_model(predictor: Any) -> StereoModel:
    """``predictor`` itself when it is a :class:`StereoModel`, a plain callable wrapped in a
    :class:`FunctionModel`; anything else is a StereoRiskError."""
    if isinstance(predictor, StereoModel):
        return predictor
    if callable(predictor):
        return FunctionModel(predictor)
    from stereorisk.errors import StereoRiskError

    raise StereoRiskError(f"a predictor must be a StereoModel or a function of (left, right), got {type(predictor).__name__}")
