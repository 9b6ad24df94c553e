"""Opening an exported file (``.onnx`` through onnxruntime or OpenVINO with numpy arrays end to end;
``.ts`` and ``.pt2``, which need libtorch anyway, import torch when opened) into an :class:`Opened`
model, after :mod:`stereorisk.modelfile` and :meth:`~stereorisk.runtime.contract.ModelContract.from_metadata` have
checked it, each ONNX run held to the bounds of :mod:`stereorisk.runtime.bounds`.
"""

from __future__ import annotations

import contextlib
import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from stereorisk.errors import StereoRiskError
from stereorisk.limits import address_space_at_most
from stereorisk.runtime.bounds import RUN_HEADROOM, cpu_seconds_at_most, pair_memory_bytes, run_cpu_seconds_at_most, run_error
from stereorisk.runtime.contract import EXPORTED_SUFFIXES, ModelContract
from stereorisk.runtime.autopick import choose, measuring
from stereorisk.runtime.devices import (DeviceError, cpu_supports_bf16, device_candidates, import_onnxruntime, openvino_available,
                                        openvino_min_side, openvino_model, ort_session, torch_device)
from stereorisk.runtime.ov_cache import model_digest


# (left, right, output names) -> {name: array}; inputs are float32 [B,3,H,W] 0-255 numpy arrays.
OutputsRunner = Callable[[np.ndarray, np.ndarray, "tuple[str, ...]"], "dict[str, np.ndarray]"]


@dataclass
class Opened:
    """An exported model ready to run: ``run(left, right)`` with float32 ``[B,3,H,W]`` 0-255 numpy
    arrays -> float32 disparity ``[B,H,W]`` numpy; ``run_all`` -> ``{name: array}`` for every output
    (``disparity``, and ``risk`` [B,H,W] px when exported with ``--risk``)."""

    meta: dict[str, str]
    run_outputs: OutputsRunner
    provider: str  # e.g. "CPUExecutionProvider", "CUDAExecutionProvider", "torch cpu", "torch cuda"
    outputs: tuple[str, ...] = ("disparity",)
    contract: ModelContract | None = None  # what the file declares, checked (None: opened unchecked)
    auto_reason: str = ""  # --device auto on a CPU: what it chose and why (runtime.autopick)

    def run(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        # Only the disparity is fetched: onnxruntime then skips the risk output's copy.
        return self.run_outputs(left, right, ("disparity",))["disparity"]

    def run_all(self, left: np.ndarray, right: np.ndarray) -> dict[str, np.ndarray]:
        return self.run_outputs(left, right, self.outputs)


def _open_onnx(data: bytes, meta: dict[str, str], contract: ModelContract | None, device: str, threads: int | None,
               precision: str, np_dtype, auto: bool = False) -> Opened:
    """An :class:`Opened` ONNX model on one backend (``cpu``, ``cuda``, ``tensorrt`` or ``openvino``).
    An INT8 export runs as what it is, whatever ``precision`` says (``int8`` asks for one)."""
    int8 = contract is not None and contract.precision == "int8"
    if precision == "int8" and not int8:
        raise DeviceError("`precision` int8 runs an INT8 export: write one with 'stereorisk export --onnx --int8' "
                          "(the shipped model has one: omit `model`)")
    if int8:
        precision = "int8"
    if device == "openvino":
        run_ov, provider, names = openvino_model(data, precision, threads)
        smallest = openvino_min_side(contract.config if contract is not None else {})
        fallback: list = []

        config = contract.config if contract is not None else None

        def run_outputs(left: np.ndarray, right: np.ndarray, wanted: tuple[str, ...]) -> dict[str, np.ndarray]:
            left, right = np.asarray(left).astype(np_dtype, copy=False), np.asarray(right).astype(np_dtype, copy=False)
            if min(left.shape[-2:]) >= smallest:
                if config is None:
                    return run_ov(left, right, wanted)
                # Compiling at the pair's size folds what depends on the size alone, then the run:
                # both under the bounds of an onnxruntime run (memory at OpenVINO's estimate).
                batch, _, h, w = left.shape
                limit = 2 * batch * pair_memory_bytes(config, h, w, "openvino") + RUN_HEADROOM
                seconds = run_cpu_seconds_at_most(config, h, w, batch)
                try:
                    with address_space_at_most(limit), cpu_seconds_at_most(seconds, run_ov.cancel) as over:
                        return run_ov(left, right, wanted)
                except Exception as exc:  # noqa: BLE001 - OpenVINO raises RuntimeError for every failure
                    raise run_error(exc, w, h, seconds if over else None, limit) from None
            if not auto:
                raise StereoRiskError(f"`device` openvino needs at least {smallest} px per side for this model (its pyramid "
                                      f"pooling), got {left.shape[-1]}x{left.shape[-2]} padded; use `device` cpu or auto")
            if not fallback:  # auto: such a pair runs on onnxruntime's CPU provider instead
                fallback.append(ort_session(data, "cpu", threads)[0])
            return dict(zip(wanted, fallback[0].run(list(wanted), {"left": left, "right": right})))

        if auto:
            provider += f" (onnxruntime CPU below {smallest} px)"
        return Opened(meta, run_outputs, provider, names, contract)
    if precision not in ("fp32", "int8"):
        raise DeviceError(f"`precision` {precision}: onnxruntime runs an export in the precision it was exported in "
                          "(export --fp16 for CUDA, --int8 for CPUs); bf16 runs .pt checkpoints on a CPU with native bf16")
    sess, provider = ort_session(data, device, threads)
    if int8:
        provider += " int8 (QDQ convolutions)"
    ort = import_onnxruntime()
    names = tuple(o.name for o in sess.get_outputs())

    config = contract.config if contract is not None else None
    capped = config is not None and provider == "CPUExecutionProvider"

    def run_outputs(left: np.ndarray, right: np.ndarray, wanted: tuple[str, ...]) -> dict[str, np.ndarray]:
        feeds = {"left": np.asarray(left).astype(np_dtype, copy=False), "right": np.asarray(right).astype(np_dtype, copy=False)}
        # A graph that passed every check may still build tensors from the pair's shape (Shape ->
        # Expand, MatMul chains): on the CPU its run may take at most twice what a stereorisk
        # network of its contract needs at this size, plus headroom for the reader/writer threads.
        batch, _, h, w = feeds["left"].shape
        limit = 2 * batch * pair_memory_bytes(config, h, w) + RUN_HEADROOM if capped else None
        seconds = run_cpu_seconds_at_most(config, h, w, batch) if capped else None
        options = ort.RunOptions()
        try:
            with address_space_at_most(limit) if limit else contextlib.nullcontext(), \
                    cpu_seconds_at_most(seconds, lambda: setattr(options, "terminate", True)) as over:
                return dict(zip(wanted, sess.run(list(wanted), feeds, options)))
        except Exception as exc:  # noqa: BLE001 - onnxruntime's Fail, RuntimeException, InvalidArgument ...
            raise run_error(exc, w, h, seconds if over else None, limit) from None

    return Opened(meta, run_outputs, provider, names, contract)


def _measured(data: bytes, meta: dict[str, str], contract: ModelContract | None, threads: int | None, precision: str,
              np_dtype) -> Opened:
    """``--device auto`` on a CPU: the faster of OpenVINO and onnxruntime for this model here
    (:func:`~stereorisk.runtime.autopick.choose`: cached, else measured), with the reason."""
    opened: dict[str, Opened] = {}

    def opener(dev: str):
        def run():
            opened[dev] = _open_onnx(data, meta, contract, dev, threads, precision, np_dtype, auto=True)
            return opened[dev].run
        return run

    try:
        pick = choose(model_digest(data), precision, threads, contract.size if contract is not None else None,
                      opener("openvino"), opener("cpu"), np_dtype)
    except DeviceError:  # OpenVINO cannot run this model here: the CPU provider, as before
        return _open_onnx(data, meta, contract, "cpu", threads, precision, np_dtype, auto=True)
    chosen = opened.get(pick.device) or _open_onnx(data, meta, contract, pick.device, threads, precision, np_dtype, auto=True)
    chosen.auto_reason = pick.reason
    return chosen


def open_exported(path: str | Path, *, device: str = "cpu", threads: int | None = None, check: bool = True,
                  precision: str = "fp32", trusted: bool = False) -> Opened:
    """Open an ``.onnx`` (onnxruntime, no torch), ``.ts`` (TorchScript) or ``.pt2`` (torch.export) file.

    ``check``: refuse the file (:class:`ContractError`) unless its metadata passes :meth:`ModelContract.from_metadata`,
    and (ONNX) unless its graph is the contract's (:func:`~stereorisk.modelfile.check_onnx_graph`).
    Every file is checked by :mod:`stereorisk.modelfile` before a runtime reads it (a
    :class:`~stereorisk.modelfile.ModelFileError` when refused): no model file can run code.
    ``trusted``: open a ``.ts`` file, which cannot be checked (``--trust-model``; the exporter's
    own verification of the file it just wrote).
    """
    from stereorisk.modelfile import MAX_MODEL_BYTES, ModelFileError, check_onnx_graph, check_pt2, check_torchscript, scan_onnx

    path = Path(path)
    if path.stat().st_size > MAX_MODEL_BYTES:
        raise ModelFileError(f"{path}: {path.stat().st_size / 2**30:.1f} GiB is larger than any model stereorisk writes")
    if path.suffix == ".onnx":
        # Checked before onnxruntime sees it, and the session is built from the checked bytes.
        data = path.read_bytes()
        scan = scan_onnx(data)
        meta = scan.metadata
        contract = ModelContract.from_metadata(meta, path) if check else None
        if contract is not None:
            check_onnx_graph(scan, contract.input_dtype, contract.outputs)
        np_dtype = np.uint8 if meta.get("input_dtype") == "uint8" else np.float32
        candidates = device_candidates(device)
        if precision == "bf16" and device == "auto":  # bf16 exports run on OpenVINO only
            candidates = [d for d in candidates if d != "cpu"]
        elif device == "auto" and not {"cuda", "tensorrt"} & set(candidates) and measuring() and openvino_available():
            return _measured(data, meta, contract, threads, precision, np_dtype)
        for i, dev in enumerate(candidates):
            try:
                return _open_onnx(data, meta, contract, dev, threads, precision, np_dtype, auto=device == "auto")
            except DeviceError:
                if i == len(candidates) - 1:
                    raise
        raise DeviceError(f"`precision` {precision}: no backend here runs it")
    if path.suffix not in EXPORTED_SUFFIXES:
        raise StereoRiskError(f"{path}: unknown exported-model type {path.suffix!r}")
    if path.suffix == ".ts":
        check_torchscript(path, trusted)  # before torch is imported: a refusal costs nothing
    import torch

    extra = {"stereorisk.json": ""}
    if device in ("tensorrt", "openvino") or (precision != "fp32" and path.suffix != ".ts"):
        raise DeviceError(f"`device` {device} / `precision` {precision} run .onnx exports (bf16: also .ts); a "
                          f"{path.suffix} file runs with torch on `device` cpu or cuda in fp32")
    dev = torch_device(device)
    if path.suffix == ".ts":
        with warnings.catch_warnings():  # torch 2.1x warns that TorchScript is deprecated, at every load
            warnings.simplefilter("ignore", FutureWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            module = torch.jit.load(str(path), map_location=dev, _extra_files=extra)
    else:
        check_pt2(path)  # torch.export.load can execute code from the archive: refuse such files first
        module = torch.export.load(str(path), extra_files=extra).module().to(dev)
    try:
        meta = json.loads(extra["stereorisk.json"] or "{}")
    except ValueError:
        meta = {}
    contract = ModelContract.from_metadata(meta, path) if check else None
    dtype = torch.uint8 if meta.get("input_dtype") == "uint8" else torch.float32
    if threads:
        torch.set_num_threads(threads)
    names = tuple(meta.get("outputs", "disparity").split(","))

    bf16 = precision == "bf16"
    if bf16 and dev.type == "cpu" and not cpu_supports_bf16():
        raise DeviceError("`precision` bf16: this CPU has no native bf16 (AMX or AVX512-BF16); use `precision` fp32")

    def run_torch(left: np.ndarray, right: np.ndarray, wanted: tuple[str, ...]) -> dict[str, np.ndarray]:
        # bf16: autocast over the traced graph; its explicit fp32 casts (sampling, softmax, risk head)
        # stay, as in eager (bad-1px 0.03 % against fp32 on the shipped weights).
        with torch.no_grad(), torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
            out = module(torch.as_tensor(np.asarray(left)).to(dev, dtype), torch.as_tensor(np.asarray(right)).to(dev, dtype))
        out = out if isinstance(out, (tuple, list)) else (out,)  # a traced module computes every output
        return {n: t.float().cpu().numpy() for n, t in zip(names, out) if n in wanted}

    return Opened(meta, run_torch, f"torch {dev.type}" + (" bf16" if bf16 else ""), names, contract)
