"""One prediction interface shared by infer, eval and submit: an RGB pair in, a disparity map out,
padded to the model's multiple of 32 and cropped back — never resized.

Importing this module imports no torch: exported ``.onnx`` models run through onnxruntime on
numpy arrays; ``.pt`` checkpoints (and ``.ts`` / ``.pt2`` files) import torch when opened.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np

from stereorisk.errors import StereoRiskError
from stereorisk.runtime.bounds import check_memory
from stereorisk.runtime.contract import EXPORTED_SUFFIXES, MAX_ITERS, Calibration, ContractError, checked_interval_scales
from stereorisk.runtime.devices import DeviceError, cpu_supports_bf16, torch_device
from stereorisk.runtime.info import ModelInfo
from stereorisk.runtime.options import PredictorOptions
from stereorisk.runtime.exported import open_exported
from stereorisk.runtime.inputs import MIN_SIZE, Padding, check_pair
from stereorisk.runtime.sgbm import NAME as SGBM_NAME, SGBM

# Official ACVNet/GwcNet checkpoints are .ckpt (their main.py), .pth or .tar files (stereorisk.nn.official).
CHECKPOINT_SUFFIXES = (".pt", ".ckpt", ".pth", ".tar")
MODEL_SUFFIXES = (*CHECKPOINT_SUFFIXES, *EXPORTED_SUFFIXES)
# The models that ship inside the package (stereorisk/models/NAME.onnx, each with its card NAME.json),
# by the names `--model` takes for them: ``default`` (recipe ``default-model``, used when no model is
# given) and ``fast`` (the 2-D network of recipe ``fast-model``, for real time on a CPU).
MODELS_DIR = Path(__file__).resolve().parents[1] / "models"
SHIPPED_MODELS = ("default", "fast")
DEFAULT_MODEL = MODELS_DIR / "default.onnx"
# Unrolled bisection steps of an export (``stereorisk export --iters``, 11 resolve 192 px to 0.05 px);
# a checkpoint runs the same fixed-step head by default, so a .pt and its export agree.
EXPORT_ITERS = 11
# The central level of a checkpoint's interval maps when none is given (``infer --format interval``).
DEFAULT_INTERVAL = 0.9
TRAIN_EXTRA_HINT = "pip install 'stereorisk[train]'"

__all__ = ["MIN_SIZE", "ContractError", "DeviceError", "Predictor", "default_model", "require_torch", "resolve_model"]


def require_torch(what: str):
    """``import torch``, or a ``StereoRiskError`` naming the extra that brings it."""
    try:
        import torch
    except ImportError:
        raise StereoRiskError(f"{what} needs PyTorch, which this install lacks: {TRAIN_EXTRA_HINT} "
                              "(an exported .onnx model runs without it)") from None
    return torch


def split_model_spec(spec: str | Path) -> tuple[str | None, Path]:
    """``acvnet:PATH`` -> ``("acvnet", PATH)``: a published network's checkpoint
    (:data:`~stereorisk.config.ARCHS`); any other spec -> ``(None, Path(spec))``."""
    from stereorisk.config import ARCHS

    arch, sep, rest = str(spec).partition(":")
    return (arch, Path(rest)) if sep and arch in ARCHS else (None, Path(spec))


def parse_iters(value: str | int | None) -> int | None | str:
    """``--iters``: a positive number of fixed bisection steps, ``adaptive`` (the paper's Algorithm 1,
    tolerance-stopped), or None (the default: the export's fixed steps)."""
    if value is None or isinstance(value, int):
        return value
    if str(value).lower() == "adaptive":
        return "adaptive"
    try:
        n = int(value)
    except ValueError:
        n = 0
    if not 1 <= n <= MAX_ITERS:  # 11 steps resolve 192 px to 0.05 px; a huge count only hangs the run
        raise StereoRiskError(f"`iters` must be 1-{MAX_ITERS} bisection steps or 'adaptive', got {value!r}")
    return n


# The test-time head options of a checkpoint (an exported model has them built in).
HEAD_FLAGS = "`head`/`iters`/`solver`/`kernel`/`sigma`/`tol`/`beta`"


def _open_sgbm(opts: PredictorOptions) -> SGBM:
    """``--model sgbm``: OpenCV's StereoSGBM, which has none of a network's head or density options."""
    if opts.head_options() or opts.iters is not None or opts.risk is True or opts.quantile is not None or opts.interval is not None:
        raise StereoRiskError(f"`model` sgbm is OpenCV's StereoSGBM: it has no {HEAD_FLAGS}, no risk map and no "
                              "density (no `quantile`, no intervals)")
    if opts.precision != "fp32":
        raise StereoRiskError("`model` sgbm runs in OpenCV's own precision; drop `precision`")
    return SGBM(threads=opts.threads, max_disp=opts.max_disp)


def _checked_model_path(spec: str | Path) -> tuple[str | None, Path]:
    """``(arch, path)`` of a model argument (``ARCH:PATH`` or a path) that names an existing model
    file of a known kind; otherwise a one-line StereoRiskError."""
    arch, path = split_model_spec(spec)
    prefix, sep, rest = str(spec).partition(":")
    if arch is None and sep and len(prefix) > 1 and Path(rest).is_file() and not path.exists():
        from stereorisk.config import ARCHS

        raise StereoRiskError(f"`model` {spec}: unknown architecture {prefix!r}; ARCH:PATH takes one of {', '.join(ARCHS)}")
    if path.is_dir():
        raise StereoRiskError(f"{path}: is a folder; pass a model file (.onnx, .pt2, .pt, .ts) or ARCH:PATH")
    if path.suffix not in MODEL_SUFFIXES and arch is None:
        raise StereoRiskError(f"{path}: unsupported model file type {path.suffix!r}; pass one of {', '.join(MODEL_SUFFIXES)} "
                              "(or ARCH:PATH for an official ACVNet/GwcNet checkpoint)")
    if not path.is_file():
        raise StereoRiskError(f"{path}: no such model file")
    return arch, path


class Predictor:
    """Wraps a network: ``predictor(left, right)`` with uint8 RGB ``[H,W,3]`` arrays of equal size
    returns float32 disparity ``[H,W]`` in pixels of the input resolution; ``predictor.predict``
    returns ``(disparity, risk)``, ``risk`` ``[H,W]`` (px) only when built with ``risk=True``.

    ``net``: a callable mapping padded float32 numpy arrays ``[1,3,H,W]`` (0-255) to ``[1,H,W]`` (or,
    with ``risk``, to a ``(disparity, risk)`` pair), or a :class:`~stereorisk.nn.model.StereoRisk`
    network (run with torch on ``device``). ``info`` describes the model
    (:class:`~stereorisk.runtime.info.ModelInfo`: path, format, provider, range, head,
    calibration; a mapping of its field names is taken too).
    """

    last_matched = None  # a dense network: every pixel is predicted (the StereoModel protocol)

    def __init__(self, net, *, device: Any = "cpu", info: ModelInfo | dict[str, Any] | None = None, risk: bool = False,
                 precision: str = "fp32", interval: float | None = None, quantile: float | None = None,
                 outputs: tuple[str, ...] | None = None) -> None:
        if quantile is not None and abs(quantile - 0.5) < 1e-9:
            quantile = None  # the median is the disparity already
        if quantile is not None:  # a quantile is one end of the central interval of level |2 tau - 1|
            ends = abs(2.0 * quantile - 1.0)
            if interval is not None and abs(interval - ends) > 1e-6:
                raise StereoRiskError(f"`quantile` {quantile:g} is an end of the {ends:g} interval, not of `interval` "
                                      f"{interval:g}: pass `interval` {ends:g} or drop one of them")
            interval = ends
        self.risk, self.quantile = risk, quantile
        self.interval = interval  # the central level of the lower/upper maps (None: no interval)
        torch = sys.modules.get("torch")  # a torch network implies torch is imported already
        if torch is not None and isinstance(net, torch.nn.Module):
            net.return_risk, net.interval = risk, interval
            outputs = tuple(net.output_names())
            net, net_info = _torch_runner(net, torch.device(device), precision)
            info = {**net_info, **dict(info or {})}
        # the maps ``net`` returns, in order
        self.outputs = outputs or (("disparity", "risk") if risk else ("disparity",))
        self.net = net
        info = ModelInfo.of(info)
        # the calibrated widths of this level's two tails (1, 1: the raw density's)
        self.interval_scale = (tuple(info.interval_scales.get(round(interval, 6), (1.0, 1.0))) if interval is not None
                               else (1.0, 1.0))
        self.info = info.with_(quantile=quantile if quantile is not None else info.quantile,
                               interval_calibrated=interval is not None and self.interval_scale != (1.0, 1.0))
        # what predict_maps applies to the raw maps
        self.calibration = Calibration(risk_scale=info.risk_scale, risk_table=info.risk_table, interval=interval,
                                       interval_scale=self.interval_scale if self.info.interval_calibrated else None,
                                       interval_levels=info.interval_levels)

    @classmethod
    def from_path(cls, path: str | Path | None = None, options: PredictorOptions | None = None,
                  **changes: Any) -> "Predictor | SGBM":
        """Load a model file (``path``; default: the shipped model, :data:`DEFAULT_MODEL`; a name of
        :data:`SHIPPED_MODELS` such as ``fast``: that shipped model): a ``.pt`` checkpoint from ``stereorisk train``, an official ACVNet/GwcNet
        checkpoint (``acvnet:PATH``, ``gwcnet-g:PATH``, ``gwcnet-gc:PATH``, or a bare path recognised
        from its keys; :mod:`stereorisk.nn.official`), or an exported ``.onnx`` (onnxruntime), ``.ts``
        (TorchScript) or ``.pt2`` (torch.export) from ``stereorisk export``; the word ``sgbm`` gives
        OpenCV's StereoSGBM baseline (:class:`~stereorisk.runtime.sgbm.SGBM`, same interface).

        ``options`` (:class:`~stereorisk.runtime.options.PredictorOptions`, default: its defaults) with
        ``changes`` to it by name (the keyword arguments of earlier releases):
        ``device``: ``auto`` (CUDA when available), ``cpu`` or ``cuda`` (a :class:`DeviceError` when
        CUDA cannot be had); ``threads``: intra-op threads (default: the runtime's choice).
        ``iters`` (checkpoints): fixed bisection steps, default :data:`EXPORT_ITERS` like an export,
        or ``"adaptive"`` for the paper's tolerance-stopped Algorithm 1.
        ``head``/``solver``/``kernel``/``sigma``/``tol``/``beta`` (checkpoints): the test-time disparity
        head (risk, huber or expectation) and its settings (default: the checkpoint's; official
        networks: ``expectation``, their own).
        ``info.provider`` says what the model runs on. ``risk``: also return the minimum-risk map
        (a checkpoint always can; an exported model needs the output from ``export --risk``);
        ``"auto"``: where the model has one (``predictor.risk`` says). The map is multiplied by the
        model's calibrated ``risk_scale`` (``info.risk_scale``, 1 for uncalibrated models).
        ``precision``: ``fp32``, or ``bf16`` for a checkpoint (autocast: convolutions in bf16 where the
        CPU has native bf16 or on CUDA; sampling, softmax and the risk head stay fp32, ``FP32_PARTS``).
        ``device`` ``openvino`` / ``tensorrt`` run ``.onnx`` exports.
        ``max_disp`` (``sgbm`` only): its search range in px (default: fitted to each pair).
        ``trust_model``: open a TorchScript ``.ts`` file, whose loading runs code from the file
        (:func:`~stereorisk.modelfile.check_torchscript`); other formats are checked instead.
        ``interval``: also return the ``lower``/``upper`` maps of this central level (e.g. 0.9: the
        density's 5 % and 95 % quantiles; a checkpoint takes any level, an export the one of its
        ``export --interval`` and, where it was calibrated (``--calibrate-interval``), the levels of its
        calibration's table (``info.interval_levels``); ``"auto"``: the export's, where it has one, a checkpoint's
        :data:`DEFAULT_INTERVAL`). ``quantile``: the density's
        ``quantile`` in place of its median as the disparity (a checkpoint: any level in (0, 1); an
        export: one of its interval's two levels).
        """
        opts = (options or PredictorOptions()).with_(**changes)
        path = resolve_model(path, opts.precision)
        if str(path).lower() == SGBM_NAME:  # the classical baseline, not a file
            return _open_sgbm(opts)
        if opts.max_disp is not None:
            raise StereoRiskError("`sgbm_range` sets `model` sgbm's search range; a network's range is its own (info: max_disp)")
        arch, path = _checked_model_path(path)
        iters = parse_iters(opts.iters)
        if path.suffix in EXPORTED_SUFFIXES and arch is None:
            return cls._open_export(path, opts, iters)
        return cls._open_checkpoint(path, arch, opts, iters)

    @classmethod
    def _open_export(cls, path: Path, opts: PredictorOptions, iters: int | str | None) -> "Predictor":
        """An ``.onnx`` / ``.pt2`` / ``.ts`` export: its head is built in, so no head options."""
        if opts.head_options() or iters is not None:
            ckpt = path.with_suffix(".pt")  # the shipped model's checkpoint lies beside its ONNX
            where = f"`model` {ckpt}" if ckpt.is_file() else "its .pt checkpoint"
            raise StereoRiskError(f"{HEAD_FLAGS} apply to checkpoints; {path.name} has them built in: "
                                  f"pass {where} (or re-export with other settings)")
        net, info = _load_exported(path, opts.device, opts.threads, opts.risk, opts.precision, opts.trust_model,
                                   opts.interval, opts.quantile)
        names = info.pop("maps")
        served = info.pop("served_interval")
        return cls(net, info=info, risk=bool(info.pop("has_risk")), outputs=names, quantile=opts.quantile,
                   interval=served if "lower" in names else None)

    @classmethod
    def _open_checkpoint(cls, path: Path, arch: str | None, opts: PredictorOptions, iters: int | str | None) -> "Predictor":
        """A ``.pt`` from ``stereorisk train`` or an official ACVNet / GwcNet checkpoint, in PyTorch."""
        torch = require_torch(f"the checkpoint {path.name}")
        from stereorisk.nn.official import load_network

        if opts.precision == "int8":
            raise StereoRiskError(f"`precision` int8 runs an INT8 ONNX export; quantize {path.name} with "
                                  f"'stereorisk export --onnx --int8 --checkpoint {path}'")
        dev = torch_device(opts.device)
        if opts.precision == "bf16" and dev.type == "cpu" and not cpu_supports_bf16():
            # emulated bf16 is slower than fp32 and no more accurate
            raise StereoRiskError("`precision` bf16: this CPU has no native bf16 (AMX or AVX512-BF16); use fp32")
        if opts.threads:
            torch.set_num_threads(opts.threads)
        model, ckpt = load_network(path, arch)
        try:
            model.configure_head(iters=None if iters == "adaptive" else (iters or EXPORT_ITERS), **opts.head_options())
        except ValueError as exc:  # e.g. --head huber --solver exact
            raise StereoRiskError(f"{path.name}: {exc}") from None
        recipe = ckpt.get("recipe", {})
        interval, quantile = opts.interval, opts.quantile
        level = None if interval is None else (DEFAULT_INTERVAL if quantile is None else None) if interval == "auto" else float(interval)
        cal = Calibration.from_checkpoint(ckpt, path, level)
        return cls(model, device=dev, risk=bool(opts.risk), precision=opts.precision,
                   interval=level, quantile=None if quantile is None else float(quantile),
                   info={"model": str(path), "format": "checkpoint", "preset": recipe.get("preset"),
                         "recipe": recipe.get("name"), "step": ckpt.get("step"), "risk_scale": cal.risk_scale,
                         "interval_scales": checked_interval_scales(ckpt.get("interval_scales"), path),
                         "risk_table": cal.risk_table, "interval_levels": cal.interval_levels})

    def check_size(self, height: int, width: int) -> None:
        """A ``StereoRiskError`` (one line) unless a ``height`` x ``width`` px pair can run: the size a
        static export was made for, and the memory this process can get. Called before a pair is
        decoded (from its files' headers) and again by :meth:`predict`."""
        pad = Padding(height, width)
        fixed = self.info.size
        if fixed and pad.padded != tuple(fixed):
            hp, wp = pad.padded
            raise StereoRiskError(f"{self.info.model} was exported for {fixed[0]}x{fixed[1]} inputs only, got a "
                                  f"{height}x{width} pair (padded {hp}x{wp}); "
                                  "export with --dynamic or at this size")
        config, provider = self.info.config, self.info.provider
        if config and "CUDA" not in provider and "cuda" not in provider:
            runtime = "torch" if provider.startswith("torch") else "openvino" if provider.startswith("OpenVINO") else "onnxruntime"
            check_memory(height, width, config, runtime, Path(self.info.model).name)

    def __call__(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        return self.predict(left, right)[0]

    def describe(self) -> str:
        """Nothing to add about a run (the StereoModel protocol; SGBM reports its search ranges)."""
        return ""

    def predict(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """``(disparity, risk)``, both float32 ``[H,W]`` px at the input resolution; ``risk`` is None
        unless this predictor was built with ``risk=True``."""
        maps = self.predict_maps(left, right)
        return maps["disparity"], maps.get("risk")

    def predict_maps(self, left: np.ndarray, right: np.ndarray) -> dict[str, np.ndarray]:
        """Every map of :attr:`outputs`, float32 ``[H,W]`` px at the input resolution: ``disparity``
        (the density's median, or its ``quantile`` where built with one), ``risk`` (with ``risk``;
        scaled by the model's calibration) and ``lower``/``upper`` (with ``interval``: the density's
        ``(1 -+ interval) / 2`` quantiles, each tail's width around the median scaled by the model's
        interval calibration where it has one at this level). A non-finite value in any map is an error."""
        check_pair(left, right)
        pad = Padding(*left.shape[:2])
        self.check_size(*left.shape[:2])
        out = self.net(pad.pad(left), pad.pad(right))
        out = out if isinstance(out, tuple) else (out,)
        if len(out) != len(self.outputs):
            raise StereoRiskError(f"{self.info.model}: returned {len(out)} maps, expected {len(self.outputs)} "
                                  f"({', '.join(self.outputs)}); the file is not a working stereorisk model")
        maps = {}
        for name, t in zip(self.outputs, out):
            t = np.asarray(t)
            if t.shape != (1, *pad.padded):  # a model of another contract: never write maps of its size
                raise StereoRiskError(f"{self.info.model}: its {name} output is {'x'.join(map(str, t.shape))}, expected "
                                      f"1x{pad.padded[0]}x{pad.padded[1]} for this pair; the file is not a working stereorisk model")
            maps[name] = np.ascontiguousarray(pad.crop(t)[0], dtype=np.float32)
            bad = int(np.count_nonzero(~np.isfinite(maps[name])))
            if bad:  # NaN/inf never becomes a map: a KITTI PNG would encode it as a plausible value
                what = "disparities" if name == "disparity" else f"{name} values"
                raise StereoRiskError(f"{self.info.model} produced {bad} non-finite {what} ({100 * bad / t.size:.1f} % "
                                      "of the pair); its weights are broken (NaN) or it is not a stereorisk model; nothing "
                                      "was written for this pair")
        self.calibration.apply(maps)  # risk table or scale; the interval's tails fitted on held-out scenes
        if "lower" in maps and self.quantile is not None:
            maps["disparity"] = maps["lower" if self.quantile < 0.5 else "upper"]
        return maps


def _torch_runner(model, device, precision: str = "fp32") -> tuple[Callable, dict[str, Any]]:
    """A numpy-in, numpy-out callable running a StereoRisk network with torch on ``device``
    (``precision`` bf16: under autocast, with the network's FP32_PARTS in fp32 as in training)."""
    import torch

    model = model.to(device).eval()  # its outputs (return_risk, interval, quantile) are set by the caller
    bf16 = precision == "bf16"

    def run(left: np.ndarray, right: np.ndarray):
        with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            out = model(torch.from_numpy(left).to(device), torch.from_numpy(right).to(device))
        out = out if isinstance(out, tuple) else (out,)
        arrays = tuple(t.float().cpu().numpy() for t in out)
        return arrays if len(arrays) > 1 else arrays[0]

    c = model.cfg
    return run, {"arch": getattr(c, "arch", "stereorisk"), "head": c.head, "iters": c.iters, "solver": c.solver,
                 "kernel": c.kernel, "sigma": c.sigma, "tol": c.tol, "beta": getattr(c, "beta", None),
                 "max_disp": c.max_disp,
                 "config": c.to_dict(), "provider": f"torch {device.type}" + (" bf16" if bf16 else "")}


def default_model(precision: str = "fp32", name: str = "default") -> Path:
    """The path of the shipped model ``name`` (:data:`SHIPPED_MODELS`; ``precision`` int8: its INT8
    export, ``NAME.int8.onnx``); a ``StereoRiskError`` saying so when this install has none."""
    if name not in SHIPPED_MODELS:
        raise StereoRiskError(f"`model` {name}: no shipped model has that name; the shipped ones are {', '.join(SHIPPED_MODELS)}")
    onnx = _shipped_path(name)
    if precision == "int8":
        int8 = onnx.with_suffix(".int8.onnx")
        if not int8.is_file():
            raise StereoRiskError(f"no INT8 {name} model is installed with this stereorisk ({int8} is missing); pass "
                                  "`model` FILE.int8.onnx (stereorisk export --onnx --int8)")
        return int8
    if not onnx.is_file():
        raise StereoRiskError(f"no {name} model is installed with this stereorisk ({onnx} is missing); "
                              "pass `model` FILE (a .pt checkpoint or an exported .onnx/.ts/.pt2)")
    return onnx


def _shipped_path(name: str) -> Path:
    """Where the shipped model ``name`` lies, installed or not (read at call time: tests move it)."""
    return MODELS_DIR / f"{name}.onnx"


def shipped_models() -> list[tuple[str, Path, bool]]:
    """``(name, .onnx path, installed)`` of each model of :data:`SHIPPED_MODELS`, in that order; its
    card, where installed, is the ``.json`` beside it."""
    return [(name, path, path.is_file()) for name, path in ((n, _shipped_path(n)) for n in SHIPPED_MODELS)]


def resolve_model(spec: str | Path | None, precision: str = "fp32") -> str | Path:
    """A ``--model`` spec with the shipped models' names resolved: None -> the default model, a name of
    :data:`SHIPPED_MODELS` -> that model's file (in ``precision``; :func:`default_model`); any other
    spec (a path, ``ARCH:PATH``, ``sgbm``) unchanged. A name wins over a file of that name in the
    working folder, which could not be a model (no model suffix)."""
    if spec is None:
        return default_model(precision)
    if str(spec) in SHIPPED_MODELS:
        return default_model(precision, str(spec))
    return spec


def _load_exported(path: Path, device: str, threads: int | None, risk: bool = False, precision: str = "fp32",
                   trusted: bool = False, interval: float | str | None = None, quantile: float | None = None):
    """``(net, info)`` for an exported model, after checking its metadata contract; ``info["maps"]``
    names what ``net`` returns (the graph's outputs it fetches, ``quantile``'s renamed ``disparity``)."""
    from stereorisk.modelfile import CorruptModelFile, ModelFileError

    try:
        opened = open_exported(path, device=device, threads=threads, precision=precision, trusted=trusted)
    except (ContractError, DeviceError):
        raise
    except CorruptModelFile as exc:
        raise StereoRiskError(f"{path}: not a readable exported model ({exc})") from None
    except ModelFileError as exc:
        raise StereoRiskError(f"{path}: refused before loading: {exc}") from None
    except ImportError as exc:  # a .ts / .pt2 file on an install without torch
        raise StereoRiskError(f"{path.name} is a {path.suffix} file, which needs PyTorch: {TRAIN_EXTRA_HINT} "
                              f"(or export the model to .onnx) [{exc.name}]") from None
    except Exception as exc:  # noqa: BLE001 - any decoding failure means an unusable file
        first = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
        raise StereoRiskError(f"{path}: not a readable exported model ({first})") from None
    c = opened.contract
    cal = c.calibration
    if risk == "auto":
        risk = "risk" in opened.outputs
    if risk and "risk" not in opened.outputs:
        raise StereoRiskError(f"{path} has no risk output; re-export it with 'stereorisk export --risk' or pass the .pt checkpoint")
    level = cal.interval
    # the calibrated widths it serves, by level: its own, and those of its calibration's level table
    # (the other levels' intervals are the same raw lower/upper maps, widened or narrowed)
    scales = {round(r[0], 6): (r[1], r[2]) for r in (cal.interval_levels or ())}
    if level is not None and cal.interval_scale:
        scales[round(level, 6)] = cal.interval_scale
    served = sorted({*scales, *(() if level is None else (round(level, 6),))})
    if interval == "auto":
        interval = level
    if interval is not None and round(float(interval), 6) not in served:
        have = f"it serves {', '.join(f'{v:g}' for v in served)}" if served else "it has no interval outputs"
        raise StereoRiskError(f"{path}: `interval` {float(interval):g} needs an export with that level ({have}); re-export it "
                              f"with 'stereorisk export --interval {float(interval):g}' or pass the .pt checkpoint")
    if quantile is not None and abs(float(quantile) - 0.5) > 1e-9:
        ends = round(abs(2 * float(quantile) - 1), 6)
        if ends not in served:
            have = (f"it has {', '.join(f'{0.5 * (1 - v):g} and {0.5 * (1 + v):g}' for v in served)}" if served
                    else "it has no interval outputs")
            raise StereoRiskError(f"{path}: `quantile` {float(quantile):g} needs an export holding that quantile ({have}); "
                                  f"export with --interval {ends:g} or pass the .pt checkpoint")
        interval = ends
    fetch = ("disparity", *(("risk",) if risk else ()), *(("lower", "upper") if interval is not None else ()))
    info = {"model": str(path), "format": path.suffix.lstrip("."), "provider": opened.provider,
            "auto_reason": opened.auto_reason,
            **{k: getattr(c, k) for k in ("arch", "preset", "head", "iters", "solver", "kernel", "sigma", "recipe", "step",
                                          "size", "config", "max_disp")},
            "risk_scale": cal.risk_scale, "interval": cal.interval, "risk_table": cal.risk_table,
            "tol": None, "beta": None, "has_risk": bool(risk), "maps": fetch,
            "interval_scales": scales, "interval_levels": cal.interval_levels if interval is not None else None,
            "served_interval": None if interval is None else float(interval)}
    if fetch == ("disparity",):
        return opened.run, info
    def run(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, ...]:
        out = opened.run_outputs(left, right, fetch)  # one run for every map (not one per map)
        return tuple(out[k] for k in fetch)

    return run, info


def running_on(info: ModelInfo) -> str:
    """The line that says which runtime ``--device auto`` chose (and, on a CPU, why)."""
    reason = info.auto_reason
    return f"running on {info.provider}" + (f": {reason}" if reason else "")


def open_predictor(model: str | Path | None, options: PredictorOptions) -> "Predictor | SGBM":
    """``model`` (a spec as ``--model`` takes it; None: the shipped model in ``options.precision``,
    :func:`default_model`) opened with ``options``: what infer, eval and submit open."""
    return Predictor.from_path(resolve_model(model, options.precision), options)

