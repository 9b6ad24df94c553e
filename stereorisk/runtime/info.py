"""What a predictor says about its model (:class:`ModelInfo`): a typed, frozen value that every
reader uses by attribute (``predictor.info.max_disp``), and that also reads as a mapping
(``info["provider"]``, ``dict(info)``) for JSON reports and for code written before it was typed.

No import beyond the standard library: the torch-free runtime, SGBM and a user's own function
model all describe themselves with it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

from stereorisk.errors import StereoRiskError


@dataclass(frozen=True)
class ModelInfo(Mapping):
    """One model as it runs here. Every field may be None where the kind of model has none (SGBM
    has no head; a user's function no range).

    - ``model``: its path (or ``sgbm``, a function's name); ``format``: checkpoint, onnx, ts, pt2,
      opencv or function; ``provider``: what runs it (``onnxruntime CPUExecutionProvider``, ``torch
      cpu``, ``OpenVINO CPU fp32``, ...); ``auto_reason``: why ``device`` auto chose it;
    - the network: ``arch``, ``preset``, ``recipe``, ``step`` (training), the head (``head``,
      ``iters``, ``solver``, ``kernel``, ``sigma`` px, ``tol`` px, ``beta`` px), ``max_disp`` (px,
      its range), ``config`` (the architecture as a dict), ``size`` (``(height, width)`` px of a
      static export, None when dynamic);
    - the calibration: ``risk_scale`` (one factor, older models), ``risk_table`` (raw to expected
      error knots), ``interval`` (the export's served level), ``interval_scales``
      (``{level: (lower, upper)}`` tail widths), ``interval_levels`` (rows ``(level, lower,
      upper)``), ``interval_calibrated`` (whether the asked interval is calibrated), ``quantile``;
    - SGBM: ``fitted_range`` (its range found per pair), ``sgbm_mode``, ``sgbm_block``.
    """

    model: str = "?"
    format: str = "?"
    provider: str = "?"
    auto_reason: str | None = None
    arch: str | None = None
    preset: str | None = None
    recipe: str | None = None
    step: int | None = None
    head: str | None = None
    iters: int | str | None = None
    solver: str | None = None
    kernel: str | None = None
    sigma: float | None = None
    tol: float | None = None
    beta: float | None = None
    max_disp: float | None = None
    config: dict | None = None
    size: tuple[int, int] | None = None
    risk_scale: float = 1.0
    risk_table: tuple | None = None
    interval: float | None = None
    interval_scales: dict = field(default_factory=dict)
    interval_levels: tuple | None = None
    interval_calibrated: bool = False
    quantile: float | None = None
    fitted_range: bool = False
    sgbm_mode: int | None = None
    sgbm_block: int | None = None

    @classmethod
    def of(cls, values: Mapping[str, Any] | None = None, **more: Any) -> "ModelInfo":
        """A ModelInfo from a mapping of its field names (a ``ModelInfo``, or the dict an older
        caller passes) plus keyword fields; an unknown name is a StereoRiskError."""
        merged = {**dict(values or {}), **more}
        unknown = sorted(set(merged) - set(_FIELDS))
        if unknown:
            raise StereoRiskError(f"model info has no field {', '.join(unknown)} (fields: {', '.join(_FIELDS)})")
        if merged.get("interval_scales") is None:
            merged["interval_scales"] = {}
        return cls(**merged)

    def with_(self, **changes: Any) -> "ModelInfo":
        """A copy with ``changes``."""
        return dataclasses.replace(self, **changes)

    # a read-only mapping of the fields, for reports and older readers
    def __getitem__(self, key: str) -> Any:
        if key not in _FIELDS:
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self) -> Iterator[str]:
        return iter(_FIELDS)

    def __len__(self) -> int:
        return len(_FIELDS)


_FIELDS = tuple(f.name for f in dataclasses.fields(ModelInfo))

__all__ = ["ModelInfo"]
