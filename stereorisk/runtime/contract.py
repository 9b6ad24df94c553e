"""The contract an exported file carries: format name and version, input layout and dtype, output
names, padding multiple, static size, head settings, the network, the risk calibration.

Written by ``stereorisk.export`` through :func:`contract_metadata`, read and checked before any run
by :func:`check_contract`: every field is typed, bounded and required, so a crafted file cannot hang,
over-allocate or mislead a run. Imports only the basics (no torch, no runtime).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stereorisk.errors import StereoRiskError
from stereorisk.config import HEADS, NETWORK_ARCHS, PAD_MULTIPLE


FORMAT = "stereorisk-model"
FORMAT_VERSION = 1
INPUT_LAYOUT = "NCHW RGB 0-255"
INPUTS = ("left", "right")

EXPORTED_SUFFIXES = (".onnx", ".ts", ".pt2")


class ContractError(StereoRiskError):
    """An exported file whose metadata contract this version does not understand."""


@dataclass(frozen=True)
class Calibration:
    """How the runtime turns a model's raw outputs into calibrated ones (all optional: a model
    exported without ``--calibrate-risk`` / ``--interval`` carries the defaults).

    ``risk_scale``: the factor applied to the ``risk`` output (1 = raw); ``risk_table``: ``(raw
    knots, expected |error| knots)`` px, applied in place of ``risk_scale``; ``interval``: the
    central level of the ``lower``/``upper`` outputs (their quantiles are ``(1 -+ interval) / 2``);
    ``interval_scale``: the widths of its lower and upper tails around the median (None: the raw
    density's); ``interval_levels``: ``(level, lower width, upper width)`` rows, the calibrated
    interval at each of several levels as widths of the same raw half-widths."""

    risk_scale: float = 1.0
    risk_table: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    interval: float | None = None
    interval_scale: tuple[float, float] | None = None
    interval_levels: tuple[tuple[float, float, float], ...] | None = None

    @classmethod
    def from_checkpoint(cls, ckpt: dict[str, Any], path: str | Path, level: float | None = None) -> "Calibration":
        """A ``.pt`` checkpoint's calibration (what ``export --weights --calibrate-risk`` /
        ``--calibrate-interval`` stored in it), for its interval at ``level`` (None: no interval),
        each table checked; anything malformed is a one-line StereoRiskError."""
        scales = checked_interval_scales(ckpt.get("interval_scales"), path)
        return cls(risk_scale=checked_risk_scale(ckpt.get("risk_scale", 1.0), path),
                   risk_table=checked_risk_table(ckpt.get("risk_table"), path), interval=level,
                   interval_scale=scales.get(round(level, 6)) if level is not None else None,
                   interval_levels=checkpoint_interval_levels(ckpt, level, path))

    def apply(self, maps: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """``maps`` (float32 ``[H,W]`` px: ``disparity``, and ``risk``, ``lower``, ``upper`` where
        present) calibrated, in place, and returned: the risk through ``risk_table`` (the monotone
        fit raw risk -> expected |error|), else times ``risk_scale``; each tail of the interval
        around the median ``disparity`` scaled by ``interval_scale``."""
        if "risk" in maps and self.risk_table:
            maps["risk"] = np.interp(maps["risk"], self.risk_table[0], self.risk_table[1]).astype(np.float32)
        elif "risk" in maps and self.risk_scale != 1.0:
            maps["risk"] = maps["risk"] * np.float32(self.risk_scale)  # an older calibration: one factor
        if "lower" in maps and self.interval_scale is not None and tuple(self.interval_scale) != (1.0, 1.0):
            median = maps["disparity"]
            lo, hi = (np.float32(s) for s in self.interval_scale)
            maps["lower"] = median - lo * (median - maps["lower"])
            maps["upper"] = median + hi * (maps["upper"] - median)
        return maps


@dataclass(frozen=True)
class ModelContract:
    """What an exported file declares about itself, typed: the network (``arch``, ``config``,
    ``preset``, the training ``recipe`` and ``step``), its head (``head``, ``solver``, ``kernel``,
    ``sigma`` px, ``iters`` unrolled steps), ``max_disp`` px, the graph's ``input_dtype``,
    ``outputs`` and ``precision``, ``dynamic`` or a static padded ``size`` ``(height, width)`` px,
    and its :class:`Calibration`.

    :meth:`to_metadata` writes it as the string key/values a file carries (ONNX
    ``metadata_props``, TorchScript and pt2 extra files); :meth:`from_metadata` reads and checks
    them (every field typed, bounded and required, so a crafted file cannot hang, over-allocate or
    mislead a run)."""

    config: dict[str, Any]
    head: str
    solver: str
    kernel: str | None
    sigma: float
    max_disp: float
    iters: int
    precision: str | None
    outputs: tuple[str, ...]
    input_dtype: str
    dynamic: bool
    size: tuple[int, int] | None = None
    package_version: str = ""
    preset: str | None = None
    recipe: str | None = None
    step: int | None = None
    arch: str = "stereorisk"
    calibration: Calibration = field(default_factory=Calibration)

    def __post_init__(self) -> None:
        outputs, interval = self.outputs, self.calibration.interval
        if ("lower" in outputs) != (interval is not None) or ("lower" in outputs) != ("upper" in outputs):
            raise StereoRiskError("the lower/upper outputs and their interval level go together")
        if self.input_dtype not in ("float32", "uint8"):
            raise StereoRiskError(f"input_dtype must be float32 or uint8, got {self.input_dtype!r}")

    def to_metadata(self) -> dict[str, str]:
        """The string key/values an exported file carries (``size`` only for a static export)."""
        cal = self.calibration
        return {
            "format": FORMAT,
            "format_version": str(FORMAT_VERSION),
            "package_version": self.package_version,
            "arch": self.arch,
            "preset": self.preset or "",
            "config": json.dumps(self.config, sort_keys=True),
            "max_disp": str(self.max_disp),
            "pad_multiple": str(PAD_MULTIPLE),
            "iters": str(self.iters),
            "sigma": str(self.sigma),
            "head": self.head,
            "solver": self.solver,
            "kernel": self.kernel or "",
            "input_layout": INPUT_LAYOUT,
            "input_dtype": self.input_dtype,
            "precision": self.precision or "",  # fp16: convolutions in fp16, sampling/softmax/risk head in fp32
            "inputs": ",".join(INPUTS),
            "outputs": ",".join(self.outputs),
            "dynamic": str(self.dynamic).lower(),
            # A static export runs at exactly this padded size (empty when dynamic).
            "height": "" if self.dynamic or self.size is None else str(self.size[0]),
            "width": "" if self.dynamic or self.size is None else str(self.size[1]),
            "recipe": self.recipe or "",
            "step": "" if self.step is None else str(self.step),
            "risk_scale": repr(float(cal.risk_scale)),
            "interval": "" if cal.interval is None else repr(float(cal.interval)),
            "interval_scale": "" if cal.interval_scale is None else ",".join(repr(float(s)) for s in cal.interval_scale),
            "risk_table": "" if cal.risk_table is None else ";".join(",".join(repr(float(v)) for v in row)
                                                                     for row in cal.risk_table),
            "interval_levels": "" if not cal.interval_levels else ";".join(",".join(repr(float(v)) for v in row)
                                                                           for row in cal.interval_levels),
        }

    @classmethod
    def from_metadata(cls, meta: dict[str, str], path: str | Path) -> "ModelContract":
        """Read and check a file's metadata (:class:`ContractError` naming the field when this
        version cannot feed the file correctly)."""
        c = check_contract(meta, path)
        calibration = Calibration(c["risk_scale"], c["risk_table"], c["interval"], c["interval_scale"],
                                  c["interval_levels"])
        return cls(config=c["config"], head=c["head"], solver=c["solver"], kernel=c["kernel"], sigma=c["sigma"],
                   max_disp=c["max_disp"], iters=c["iters"], precision=c["precision"], outputs=c["outputs"],
                   input_dtype=c["input_dtype"], dynamic=c["dynamic"], size=c["size"],
                   package_version=str(meta.get("package_version") or ""), preset=c["preset"], recipe=c["recipe"],
                   step=c["step"], arch=c["arch"], calibration=calibration)


def contract_metadata(*, config: dict[str, Any], head: str, solver: str, kernel: str, sigma: float, max_disp: float,
                      iters: int, precision: str, outputs: tuple[str, ...], input_dtype: str, dynamic: bool,
                      size: tuple[int, int] | None, package_version: str, preset: str = "", recipe: str = "",
                      step: int | None = None, risk_scale: float = 1.0, arch: str = "stereorisk",
                      interval: float | None = None,
                      interval_scale: tuple[float, float] | None = None,
                      risk_table: tuple[list[float], list[float]] | None = None,
                      interval_levels: tuple[tuple[float, float, float], ...] | None = None) -> dict[str, str]:
    """:meth:`ModelContract.to_metadata` of the contract these keywords describe (see
    :class:`ModelContract` and :class:`Calibration` for each)."""
    calibration = Calibration(risk_scale, risk_table, interval, interval_scale, interval_levels)
    return ModelContract(config=config, head=head, solver=solver, kernel=kernel, sigma=sigma, max_disp=max_disp,
                         iters=iters, precision=precision, outputs=tuple(outputs), input_dtype=input_dtype,
                         dynamic=dynamic, size=size, package_version=package_version, preset=preset, recipe=recipe,
                         step=step, arch=arch, calibration=calibration).to_metadata()


MAX_RISK_SCALE = 1000.0  # a calibration factor beyond this is a broken fit, not a calibration


def risk_scale_ok(value: float) -> bool:
    """A usable ``risk_scale`` (export metadata or checkpoint): finite, in ``(0, MAX_RISK_SCALE]``."""
    return math.isfinite(value) and 0 < value <= MAX_RISK_SCALE


ARCH_NAMES = ("stereorisk", *NETWORK_ARCHS)  # the networks an export may hold
MAX_ITERS = 64  # unrolled bisection steps: 11 resolve 192 px to 0.05 px; more only cost time
MAX_DISP_LIMIT = 1024.0  # px: no stereo benchmark or camera needs more
MAX_EXPORT_SIDE = 16384  # px, a static export's height/width
OUTPUT_NAMES = ("disparity", "risk", "lower", "upper")


MAX_TABLE_KNOTS = 256


def _table(raw: str) -> tuple:
    """``"x1,x2;y1,y2"`` -> ``((x1, x2), (y1, y2))``; ``""`` -> ``()``."""
    if raw == "":
        return ()
    if len(raw) > 20 * 2 * MAX_TABLE_KNOTS:
        raise StereoRiskError("too long")
    return tuple(tuple(float(v) for v in row.split(",")) for row in raw.split(";"))


def risk_table_ok(table: Any) -> bool:
    """A usable risk table: two rows of equal length (2 to :data:`MAX_TABLE_KNOTS`), finite, the raw
    risks strictly increasing and >= 0, the errors non-decreasing in ``[0, MAX_DISP_LIMIT]``."""
    try:
        raw, error = (tuple(float(v) for v in row) for row in table)
    except (TypeError, ValueError):
        return False
    values = raw + error
    return (2 <= len(raw) == len(error) <= MAX_TABLE_KNOTS and all(math.isfinite(v) for v in values)
            and raw[0] >= 0 and all(b > a for a, b in zip(raw, raw[1:]))
            and 0 <= error[0] and error[-1] <= MAX_DISP_LIMIT and all(b >= a for a, b in zip(error, error[1:])))


MAX_LEVELS = 32


def interval_levels_ok(rows: Any) -> bool:
    """A usable level table: 1 to :data:`MAX_LEVELS` rows ``(level, lower width, upper width)``, the
    levels strictly increasing in ``(0, 1)``, the widths in ``(0, MAX_RISK_SCALE]`` and non-decreasing
    with the level (a wider stated share never gets a narrower interval)."""
    try:
        rows = [tuple(float(v) for v in row) for row in rows]
    except (TypeError, ValueError):
        return False
    return (1 <= len(rows) <= MAX_LEVELS and all(len(r) == 3 and 0 < r[0] < 1 and risk_scale_ok(r[1]) and risk_scale_ok(r[2])
                                                 for r in rows)
            and all(b[0] > a[0] and b[1] >= a[1] and b[2] >= a[2] for a, b in zip(rows, rows[1:])))


def _parse(meta: dict[str, str], key: str, kind, ok, what: str, path, default=None):
    raw = meta.get(key)
    if raw is None and default is not None:
        return default
    try:
        value = kind(raw)
    except (TypeError, ValueError):
        value = None
    if value is None or not ok(value):
        raise ContractError(f"{path}: metadata field {key!r} is {raw!r}, expected {what}; re-export the model "
                            "with 'stereorisk export'")
    return value


def check_contract(meta: dict[str, str], path: str | Path) -> dict[str, Any]:
    """Refuse a file whose metadata this version cannot feed correctly (:class:`ContractError`);
    returns the contract's values parsed and range-checked, by name (the flat view that
    :meth:`ModelContract.from_metadata` builds on) (every field an export writes is typed,
    bounded and required, so a crafted file cannot hang, over-allocate or mislead a run)."""
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ContractError(f"{path}: not a stereorisk export (no '{FORMAT}' metadata); export it with 'stereorisk export'")
    meta = {str(k): v if isinstance(v, str) else None for k, v in meta.items()}
    raw_version = meta.get("format_version")
    if raw_version is None or not raw_version.isdigit() or int(raw_version) > FORMAT_VERSION \
            or meta.get("input_layout") != INPUT_LAYOUT:
        raise ContractError(f"{path}: model contract version {raw_version} is not one this "
                            "stereorisk understands; upgrade stereorisk or re-export the model")
    def finite(lo: float, hi: float):
        return lambda v: math.isfinite(v) and lo < v <= hi

    side = lambda v: v == "" or (v.isdigit() and 0 < int(v) <= MAX_EXPORT_SIDE and int(v) % PAD_MULTIPLE == 0)  # noqa: E731
    c: dict[str, Any] = {
        "input_dtype": _parse(meta, "input_dtype", str, lambda v: v in ("float32", "uint8"), "float32 or uint8", path),
        "inputs": _parse(meta, "inputs", str, lambda v: v == ",".join(INPUTS), "left,right", path),
        "outputs": _parse(meta, "outputs", lambda v: tuple(v.split(",")),
                          lambda v: v[0] == "disparity" and len(set(v)) == len(v) and set(v) <= set(OUTPUT_NAMES)
                          and ("lower" in v) == ("upper" in v), "disparity[,risk][,lower,upper]", path),
        # older exports carry none: no interval outputs
        "interval": _parse(meta, "interval", lambda v: -1.0 if v == "" else float(v),
                           lambda v: v == -1.0 or 0.0 < v < 1.0, "empty or a level in (0, 1)", path, default=-1.0),
        "iters": _parse(meta, "iters", int, lambda v: 0 <= v <= MAX_ITERS, f"an integer 0-{MAX_ITERS}", path),
        "max_disp": _parse(meta, "max_disp", float, finite(0, MAX_DISP_LIMIT), f"a number in (0, {MAX_DISP_LIMIT:g}] px", path),
        "sigma": _parse(meta, "sigma", float, finite(0, 100), "a positive bandwidth (px)", path),
        # older exports carry none: their risk output is raw (scale 1)
        "risk_scale": _parse(meta, "risk_scale", float, risk_scale_ok, f"a number in (0, {MAX_RISK_SCALE:g}]",
                             path, default=1.0),
        # older exports carry none: they are Stereo Risk networks
        "arch": _parse(meta, "arch", str, lambda v: v in ARCH_NAMES, " or ".join(ARCH_NAMES), path, default="stereorisk"),
        "head": _parse(meta, "head", str, lambda v: v in HEADS, " or ".join(HEADS), path),
        "solver": _parse(meta, "solver", str, lambda v: v in ("bisect", "exact"), "bisect or exact", path, default="bisect"),
        "pad_multiple": _parse(meta, "pad_multiple", int, lambda v: v == PAD_MULTIPLE, str(PAD_MULTIPLE), path),
        "dynamic": _parse(meta, "dynamic", str, lambda v: v in ("true", "false"), "true or false", path) == "true",
        "config": _parse(meta, "config", lambda v: json.loads(v) if len(v) < 100_000 else None,
                         lambda v: isinstance(v, dict), "a JSON object", path),
        "step": _parse(meta, "step", lambda v: -1 if v == "" else int(v), lambda v: v >= -1, "an integer or empty", path, default=-1),
        "height": _parse(meta, "height", str, side, f"empty or a multiple of {PAD_MULTIPLE} up to {MAX_EXPORT_SIDE}", path, default=""),
        "width": _parse(meta, "width", str, side, f"empty or a multiple of {PAD_MULTIPLE} up to {MAX_EXPORT_SIDE}", path, default=""),
    }
    if c["solver"] == "bisect" and c["head"] != "expectation" and c["iters"] < 1:
        raise ContractError(f"{path}: metadata field 'iters' is 0 for a bisection head; re-export the model")
    c["interval_scale"] = _parse(meta, "interval_scale", lambda v: () if v == "" else tuple(float(s) for s in v.split(",")),
                                 lambda v: v == () or (len(v) == 2 and all(risk_scale_ok(s) for s in v)),
                                 f"empty or two numbers in (0, {MAX_RISK_SCALE:g}]", path, default=())
    c["interval_scale"] = c["interval_scale"] or None
    # older exports carry none: the risk output times risk_scale
    c["risk_table"] = _parse(meta, "risk_table", _table, lambda v: v == () or risk_table_ok(v),
                             f"empty or two rows of at most {MAX_TABLE_KNOTS} knots", path, default=()) or None
    c["interval"] = None if c["interval"] == -1.0 else c["interval"]
    # older exports carry none: eval's reliability diagram then shows the one level
    c["interval_levels"] = _parse(meta, "interval_levels", _table,
                                  lambda v: v == () or interval_levels_ok(v),
                                  f"empty or at most {MAX_LEVELS} rows of a level and two widths", path, default=()) or None
    if c["interval_levels"] is not None and (c["interval"] is None or all(abs(r[0] - c["interval"]) > 1e-6
                                                                           for r in c["interval_levels"])):
        raise ContractError(f"{path}: metadata field 'interval_levels' without a row for its interval; re-export the model")
    if c["interval_scale"] is not None and c["interval"] is None:
        raise ContractError(f"{path}: metadata field 'interval_scale' without an interval; re-export the model")
    if (c["interval"] is not None) != ("lower" in c["outputs"]):
        raise ContractError(f"{path}: metadata field 'interval' does not match the lower/upper outputs; re-export the model")
    if not c["dynamic"] and not (c["height"] and c["width"]):
        raise ContractError(f"{path}: a static export without its height and width; re-export the model")
    c["size"] = (int(c["height"]), int(c["width"])) if not c["dynamic"] else None
    c["step"] = None if c["step"] < 0 else c["step"]
    for k in ("preset", "recipe", "precision", "kernel"):
        c[k] = meta.get(k) or None
    return c


# --- calibrations a checkpoint carries (export --weights --calibrate-risk / --calibrate-interval) ---

def _checked_rows(value: Any, ok, what: str, flag: str, path: str | Path) -> tuple | None:
    """A checkpoint's table of numbers as a tuple of float tuples, None where it has none; a table
    that ``ok`` refuses is a one-line ``StereoRiskError`` saying how to re-calibrate."""
    if value is None:
        return None
    if not ok(value):
        raise StereoRiskError(f"{path}: its {what}; re-calibrate with 'stereorisk export --weights {flag}'")
    return tuple(tuple(float(v) for v in row) for row in value)


def checked_risk_table(value: Any, path: str | Path) -> tuple | None:
    """A checkpoint's ``risk_table`` (``[raw knots, error knots]``, ``export --weights --calibrate-risk``)
    as a tuple of two tuples, None where it has none; anything else is refused."""
    return _checked_rows(value, risk_table_ok, "risk_table is not two rows of increasing knots", "--calibrate-risk", path)


def checked_interval_scales(value: Any, path: str | Path) -> dict[float, tuple[float, float]]:
    """A checkpoint's ``interval_scales`` (``{level: [lower tail, upper tail]}``, written by ``export
    --weights --calibrate-interval``) as ``{round(level, 6): (lo, hi)}``; anything else is refused."""
    if value is None:
        return {}
    ok = isinstance(value, dict) and len(value) <= 64 and all(
        isinstance(k, (int, float, str)) and isinstance(v, (list, tuple)) and len(v) == 2 for k, v in value.items())
    try:
        out = {round(float(k), 6): (float(v[0]), float(v[1])) for k, v in value.items()} if ok else None
    except (TypeError, ValueError):
        out = None
    if out is None or not all(0 < k < 1 and risk_scale_ok(a) and risk_scale_ok(b) for k, (a, b) in out.items()):
        raise StereoRiskError(f"{path}: its interval_scales is not a table of levels in (0, 1) with two positive widths each; "
                              "re-calibrate with 'stereorisk export --weights --calibrate-interval'")
    return out


def checked_interval_levels(value: Any, path: str | Path) -> tuple[tuple[float, float, float], ...] | None:
    """A checkpoint's level table (``interval_calibration["levels"]``, :func:`interval_levels_ok`) as
    tuples, None where it has none; anything else is refused."""
    return _checked_rows(value, interval_levels_ok, "interval levels are not rows of increasing levels with two widths each",
                         "--calibrate-interval", path)


def checkpoint_interval_levels(ckpt: dict, level: float | None, path: str | Path) -> tuple | None:
    """The level table of a checkpoint's interval calibration (``interval_calibration``, written by
    ``export --weights --calibrate-interval``) where it was fitted at ``level``, else None."""
    fit = ckpt.get("interval_calibration")
    if level is None or not isinstance(fit, dict) or not isinstance(fit.get("level"), float) or abs(fit["level"] - level) > 1e-6:
        return None
    return checked_interval_levels(fit.get("levels"), path)


def checked_risk_scale(value: Any, path: str | Path) -> float:
    """A checkpoint's ``risk_scale`` as a float in ``(0, MAX_RISK_SCALE]``; anything else is refused."""

    # a number as `export --calibrate-risk` stores it; a string or a tensor is not one
    scale = float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else float("nan")
    if not risk_scale_ok(scale):
        raise StereoRiskError(f"{path}: its risk_scale is {value!r}, expected a number in (0, {MAX_RISK_SCALE:g}]; "
                              "re-export the model with 'stereorisk export --calibrate-risk'")
    return scale
