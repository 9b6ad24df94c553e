"""``stereorisk benchmark``: latency, memory and throughput of every runtime on the same weights.

The machine this runs on may be shared and noisy, so every number is a median over repeats and the
variants of one preset and size are measured back to back in one run; compare them as ratios.

Each runtime row also has its first frame (issue 56, point 4): a fresh session or runner opened and
run once at that size, as a new ``infer`` process waits for its first map (onnxruntime's graph
optimisation, OpenVINO's compile, TorchScript's first profiling run); for OpenVINO once more with
the compiled model read from its on-disk cache (:mod:`stereorisk.runtime.ov_cache`), as a second
``infer`` of the same model and size starts. The benchmark keeps that cache in its own temporary
folder: the first open is cold whatever ran before, and the user's cache is never written.

Every variant computes what the shipped exports compute (:data:`SHIPPED_OUTPUTS`): the disparity,
the risk and the 90 % interval, all fetched. A disparity-only graph hid the interval's cost: on the
``fast`` network its two quantiles, then a bisection with a pass over 192 hypotheses per step, took
999 ms of onnxruntime's 384x1248 frame against 358 ms for the disparity alone (2-core AMD EPYC
Zen 5; now in closed form, :func:`stereorisk.nn.laplace.exact_quantile`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import platform
import statistics
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch

from stereorisk.train.dryrun import process_memory_kib
from stereorisk.nn.model import StereoRisk
from stereorisk.nn.risk import expectation, l1_risk

# padded input sizes; small: a 256x640 crop (quick runs; smaller sizes hit fixed pooling windows)
# vga: a robot camera's frame (issue 56's frames-per-second column)
SIZES = {"kitti": (384, 1248), "sceneflow": (544, 960), "small": (256, 640), "vga": (480, 640)}


@dataclass
class Row:
    preset: str
    size: str
    variant: str
    median_ms: float
    repeats: int
    peak_rss_mb: float = float("nan")  # process peak during this variant, above the pre-run level
    gflops: float = float("nan")  # achieved, from the model's FLOP count
    note: str = ""
    first_ms: float = float("nan")  # open a fresh session / runner and run one frame: nothing cached
    cached_first_ms: float = float("nan")  # OpenVINO: the same, its compiled model read from the disk cache


@dataclass
class Report:
    machine: dict
    matmul_gflops: float
    rows: list[Row] = field(default_factory=list)
    heads: list[dict] = field(default_factory=list)
    swaps: list[dict] = field(default_factory=list)  # whole network per head (head_swap)
    flops: dict = field(default_factory=dict)  # preset -> GFLOP per pair at each size

    def to_dict(self) -> dict:
        return {"machine": self.machine, "matmul_gflops": self.matmul_gflops, "flops": self.flops,
                "rows": [asdict(r) for r in self.rows], "heads": self.heads, "swaps": self.swaps}


def _rss_mb() -> float:
    kib = process_memory_kib("VmRSS")
    return float("nan") if kib is None else kib / 1024.0


class _PeakRSS:
    """Samples resident memory every 10 ms while active; ``peak`` is the maximum above the start."""

    def __enter__(self) -> "_PeakRSS":
        self.start = _rss_mb()
        self.peak = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss_mb() - self.start)
            time.sleep(0.01)

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_mb() - self.start)


def _time(fn: Callable[[], object], repeats: int, warmup: int = 1) -> tuple[float, float]:
    """``(median seconds, peak RSS MB above start)`` of ``fn`` over ``repeats`` after ``warmup`` calls."""
    with _PeakRSS() as mem:
        for _ in range(warmup):
            fn()
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
    return statistics.median(times), mem.peak


# A runtime as a new process meets it: ``open()`` makes a fresh session or runner and returns
# ``(run one frame on feeds, the OpenVINO runner or None)``.
Opener = Callable[[], tuple[Callable[[dict], object], Any]]


def _first_frames(open_: Opener, feeds: dict, reopen: bool) -> tuple[Callable[[dict], object], float, float, bool | None]:
    """``(the runner's frame function, first-frame s, cached first-frame s or nan, cache hit or None)``:
    ``open_`` timed with its first frame; with ``reopen`` (OpenVINO) a second fresh runner the same
    way, which reads what the first compiled from the on-disk cache."""
    def timed_open() -> tuple[Callable[[dict], object], Any, float]:
        t0 = time.perf_counter()
        fn, runner = open_()
        fn(feeds)
        return fn, runner, time.perf_counter() - t0

    fn, runner, first = timed_open()
    if not reopen:
        return fn, first, float("nan"), None
    fn, runner, cached = timed_open()
    return fn, first, cached, bool(runner.from_cache)


@contextlib.contextmanager
def _private_ov_cache(folder: Path) -> Iterator[None]:
    """OpenVINO's compiled-model cache in ``folder`` (created 0700) while the benchmark runs."""
    folder.mkdir(mode=0o700)
    before = os.environ.get("STEREORISK_OPENVINO_CACHE")
    os.environ["STEREORISK_OPENVINO_CACHE"] = str(folder)
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("STEREORISK_OPENVINO_CACHE", None)
        else:
            os.environ["STEREORISK_OPENVINO_CACHE"] = before


def matmul_gflops(n: int = 2048, repeats: int = 5) -> float:
    """This machine's single-precision matmul throughput (GFLOP/s) with torch's threads."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    sec, _ = _time(lambda: a @ b, repeats, warmup=2)
    return 2 * n**3 / sec / 1e9


def model_flops(model: StereoRisk, height: int, width: int) -> float:
    """FLOPs of one forward pass on a ``height x width`` pair (convolutions and matmuls; torch's counter).

    Counted once at 128x256 and scaled by the pixel count: with a fixed number of hypotheses every
    convolution's work is proportional to H*W (a full-size count would cost one more slow forward).
    """
    from torch.utils.flop_counter import FlopCounterMode

    left = torch.zeros(1, 3, 128, 256)
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(left, left)
    return float(counter.get_total_flops()) * (height * width) / (128 * 256)


def machine() -> dict:
    info = {"cpu": platform.processor() or platform.machine(), "threads": torch.get_num_threads(),
            "torch": torch.__version__, "python": platform.python_version()}
    cpu, count = cpuinfo()
    if cpu.get("model name"):
        info["cpu"] = f"{cpu['model name']} x{count}"
    info["cpu_id"] = cpu_id(cpu)
    try:
        import onnxruntime as ort

        info["onnxruntime"] = ort.__version__
        info["providers"] = ort.get_available_providers()
    except ImportError:
        pass
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    info["cpu_flags"] = cpu_flags(cpu)
    return info


# The instruction sets that decide which CPU paths exist: int8 dot products (AVX2 emulates them with
# 16-bit multiply-adds; VNNI and AMX-INT8 have them), native bf16 (AVX512-BF16, AMX-BF16).
PATH_FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_bf16", "amx_int8")


def cpuinfo() -> tuple[dict[str, str], int]:
    """``(the first processor's fields, the number of processors)`` of ``/proc/cpuinfo`` (``({}, 0)``
    where it is unreadable: not Linux)."""
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read()
    except OSError:
        return {}, 0
    blocks = [b for b in text.split("\n\n") if b.strip()]
    first = dict((k.strip(), v.strip()) for k, _, v in (ln.partition(":") for ln in blocks[0].splitlines()) if k.strip()) if blocks else {}
    return first, len(blocks)


def cpu_id(cpu: dict[str, str] | None = None) -> str:
    """Vendor, family, model and stepping (``AuthenticAMD family 23 model 49 stepping 0``): virtual
    machines often name the CPU only "AMD EPYC", while two of them can be different generations whose
    INT8 and fp32 kernels stand in different ratios (docs/int8.md). Empty where unknown."""
    cpu = cpuinfo()[0] if cpu is None else cpu
    keys = ("vendor_id", "cpu family", "model", "stepping")
    if not all(k in cpu for k in keys):
        return ""
    return f"{cpu['vendor_id']} family {cpu['cpu family']} model {cpu['model']} stepping {cpu['stepping']}"


def cpu_flags(cpu: dict[str, str] | None = None) -> list[str]:
    """Which of :data:`PATH_FLAGS` this CPU reports (``/proc/cpuinfo``, or :func:`cpuinfo`'s ``cpu``
    already read; empty where unreadable)."""
    cpu = cpuinfo()[0] if cpu is None else cpu
    flags = set(cpu.get("flags", "").split())
    return [f for f in PATH_FLAGS if f in flags]


def _interleaved(fns: dict[str, Callable[[], object]], repeats: int, warmup: int = 1) -> dict[str, float]:
    """Median seconds of each of ``fns``, timed round-robin (one run of each in turn, ``repeats``
    rounds) so that a slow phase of a shared machine hits all of them alike: their ratios hold up."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


# The outputs of the shipped exports (`export --risk --interval 0.9`, stereorisk/models/*.onnx).
SHIPPED_OUTPUTS = {"risk": True, "interval": 0.9}


def _network(preset: str):
    """Random weights of a preset (:func:`~stereorisk.config.get_config`: the Stereo Risk ones and
    ``fast``) or of a published network (ACVNet, GwcNet)."""
    from stereorisk.config import ARCHS
    from stereorisk.nn.networks import build_arch, build_model

    torch.manual_seed(0)
    return build_arch(preset) if preset in ARCHS else build_model(preset)


def head_timing(preset: str, size: tuple[int, int], repeats: int) -> list[dict]:
    """The heads alone on each stage's real shapes at ``size``; expectation, 11-step bisection and the
    exact solver as the network runs them (ms, medians, interleaved). Stereo Risk: the coarse stage's
    shared grid ``[1, N, H/4, W/4]`` and the refined stage's per-pixel grids ``[1, M, H/2, W/2]``;
    ACVNet / GwcNet: their one full-resolution volume ``[1, max_disp, H, W]`` (1-px grid); ``fast``: its
    1/4-resolution one ``[1, max_disp, H/4, W/4]``."""
    model = _network(preset)
    c = model.cfg
    g = torch.Generator().manual_seed(0)
    rows = []
    if getattr(c, "arch", "") == "fast":  # one stage at 1/4 resolution over the 1-px hypotheses
        quarter = torch.softmax(torch.randn(1, int(c.max_disp), size[0] // 4, size[1] // 4, generator=g) * 3.0, dim=1)
        stages = [("quarter", quarter, torch.arange(int(c.max_disp), dtype=torch.float32))]
    elif hasattr(model, "hypotheses"):  # a published network: one stage at full resolution
        full = torch.softmax(torch.randn(1, int(c.max_disp), *size, generator=g) * 3.0, dim=1)
        stages = [("full", full, model.hypotheses())]
    else:
        h4, w4 = size[0] // 4, size[1] // 4
        coarse = torch.softmax(torch.randn(1, c.coarse_hypotheses, h4, w4, generator=g) * 3.0, dim=1)
        half = torch.rand(1, size[0] // 2, size[1] // 2, generator=g) * c.max_disp
        fine = torch.softmax(torch.randn(1, c.fine_hypotheses, size[0] // 2, size[1] // 2, generator=g) * 3.0, dim=1)
        stages = [("coarse", coarse, model.coarse_hypotheses()), ("refined", fine, model.refined_hypotheses(half))]
    for stage, prob, disp in stages:
        fns = {"expectation": lambda p=prob, d=disp: expectation(p, d),
               "bisect11": lambda p=prob, d=disp: l1_risk(p, d, iters=11, sigma=c.sigma, uniform=True),
               "exact": lambda p=prob, d=disp: l1_risk(p, d, solver="exact", sigma=c.sigma)}
        with torch.no_grad():
            sec = _interleaved(fns, repeats)
        rows.append({"preset": preset, "stage": stage, "shape": "x".join(map(str, prob.shape)),
                     **{f"{k}_ms": 1000 * v for k, v in sec.items()}})
    return rows


def head_swap(model: StereoRisk, left: torch.Tensor, right: torch.Tensor, repeats: int) -> dict[str, float]:
    """The whole network (eager) with each head on the same weights, interleaved: ms per variant."""
    cfg = model.cfg
    variants = {"expectation": {"head": "expectation"}, "bisect11": {"head": "risk", "solver": "bisect", "iters": 11},
                "exact": {"head": "risk", "solver": "exact"}}

    def runner(change: dict) -> Callable[[], object]:
        def fn():
            model.configure_head(**change)
            return model(left, right)
        return fn

    try:
        with torch.no_grad():
            sec = _interleaved({k: runner(v) for k, v in variants.items()}, repeats)
    finally:
        model.configure_head(head=cfg.head, solver=cfg.solver, iters=cfg.iters)
    return {k: 1000 * v for k, v in sec.items()}


def run(presets: list[str], sizes: list[str], repeats: dict[str, int], *, checkpoint: str | None = None,
        device: str = "auto", fp16: bool = True, heads_only: bool = False, int8: bool = True,
        progress: Callable[[str], None] = print) -> Report:
    """Measure every variant; see the module docstring. ``repeats`` maps preset -> repeats.
    ``int8``: also the INT8 export (:mod:`.quantize`, calibrated on 2 scenes: its speed, not its
    accuracy, which ``export --int8`` gates) on onnxruntime's CPU provider and OpenVINO.

    ``heads_only``: only what the disparity head costs (the heads alone, and the whole eager
    network with each head), no exports or runtimes: minutes instead of tens of minutes."""
    from stereorisk.nn.official import load_network
    from stereorisk.runtime.predict import split_model_spec
    from stereorisk.runtime import import_onnxruntime

    report = Report(machine=machine(), matmul_gflops=matmul_gflops())
    progress(f"matmul: {report.matmul_gflops:.1f} GFLOP/s")
    ort = import_onnxruntime()

    cuda = "CUDAExecutionProvider" in ort.get_available_providers() and device != "cpu"
    for preset in presets:
        if checkpoint:
            arch, path = split_model_spec(checkpoint)
            model, _ = load_network(path, arch)
        else:
            model = _network(preset)
        model.configure_head(iters=11)
        model.eval()
        reps = repeats.get(preset, 3)
        warm = 1 if reps > 1 else 0
        report.flops[preset] = {}
        h0, w0 = SIZES[sizes[0]]
        g = torch.Generator().manual_seed(0)
        pair = [torch.randint(0, 256, (1, 3, h0, w0), generator=g).float() for _ in range(2)]
        # Same weights and inputs, each head in turn, at the first size: what the L1-risk head costs.
        swap = head_swap(model, *pair, reps)
        report.swaps.append({"preset": preset, "size": f"{sizes[0]} {h0}x{w0}", **{f"{k}_ms": v for k, v in swap.items()}})
        progress(f"{preset} {sizes[0]} network by head: " + ", ".join(f"{k} {v:.0f} ms" for k, v in swap.items()))
        report.heads.extend(head_timing(preset, (h0, w0), max(reps, 5)))
        if heads_only:
            continue
        # the disparity heads above are compared alone; the runtimes run what ships
        model.return_risk, model.interval = SHIPPED_OUTPUTS["risk"], SHIPPED_OUTPUTS["interval"]
        with tempfile.TemporaryDirectory() as tmp, _private_ov_cache(Path(tmp) / "openvino-cache"):
            openers, ts = _runtimes(model, preset, Path(tmp), h0, w0, int8=int8, cuda=cuda, fp16=fp16, progress=progress)
            for k, size_name in enumerate(sizes):
                _time_size(report, preset, size_name, k, model, ts, openers, reps, warm, progress)
    return report


def _runtimes(model: torch.nn.Module, label: str, tmp: Path, h0: int, w0: int, *, int8: bool, cuda: bool, fp16: bool,
              progress: Callable[[str], None]) -> tuple[dict[str, Opener], Any]:
    """The network exported into ``tmp``, an :data:`Opener` per runtime measured (onnxruntime: CPU
    fp32, INT8; CUDA fp32 / fp16 where present; OpenVINO: fp32, bf16 where the CPU has it, INT8),
    and the TorchScript module."""
    from stereorisk.runtime import openvino_available, openvino_bf16_available, openvino_model, ort_session

    from .pipeline import ExportOptions, export_model

    opts = ExportOptions(formats=("onnx", "ts"), out=tmp / "m", iters=11, height=h0, width=w0, dynamic=True, verify=False,
                         **SHIPPED_OUTPUTS)
    t0 = time.perf_counter()
    onnx_path, ts_path = export_model(model, opts, base=tmp / "m").files
    progress(f"{label}: ONNX + TorchScript export {time.perf_counter() - t0:.0f} s")
    def ort(path: Path, device: str) -> Opener:
        def open_():
            session = ort_session(path, device)[0]
            return (lambda feeds: session.run(None, feeds)), None  # every output, as `infer` fetches them
        return open_

    def ov(data: bytes, precision: str) -> Opener:  # as `--device openvino [--precision bf16]` runs it
        def open_():
            runner, _, names = openvino_model(data, precision)
            return (lambda feeds: runner(feeds["left"], feeds["right"], names)), runner
        return open_

    openers = {"onnxruntime cpu": ort(onnx_path, "cpu")}
    int8_path = None
    if int8:
        from .quantize import quantize_int8

        int8_path = tmp / "m.int8.onnx"
        quantize_int8(onnx_path, int8_path, scenes=2)
        openers["onnxruntime cpu int8"] = ort(int8_path, "cpu")
    if cuda:
        try:
            ort_session(onnx_path, "cuda")  # whether the provider opens at all, before any timing
            openers["onnxruntime cuda fp32"] = ort(onnx_path, "cuda")
            if fp16:
                f16 = export_model(model, dataclasses.replace(opts, formats=("onnx",), fp16=True), base=tmp / "m").files[0]
                openers["onnxruntime cuda fp16"] = ort(f16, "cuda")
        except Exception as exc:  # noqa: BLE001 - report and measure the rest
            progress(f"CUDA provider unavailable: {str(exc).splitlines()[0]}")
    if openvino_available():
        onnx_bytes = onnx_path.read_bytes()
        openers["openvino cpu fp32"] = ov(onnx_bytes, "fp32")
        if openvino_bf16_available():
            openers["openvino cpu bf16"] = ov(onnx_bytes, "bf16")
        else:
            progress("OpenVINO bf16 skipped: this CPU has no native bf16 (AMX or AVX512-BF16)")
        if int8_path is not None:
            openers["openvino cpu int8"] = ov(int8_path.read_bytes(), "int8")
    return openers, torch.jit.load(str(ts_path))  # traced once; the trace is size-generic


def _time_size(report: Report, preset: str, size_name: str, k: int, model: torch.nn.Module, ts: Any,
               openers: dict[str, Opener], reps: int, warm: int, progress: Callable[[str], None]) -> None:
    """Every variant at one size on the same random pair (seed ``k``): rows appended to ``report``.
    The first frame is each variant's warm-up; ``warm`` more calls follow it untimed."""
    from stereorisk.runtime import cpu_supports_bf16

    h, w = SIZES[size_name]
    g = torch.Generator().manual_seed(k)
    left = torch.randint(0, 256, (1, 3, h, w), generator=g).float()
    right = torch.randint(0, 256, (1, 3, h, w), generator=g).float()
    flops = model_flops(model, h, w)
    report.flops[preset][size_name] = flops / 1e9
    feeds = {"left": left.numpy(), "right": right.numpy()}
    def eager_bf16(_feeds):  # `--precision bf16`: autocast, FP32_PARTS kept in fp32
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return model(left, right)

    built: dict[str, Opener] = {"eager": lambda: ((lambda _f: model(left, right)), None),
                                "torchscript": lambda: ((lambda _f: ts(left, right)), None)}
    if cpu_supports_bf16():
        built["eager bf16"] = lambda: (eager_bf16, None)
    for name, open_ in {**built, **openers}.items():
        with torch.no_grad(), _PeakRSS() as mem:
            fn, first, cached, hit = _first_frames(open_, feeds, reopen=name.startswith("openvino"))
            sec, _ = _time(lambda: fn(feeds), reps, warmup=warm)
        note = "" if hit is None else ("compiled model read from the disk cache" if hit else "disk cache not read")
        row = Row(preset, f"{size_name} {h}x{w}", name, 1000 * sec, reps, mem.peak, flops / sec / 1e9, note,
                  1000 * first, 1000 * cached)
        report.rows.append(row)
        progress(f"{preset} {size_name} {name}: {row.median_ms:.0f} ms (first frame {row.first_ms:.0f} ms"
                 + ("" if hit is None else f", from the disk cache {row.cached_first_ms:.0f} ms") + ")")


def markdown(report: Report) -> str:
    """The report as Markdown tables (machine, end-to-end rows with ratios to eager, heads)."""
    m = report.machine
    ident = f" ({m['cpu_id']})" if m.get("cpu_id") else ""
    lines = [f"Machine: {m.get('cpu')}{ident}, {m.get('threads')} torch threads, torch {m.get('torch')}, "
             f"onnxruntime {m.get('onnxruntime', '-')}; fp32 matmul {report.matmul_gflops:.1f} GFLOP/s; "
             f"CPU flags: {' '.join(m.get('cpu_flags') or []) or '-'}.", "",
             "| preset | size | variant | median ms | frames/s | first frame ms | cached first ms | vs eager | "
             "peak RSS MB | GFLOP/s | % of matmul |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    if not report.rows:  # --heads-only: no end-to-end table (an empty one would render as a stray header)
        lines = lines[:1]
    eager = {(r.preset, r.size): r.median_ms for r in report.rows if r.variant == "eager"}
    for r in report.rows:
        ratio = r.median_ms / eager[(r.preset, r.size)] if (r.preset, r.size) in eager else float("nan")
        frac = 100 * r.gflops / report.matmul_gflops if np.isfinite(r.gflops) else float("nan")
        lines.append(f"| {r.preset} | {r.size} | {r.variant} | {r.median_ms:.0f} | {1000.0 / r.median_ms:.2f} | "
                     f"{r.first_ms:.0f} | {r.cached_first_ms:.0f} | {ratio:.2f}x | {r.peak_rss_mb:.0f} | "
                     f"{r.gflops:.1f} | {frac:.0f} % |")
    def head_rows(title: str, entries: list[dict], keys: tuple[str, ...], digits: int) -> list[str]:
        """One table of expectation / bisect-11 / exact times with their ratios to expectation."""
        out = ["", "| " + " | ".join(title.split(",")) + " | expectation ms | bisect-11 ms | ratio | exact ms | ratio |",
               "|" + "---|" * len(keys) + "---:|---:|---:|---:|---:|"]
        for s in entries:
            e, b, x = s["expectation_ms"], s["bisect11_ms"], s["exact_ms"]
            out.append("| " + " | ".join(str(s[k]) for k in keys) +
                       f" | {e:.{digits}f} | {b:.{digits}f} | {b / e:.3f}x | {x:.{digits}f} | {x / e:.3f}x |")
        return out

    lines += head_rows("preset,network at size (eager; head)", report.swaps, ("preset", "size"), 0)
    lines += head_rows("preset,stage,head input", report.heads, ("preset", "stage", "shape"), 1)
    return "\n".join(lines).replace("nan", "-")
