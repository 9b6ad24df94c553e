"""Export a checkpoint and verify every file: the one library call behind ``stereorisk export``,
the benchmark and the tests.

``export_checkpoint(checkpoint, ExportOptions(...))`` loads the checkpoint, sets the fixed-step head,
writes each requested format (ONNX, TorchScript, torch.export), verifies each against PyTorch eager
at the export size (and, for ``dynamic``, a second size at batch 2) and returns what it wrote and
measured. Errors are plain exceptions (:class:`~stereorisk.export.ExportError` for a failed export,
``StereoRiskError`` for bad options, :class:`~stereorisk.nn.checkpoint.CheckpointError` for a bad file);
the CLI turns them into one-line messages.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from stereorisk.errors import StereoRiskError
from stereorisk.nn.checkpoint import save_checkpoint, save_weights
from stereorisk.config import HEADS
from stereorisk.nn.model import StereoRisk
from stereorisk.nn.official import load_network
from stereorisk.runtime.predict import split_model_spec
from stereorisk.runtime import openvino_available, openvino_bf16_available, openvino_min_side

from .exporters import export_onnx, export_pt2, export_torchscript, half_model
from stereorisk.runtime.contract import Calibration

from .metadata import model_metadata
from .verify import GATE_INT8_BAD1, GATE_INT8_EPE, Check, verify, verify_bf16, verify_scenes

FORMATS = {"onnx": ".onnx", "ts": ".ts", "pt2": ".pt2"}
SUFFIXES = {**FORMATS, "pt": ".pt"}  # .pt: the weights-only checkpoint (--weights)


@dataclass(frozen=True)
class ExportOptions:
    """What to write. ``out``: a base path; a path ending in a format's suffix (``m.onnx``) is taken
    as given for that format and its stem names the others. Without ``out``: next to the checkpoint."""

    formats: tuple[str, ...] = ("onnx",)
    out: Path | None = None
    weights: bool = False  # also NAME.pt without optimizer state
    iters: int = 11  # unrolled bisection steps (11 resolve 192 px to 0.05 px)
    height: int = 384
    width: int = 1248
    dynamic: bool = False
    opset: int = 17
    exporter: str = "legacy"  # or dynamo
    input_dtype: str = "float32"  # or uint8
    head: str | None = None  # override the checkpoint's head
    solver: str = "bisect"  # or exact
    kernel: str | None = None  # override the checkpoint's risk kernel (laplacian, gaussian)
    sigma: float | None = None  # override the checkpoint's kernel bandwidth (px)
    beta: float | None = None  # override the checkpoint's Huber threshold (px; head huber)
    range_opening: int | None = None  # override the checkpoint's range_opening (odd; 1 = off; stereorisk networks)
    risk_edge: float | None = None  # override the checkpoint's risk_edge (px; with risk)
    fp16: bool = False  # ONNX only: convolutions in fp16 for the CUDA provider
    risk: bool = False  # second output: the minimum L1 risk per pixel
    interval: float | None = None  # outputs lower/upper: the density's central interval of this level (e.g. 0.9)
    verify: bool = True  # check every file against PyTorch eager (the benchmark skips it)
    force: bool = False  # replace existing files (never the checkpoint being exported)
    check_bf16: bool = False  # also gate OpenVINO bf16 against fp32 eager on synthetic scenes
    int8: bool = False  # also NAME.int8.onnx: INT8 (QDQ) convolutions, written only if it passes its gate
    int8_scenes: int = 16  # calibration scenes of --int8 (export.quantize.CALIBRATION_SCENES)
    calibrate_risk: int = 0  # fit risk_scale on this many held-out synthetic scenes (0: keep the checkpoint's)
    calibrate_interval: int = 0  # fit the interval's tail widths on this many held-out synthetic scenes (with interval)

    def __post_init__(self) -> None:
        bad = [f for f in self.formats if f not in FORMATS]
        if bad:
            raise StereoRiskError(f"unknown format(s) {', '.join(bad)}; choose from {', '.join(FORMATS)}")
        if not self.formats and not self.weights:
            raise StereoRiskError("choose at least one format: `onnx`, `torchscript`, `pt2` or `weights`")
        if self.height % 32 or self.width % 32:
            raise StereoRiskError(f"`height`/`width` must be multiples of 32, got {self.height}x{self.width}")
        if self.interval is not None and not (isinstance(self.interval, (int, float)) and 0.0 < self.interval < 1.0):
            raise StereoRiskError(f"`interval` must be a level in (0, 1), e.g. 0.9, got {self.interval!r}")
        if self.calibrate_interval and self.interval is None:
            raise StereoRiskError("`calibrate_interval` calibrates the `interval` outputs; add `interval` 0.9 (or another level)")
        if self.exporter not in ("legacy", "dynamo"):
            raise StereoRiskError(f"`exporter` must be legacy or dynamo, got {self.exporter!r}")
        if self.int8 and ("onnx" not in self.formats or self.fp16):
            raise StereoRiskError("`int8` quantizes the fp32 ONNX export: add `onnx` (and drop `fp16`)")
        if not 1 <= self.int8_scenes <= 1024:
            raise StereoRiskError(f"`int8_scenes` must be 1-1024, got {self.int8_scenes}")
        if self.fp16 and tuple(self.formats) != ("onnx",):
            raise StereoRiskError("`fp16` applies to ONNX only (the CUDA execution provider); drop `torchscript`/`pt2` or run twice")
        if self.input_dtype not in ("float32", "uint8"):
            raise StereoRiskError(f"`input_dtype` must be float32 or uint8, got {self.input_dtype!r}")
        if self.head is not None and self.head not in HEADS:
            raise StereoRiskError(f"`head` must be one of {', '.join(HEADS)}, got {self.head!r}")
        if self.solver not in ("bisect", "exact"):
            raise StereoRiskError(f"`solver` must be bisect or exact, got {self.solver!r}")
        if self.exporter == "legacy" and not 16 <= self.opset <= 20:
            raise StereoRiskError(f"`opset` {self.opset}: the legacy exporter writes opsets 16-20; pass `exporter` dynamo for 21-23")
        if not 16 <= self.opset <= 23:
            raise StereoRiskError(f"`opset` must be 16-23, got {self.opset}")
        if self.range_opening is not None and (self.range_opening % 2 == 0 or not 1 <= self.range_opening <= 15):
            raise StereoRiskError(f"`range_opening` must be odd, 1-15 (1: off), got {self.range_opening}")
        if self.risk_edge is not None and (not self.risk or not math.isfinite(self.risk_edge) or not 0 <= self.risk_edge <= 1024):
            raise StereoRiskError(f"`risk_edge` is a term of the risk output, 0-1024 px: add `risk` (got {self.risk_edge})")
        if not 1 <= self.iters <= 64:
            raise StereoRiskError(f"`iters` must be 1-64, got {self.iters}")

    def sizes(self) -> list[tuple[int, int, int]]:
        """``(batch, height, width)`` to verify: the export size, and for ``dynamic`` a second size at
        batch 2 (catches frozen dimensions)."""
        second = (2, max(64, self.height // 2 // 32 * 32), max(64, self.width // 2 // 32 * 32))
        return [(1, self.height, self.width)] + ([second] if self.dynamic else [])


def output_path(checkpoint: Path, options: ExportOptions, fmt: str) -> Path:
    """Where ``fmt`` (a key of :data:`SUFFIXES`, or ``int8``: beside the ONNX file, ``NAME.int8.onnx``)
    is written (see :class:`ExportOptions`)."""
    if fmt == "int8":
        onnx_path = output_path(checkpoint, options, "onnx")
        return onnx_path.with_name(onnx_path.stem + ".int8.onnx")
    suffix = SUFFIXES[fmt]
    base = options.out if options.out is not None else checkpoint.with_suffix("")
    if base.suffix in SUFFIXES.values():
        if base.suffix == suffix:
            return base  # taken as given, fp16 too
        base = base.with_suffix("")
    fp16 = options.fp16 and fmt == "onnx"
    return base.parent / (f"{base.name}-fp16{suffix}" if fp16 else f"{base.name}{suffix}")


@dataclass
class ExportResult:
    """What :func:`export_checkpoint` wrote: files, seconds to write each, and verification checks."""

    files: list[Path] = field(default_factory=list)
    seconds: dict[Path, float] = field(default_factory=dict)
    checks: dict[Path, list[Check]] = field(default_factory=dict)
    weights: Path | None = None
    notes: list[str] = field(default_factory=list)
    calibration: dict | None = None  # the risk-scale fit (export --calibrate-risk)
    interval_calibration: dict | None = None  # the interval fit (export --calibrate-interval)
    int8: dict | None = None  # the INT8 quantization's record (export --int8)
    rejected: dict[Path, list[Check]] = field(default_factory=dict)  # INT8 files that failed their gate (removed)

    @property
    def passed(self) -> bool:
        return not self.rejected and all(c.passed for cs in self.checks.values() for c in cs)


def configure(model: StereoRisk, options: ExportOptions) -> StereoRisk:
    """Set the export's head on ``model`` (fixed steps, solver, head, risk and interval outputs) in eval mode."""
    overrides = {k: getattr(options, k) for k in ("head", "kernel", "sigma", "beta", "risk_edge") if getattr(options, k) is not None}
    model.configure_head(iters=options.iters, solver=options.solver, **overrides)
    if options.range_opening is not None:
        if not hasattr(model.cfg, "range_opening"):
            raise StereoRiskError(f"`range_opening` applies to stereorisk networks, not {type(model).__name__}")
        model.cfg = model.cfg.replace(range_opening=options.range_opening)  # validated: odd, 1-15
    model.return_risk = options.risk
    model.interval = None if options.interval is None else float(options.interval)
    return model.eval()


def export_checkpoint(checkpoint: str | Path, options: ExportOptions,
                      progress: Callable[[str], None] | None = None) -> ExportResult:
    """Write (and verify) every format of ``options`` from a ``.pt`` checkpoint, or an official
    ACVNet/GwcNet one (``acvnet:PATH``, or a path recognised from its keys); see the module docstring."""
    arch, checkpoint = split_model_spec(checkpoint)
    model, ckpt = load_network(checkpoint, arch)
    planned = [output_path(checkpoint, options, f) for f in (*options.formats, *(("pt",) if options.weights else ()),
                                                               *(("int8",) if options.int8 else ()))]
    for path in planned:  # before anything is written: a run's last.pt or an earlier export is not ours
        if path.resolve() == checkpoint.resolve():
            raise StereoRiskError(f"the export would overwrite the checkpoint it reads ({checkpoint}); choose another `out`")
        if path.exists() and not options.force:
            raise StereoRiskError(f"{path} exists already; pass `force` to overwrite or choose another `out`")
    # tracing and verifying run the network at the export size (and batch 2 at half of it, --dynamic):
    # refuse a size that cannot fit before minutes of tracing end in a MemoryError
    from stereorisk.runtime import available_memory_bytes, pair_memory_bytes

    free = available_memory_bytes()
    need = max(pair_memory_bytes(model.cfg.to_dict(), h * batch, w, "torch") for batch, h, w in options.sizes())
    if free is not None and need > free:
        raise StereoRiskError(f"exporting at {options.height}x{options.width} runs the network at that size, which needs about "
                              f"{need / 1e9:.1f} GB ({free / 1e9:.1f} GB is free); export at a smaller `height`/`width` "
                              "(with `dynamic` the file runs at any size)")
    cal, scales, calibration, fitted = _calibration(model, ckpt, checkpoint, options, progress)
    weights = None
    if options.weights:
        slim = output_path(checkpoint, options, "pt")
        slim.parent.mkdir(parents=True, exist_ok=True)
        extra = {"risk_scale": cal.risk_scale, "risk_calibration": calibration,
                 "risk_table": [list(r) for r in cal.risk_table]} if calibration else None
        if fitted:
            extra = {**(extra or {}), "interval_scales": {k: list(v) for k, v in scales.items()},
                     "interval_calibration": fitted}
        # only the fields that change what the weights predict, not the export's head (iters, solver)
        switched = {k: getattr(options, k) for k in ("range_opening", "risk_edge") if getattr(options, k) is not None}
        if switched and isinstance(ckpt.get("config"), dict):
            extra = {**(extra or {}), "config": {**ckpt["config"], **switched}}
        if extra:  # plain Python numbers only: torch.load(weights_only=True) refuses numpy scalars
            extra = json.loads(json.dumps(extra, default=float))
            if "interval_scales" in extra:  # JSON made the levels strings
                extra["interval_scales"] = {float(k): v for k, v in extra["interval_scales"].items()}
        if "arch" in ckpt:  # an official file: the same weights as a stereorisk checkpoint naming its network
            weights = save_checkpoint(slim, {"model": model.state_dict(), "config": model.cfg.to_dict(),
                                             "recipe": ckpt["recipe"], "step": ckpt.get("step"), **(extra or {})})
        else:
            weights = save_weights(checkpoint, slim, extra)
    result = export_model(model, options, base=checkpoint, recipe=ckpt.get("recipe"), step=ckpt.get("step"),
                          progress=progress, calibration=cal)
    result.weights = weights
    result.calibration = calibration
    result.interval_calibration = fitted
    return result


def _calibration(model: StereoRisk, ckpt: dict, checkpoint: Path, options: ExportOptions,
                 progress: Callable[[str], None] | None) -> tuple[Calibration, dict, dict | None, dict | None]:
    """The calibration the export carries: fitted now (``--calibrate-risk`` / ``--calibrate-interval``)
    or the checkpoint's own. Returns it, the interval widths by level (``{level: (lo, hi)}``, what
    ``--weights`` stores) and the two fits' reports (None where not fitted)."""
    from stereorisk.runtime.contract import checked_interval_scales, checked_risk_table, checkpoint_interval_levels

    risk_fit, interval_fit, scale = None, None, float(ckpt.get("risk_scale", 1.0))
    scales = checked_interval_scales(ckpt.get("interval_scales"), checkpoint)  # the checkpoint's own, by level
    if options.calibrate_risk or options.calibrate_interval:
        from stereorisk.evaluation.calibrate import calibrate

        n = max(options.calibrate_risk, options.calibrate_interval)  # one pass over the scenes serves both
        what = " and ".join(w for w, on in (("the risk map", options.calibrate_risk),
                                            (f"the {options.interval} interval", options.calibrate_interval)) if on)
        if progress:
            progress(f"calibrating {what} on {n} held-out synthetic scenes")
        fits = calibrate(configure(model, options), n, risk=bool(options.calibrate_risk),
                         interval=options.interval if options.calibrate_interval else None)
        risk_fit, interval_fit = fits.get("risk"), fits.get("interval")
        if risk_fit:
            scale = risk_fit["risk_scale"]
        if interval_fit:
            scales[round(options.interval, 6)] = tuple(interval_fit["interval_scale"])
    table = tuple(map(tuple, risk_fit["risk_table"])) if risk_fit else checked_risk_table(ckpt.get("risk_table"), checkpoint)
    levels = (tuple(map(tuple, interval_fit["levels"])) if interval_fit
              else checkpoint_interval_levels(ckpt, options.interval, checkpoint))
    cal = Calibration(risk_scale=scale, risk_table=table, interval=options.interval,
                      interval_scale=scales.get(round(options.interval, 6)) if options.interval is not None else None,
                      interval_levels=levels)
    return cal, scales, risk_fit, interval_fit


def export_model(model: StereoRisk, options: ExportOptions, *, base: Path, recipe: dict | None = None,
                 step: int | None = None, progress: Callable[[str], None] | None = None,
                 calibration: Calibration | None = None) -> ExportResult:
    """Write (and verify) every format of ``options`` from a network; files are named from
    ``options.out``, else from ``base`` (a path whose suffix is replaced). ``calibration``: what the
    files' metadata carries for the runtime (None: raw outputs)."""
    o = options
    model = configure(model, o)
    exported = half_model(model) if o.fp16 else model
    result = ExportResult()
    for fmt in o.formats:
        path = output_path(base, o, fmt)
        path.parent.mkdir(parents=True, exist_ok=True)
        static_pt2 = fmt == "pt2" and o.dynamic
        if static_pt2:
            # torch.export specialises this network's batch and size under symbolic shapes (torch
            # 2.13), so .pt2 programs are static; ONNX and TorchScript cover dynamic sizes.
            result.notes.append(f"{path.name} is static ({o.height}x{o.width}, batch 1): torch.export specialises "
                                "this network's sizes; use .onnx or .ts for `dynamic`")
        meta = model_metadata(exported, input_dtype=o.input_dtype, dynamic=o.dynamic and not static_pt2,
                              size=(o.height, o.width), recipe=recipe, step=step, calibration=calibration)
        if progress:
            progress(f"writing {path}")
        t0 = time.perf_counter()
        if fmt == "onnx":
            export_onnx(exported, path, height=o.height, width=o.width, dynamic=o.dynamic, opset=o.opset,
                        exporter=o.exporter, input_dtype=o.input_dtype, metadata=meta, exclusive=not o.force)
        elif fmt == "ts":
            export_torchscript(model, path, height=o.height, width=o.width, input_dtype=o.input_dtype, metadata=meta, exclusive=not o.force)
        else:
            export_pt2(model, path, height=o.height, width=o.width, input_dtype=o.input_dtype, dynamic=False, metadata=meta, exclusive=not o.force)
        result.seconds[path] = time.perf_counter() - t0
        result.files.append(path)
        if o.verify:
            if progress:
                progress(f"verifying {path}")
            result.checks[path] = verify(path, model, o.sizes() if fmt != "pt2" else o.sizes()[:1], o.input_dtype)
            # The same gate on OpenVINO (fp32), at the sizes it runs (openvino_min_side: 256 px per side).
            ov_sizes = [size for size in o.sizes() if min(size[1:]) >= openvino_min_side(model.cfg.to_dict())]
            if fmt == "onnx" and not o.fp16 and ov_sizes and openvino_available():
                if progress:
                    progress(f"verifying {path} on OpenVINO")
                result.checks[path] += verify(path, model, ov_sizes, o.input_dtype, device="openvino")
            if fmt == "onnx" and o.check_bf16:  # the bf16 mode's gate, on scenes (meaningful for trained weights)
                if not openvino_bf16_available():
                    raise StereoRiskError("`check_bf16` needs OpenVINO ('stereorisk[openvino]') on a CPU with native bf16")
                if progress:
                    progress(f"verifying {path} on OpenVINO bf16")
                result.checks[path] += verify_bf16(path, model, o.height, o.width)
            if fmt == "onnx" and o.int8:
                _write_int8(path, output_path(base, o, "int8"), model, o, result, progress)
    return result


def _write_int8(src: Path, dst: Path, model: StereoRisk, o: ExportOptions, result: ExportResult,
                progress: Callable[[str], None] | None) -> None:
    """``dst``: the INT8 version of ``src`` (:func:`~stereorisk.export.quantize.quantize_int8`), gated
    on scenes against the fp32 eager model on onnxruntime's CPU provider and on OpenVINO (where
    installed, at sizes it runs); a file that fails the gate is removed unless ``o.force``."""
    from .quantize import quantize_int8

    t0 = time.perf_counter()
    info = quantize_int8(src, dst, scenes=o.int8_scenes, progress=progress)
    result.seconds[dst] = time.perf_counter() - t0
    result.files.append(dst)
    result.int8 = info
    checks = []
    devices = ["cpu"] + (["openvino"] if openvino_available() and min(o.height, o.width) >= openvino_min_side(model.cfg.to_dict()) else [])
    for device in devices:
        if progress:
            progress(f"gating {dst} on {device} (INT8 against fp32 eager on 4 synthetic scenes)")
        checks += verify_scenes(dst, model, o.height, o.width, device=device, precision="int8")
    result.checks[dst] = checks
    if not all(c.passed for c in checks) and not o.force:
        dst.unlink()
        result.files.remove(dst)
        result.rejected[dst] = checks
        result.notes.append(f"{dst.name} failed the INT8 gate (bad-1px <= {GATE_INT8_BAD1:g} %, EPE at most "
                            f"+{GATE_INT8_EPE:g} % against fp32): not written; `force` keeps it")
