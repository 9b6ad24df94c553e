"""The OpenVINO backend (``--device openvino``, ``stereorisk[openvino]``): exported ONNX models on
Intel CPUs, fp32, or bf16 with the precision-sensitive parts kept in fp32; an INT8 (QDQ) export
(``stereorisk export --int8``) compiles as fp32 does, its QuantizeLinear/DequantizeLinear pairs
becoming FakeQuantize ops that the CPU plugin runs as int8 convolutions.

**fp32** compiles the whole graph with ``INFERENCE_PRECISION_HINT=f32`` (OpenVINO would otherwise
run bf16 everywhere on an AMX CPU, which breaks the bisection head: 27 px off on the shipped model),
at each input's static size (:class:`StaticFP32`: with symbolic sizes its sampling grid rounds
differently from the other runtimes), compiled once per size and cached like the bf16 stages.

**bf16**: OpenVINO's CPU plugin has no per-node precision control (the ``disable_fp16_compression``
runtime attribute is ignored for bf16; checked in 2026.5), so the graph is *split* into stages that
alternate between the network's layers — the ONNX nodes under the modules ``features``, ``coarse``
and ``fine`` (convolutions, batch norm, ReLU), compiled in bf16 — and everything else — sampling
positions and ``GridSample``, the softmax, the risk head, hypothesis arithmetic, the same parts as
``--fp16`` keeps in fp32 (``stereorisk.nn.model.FP32_PARTS``), compiled in fp32. Helper nodes that the
ONNX frontend adds (bias reshapes, shape arithmetic) join the stage of their inputs. The split is
made on a model reshaped to the pair's static size and constant-folded (otherwise the cut shape
subgraphs leave dynamic reshapes inside each stage), so one set of stages is compiled per input size
(seconds, once per size) and cached. The shipped model splits into 7 stages.
"""

from __future__ import annotations

import functools
from typing import Any, Callable

import numpy as np

from stereorisk.runtime.ov_cache import cache_folder, compile_cached, model_digest

NETWORK_MODULES = ("/features/", "/coarse/", "/fine/")  # ONNX node-name prefixes of the layers run in bf16
PRECISIONS = ("fp32", "bf16", "int8")
MAX_CACHED_SIZES = 4  # compiled stage sets kept (one per input size; each holds the weights once more)

Runner = Callable[[np.ndarray, np.ndarray, "tuple[str, ...]"], "dict[str, np.ndarray]"]


@functools.lru_cache(maxsize=1)
def openvino_core():
    """The process's one OpenVINO ``Core`` when OpenVINO is installed and sees a CPU, else None
    (creating a Core loads the plugins: once, not per model or per check)."""
    try:
        import openvino as ov
    except ImportError:
        return None
    try:
        core = ov.Core()
        return core if "CPU" in core.available_devices else None
    except Exception:  # noqa: BLE001 - a broken install counts as absent
        return None


def _core():
    """``(openvino module, the process's shared Core)``."""
    import openvino as ov

    return ov, openvino_core()


def _config(precision: str, threads: int | None) -> dict[str, Any]:
    config: dict[str, Any] = {"INFERENCE_PRECISION_HINT": "bf16" if precision == "bf16" else "f32",
                              "PERFORMANCE_HINT": "LATENCY"}
    if threads:
        config["INFERENCE_NUM_THREADS"] = threads
    return config


def _kind(op) -> str | None:
    """``bf16`` (a network layer), ``f32`` (precision-sensitive), None (a frontend helper), or
    ``skip`` (parameters, constants, results)."""
    if op.get_type_name() in ("Parameter", "Constant", "Result"):
        return "skip"
    name = op.get_friendly_name()
    if name.startswith(NETWORK_MODULES):
        return "bf16"
    return "f32" if name.startswith("/") else None


def assign_stages(model) -> tuple[dict, dict]:
    """``(stage, kind)`` per op: a stage number that grows by one wherever the kind changes along
    the data flow, so each stage holds ops of one kind (helpers join their inputs' stage)."""
    stage: dict = {}
    kind: dict = {}
    for op in model.get_ordered_ops():
        k = _kind(op)
        if k == "skip":
            continue
        srcs = [i.get_source_output().get_node() for i in op.inputs()]
        srcs = [s for s in srcs if s in stage]
        if k is None:
            s = max((stage[x] for x in srcs), default=0)
        else:
            s = max((stage[x] + (kind[x] is not None and kind[x] != k) for x in srcs), default=0)
        stage[op], kind[op] = s, k
    return stage, kind


def split_model(model) -> list[tuple[Any, list[str], list[str], str]]:
    """Cut ``model`` (mutated) into stage models ``(model, input names, output names, kind)``; a
    tensor that crosses stages becomes a Result of its stage and a Parameter of each later one."""
    from openvino import Model
    from openvino import opset13 as ops

    stage, kind = assign_stages(model)
    n = max(stage.values()) + 1
    params: dict[int, list] = {k: [] for k in range(n)}
    results: dict[int, list] = {k: [] for k in range(n)}

    def cut(out, key: str, consumers) -> None:
        by_stage: dict[int, list] = {}
        for t in consumers:
            by_stage.setdefault(stage.get(t.get_node(), -1), []).append(t)
        for s, targets in by_stage.items():
            p = ops.parameter(out.get_partial_shape(), out.get_element_type(), name=key)
            for t in targets:
                t.replace_source_output(p.output(0))
            params[s].append((key, p))

    for p in model.get_parameters():  # the inputs: a fresh Parameter in every stage that reads them
        out = p.output(0)
        cut(out, p.get_friendly_name(), [t for t in out.get_target_inputs() if t.get_node().get_type_name() != "Result"])
    count = 0
    for op in model.get_ordered_ops():
        if op not in stage:
            continue
        for out in op.outputs():
            later = [t for t in out.get_target_inputs()
                     if t.get_node().get_type_name() != "Result" and stage.get(t.get_node(), -1) > stage[op]]
            if later:
                count += 1
                key = f"stage_tensor_{count}"
                results[stage[op]].append((key, out))
                cut(out, key, later)
    finals = [(r.output(0).get_any_name(), r.input(0).get_source_output()) for r in model.get_results()]
    stages = []
    for s in range(n):
        outs = list(results[s]) + [(name, src) for name, src in finals if stage.get(src.get_node(), -1) == s]
        sub = Model([ops.result(o) for _, o in outs], [p for _, p in params[s]], f"stage{s}")
        kinds = {kind[o] for o in stage if stage[o] == s} - {None}
        stages.append((sub, [k for k, _ in params[s]], [k for k, _ in outs], kinds.pop() if kinds else "f32"))
    return stages


def runtime_precisions(compiled) -> dict[str, set[str]]:
    """``{layer type: {runtime precisions}}`` of a compiled model (what OpenVINO really runs)."""
    out: dict[str, set[str]] = {}
    for op in compiled.get_runtime_model().get_ops():
        info = op.get_rt_info()
        if "layerType" in info and "runtimePrecision" in info:
            out.setdefault(info["layerType"].astype(str), set()).add(info["runtimePrecision"].astype(str))
    return out


class _PerSize:
    """Work compiled per input size ``[B,3,H,W]`` (:meth:`build`), the most recent few sizes kept."""

    def __init__(self, data: bytes, threads: int | None = None, precision: str = "fp32") -> None:
        self.ov, self.core = _core()
        self.data, self.threads, self.precision = data, threads, precision
        self.digest = model_digest(data)  # once: a bf16 runner compiles several stages per size
        self.from_cache = False  # whether the last build was read from the compiled-model cache
        self.cache: dict[tuple[int, ...], Any] = {}
        self.cancelled = False
        self.current: Any = None  # the request in flight, for cancel()

    def infer(self, request, inputs) -> None:
        """Run ``request`` on ``inputs`` (shared, not copied) asynchronously and wait for it, so that
        :meth:`cancel` from another thread can stop it between two of its nodes."""
        if self.cancelled:
            raise RuntimeError("cancelled")
        self.current = request
        try:
            request.start_async(inputs, share_inputs=True)
            request.wait()
        finally:
            self.current = None

    def cancel(self) -> None:
        """Stop the request in flight (a RuntimeError in the thread that waits on it) and refuse the next."""
        self.cancelled = True
        request = self.current
        if request is not None:
            request.cancel()

    def static_model(self, shape: tuple[int, ...]):
        """The model read from the ONNX bytes, reshaped to ``shape`` where its inputs are dynamic."""
        model = self.core.read_model(self.data)
        if not all(i.get_partial_shape().is_static for i in model.inputs):
            model.reshape({"left": list(shape), "right": list(shape)})
        return model

    def build(self, shape: tuple[int, ...]) -> Any:
        """What a subclass compiles for one input size (called once per size while it is cached)."""
        raise NotImplementedError

    def compile(self, model, shape: tuple[int, ...], precision: str) -> Any:
        """``model`` compiled for the CPU in ``precision``, through the on-disk cache of this model
        and input size (:mod:`stereorisk.runtime.ov_cache`)."""
        folder = cache_folder(self.digest, "CPU", self.precision, shape)
        compiled, self.from_cache = compile_cached(self.core, model, "CPU", _config(precision, self.threads), folder)
        return compiled

    def compiled_for(self, shape: tuple[int, ...]) -> Any:
        """:meth:`build`'s result for ``shape``, from the cache where this size ran before."""
        if shape not in self.cache:
            built = self.build(shape)
            if len(self.cache) >= MAX_CACHED_SIZES:  # a folder of mixed sizes: keep the most recent few
                self.cache.pop(next(iter(self.cache)))
            self.cache[shape] = built
        return self.cache[shape]


class StaticFP32(_PerSize):
    """fp32 OpenVINO runner: the model compiled at each input's static size (cached).

    Compiled with symbolic H and W, OpenVINO computes the cost volume's sampling grid (normalised
    coordinates from the runtime width) with a different rounding: on the shipped 0-192 px weights
    the map then differs from eager by p99.9 0.051 px on the export's noise pair against 0.009 px
    when compiled at the pair's size (onnxruntime, with symbolic sizes: 0.007 px)."""

    def build(self, shape: tuple[int, ...]) -> Any:
        compiled = self.compile(self.static_model(shape), shape, "fp32")
        return compiled.create_infer_request(), compiled

    def __call__(self, left: np.ndarray, right: np.ndarray, wanted: tuple[str, ...]) -> dict[str, np.ndarray]:
        request, compiled = self.compiled_for(tuple(left.shape))
        self.infer(request, {"left": np.ascontiguousarray(left), "right": np.ascontiguousarray(right)})
        # a copy: the request reuses its buffers
        return {n: np.array(request.get_tensor(compiled.output(n)).data) for n in wanted}


class StagedBF16(_PerSize):
    """bf16 OpenVINO runner: per input size, the model split into fp32 and bf16 stages (cached)."""

    def stages(self, shape: tuple[int, ...]) -> list:
        """The compiled stages ``(request, input names, output names, compiled, kind)`` for ``shape`` [B,3,H,W]."""
        return self.compiled_for(shape)

    def build(self, shape: tuple[int, ...]) -> list:
        from openvino import passes

        model = self.static_model(shape)
        manager = passes.Manager()
        manager.register_pass(passes.ConstantFolding())
        manager.run_passes(model)
        compiled = []
        for sub, names_in, names_out, kind in split_model(model):
            c = self.compile(sub, shape, "bf16" if kind == "bf16" else "fp32")
            compiled.append((c.create_infer_request(), names_in, names_out, c, kind))
        return compiled

    def __call__(self, left: np.ndarray, right: np.ndarray, wanted: tuple[str, ...]) -> dict[str, np.ndarray]:
        env: dict[str, np.ndarray] = {"left": np.ascontiguousarray(left), "right": np.ascontiguousarray(right)}
        # Stage tensors are passed on without copies (each stage has its own request, whose buffers
        # are reused only by the next call); only the outputs handed back are copied.
        for request, names_in, names_out, compiled, _ in self.stages(tuple(left.shape)):
            self.infer(request, [env[k] for k in names_in])
            for i, key in enumerate(names_out):
                env[key] = request.get_output_tensor(i).data
        return {k: np.array(env[k]) for k in wanted}


def openvino_model(data: bytes, precision: str = "fp32", threads: int | None = None) -> tuple[Runner, str, tuple[str, ...]]:
    """An OpenVINO (CPU) runner for ONNX bytes: ``(run_outputs, provider, output names)``."""
    ov, core = _core()
    model = core.read_model(data)
    names = tuple(o.get_any_name() for o in model.outputs)
    version = ov.__version__.split("-")[0]
    if precision == "bf16":
        return StagedBF16(data, threads, "bf16"), f"OpenVINO {version} CPU bf16 (sampling, softmax, risk head fp32)", names
    if precision == "int8":  # a QDQ export: FakeQuantize ops run as int8 kernels, the rest in f32 as the hint says
        return StaticFP32(data, threads, "int8"), f"OpenVINO {version} CPU int8 (sampling, softmax, risk head fp32)", names
    return StaticFP32(data, threads, "fp32"), f"OpenVINO {version} CPU fp32", names
