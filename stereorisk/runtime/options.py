"""How to open and run a model (:class:`PredictorOptions`): one typed value that the command line
builds once and :meth:`~stereorisk.runtime.predict.Predictor.from_path` takes, instead of a dict
of keyword arguments assembled in each command."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

from stereorisk.errors import StereoRiskError
from stereorisk.runtime.devices import PRECISIONS

HEAD_FIELDS = ("head", "solver", "kernel", "sigma", "tol", "beta")


@dataclass(frozen=True)
class PredictorOptions:
    """Every setting of :meth:`Predictor.from_path <stereorisk.runtime.predict.Predictor.from_path>`
    but the model's path (see there for each one's meaning). ``None`` leaves a setting to the model
    (a checkpoint's own head, the runtime's thread count)."""

    device: str = "cpu"
    threads: int | None = None
    precision: str = "fp32"
    trust_model: bool = False
    iters: int | str | None = None
    head: str | None = None
    solver: str | None = None
    kernel: str | None = None
    sigma: float | None = None
    tol: float | None = None
    beta: float | None = None
    risk: bool | str = False
    interval: float | str | None = None
    quantile: float | None = None
    max_disp: float | None = None  # --model sgbm only: its search range (px)

    def __post_init__(self) -> None:
        if self.interval is not None and self.interval != "auto" and not 0.0 < float(self.interval) < 1.0:
            raise StereoRiskError(f"`interval` must be a level in (0, 1), e.g. 0.9, got {self.interval!r}")
        if self.quantile is not None and not 0.0 < float(self.quantile) < 1.0:
            raise StereoRiskError(f"`quantile` must be a level in (0, 1), e.g. 0.9, got {self.quantile!r}")
        if self.precision not in PRECISIONS:
            raise StereoRiskError(f"`precision` must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")

    def with_(self, **changes: Any) -> "PredictorOptions":
        """A copy with ``changes`` (checked again)."""
        return replace(self, **changes)

    def head_options(self) -> dict[str, Any]:
        """The test-time head settings that were given (``head`` ... ``beta``, not None)."""
        return {k: getattr(self, k) for k in HEAD_FIELDS if getattr(self, k) is not None}

    def as_dict(self) -> dict[str, Any]:
        """Every field by name (what a Ray job carries to its actors)."""
        return asdict(self)
