"""``stereorisk benchmark``: latency, memory and throughput of every runtime on the same weights.

The machine this runs on may be shared and noisy, so every number is a median over repeats and the
variants of one preset and size are measured back to back in one run; compare them as ratios.
"""

from __future__ import annotations

import dataclasses
import platform
import statistics
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from stereorisk.model import StereoRisk, build_model
from stereorisk.risk import expectation, l1_risk

SIZES = {"kitti": (384, 1248), "sceneflow": (544, 960)}  # padded input sizes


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


@dataclass
class Report:
    machine: dict
    matmul_gflops: float
    rows: list[Row] = field(default_factory=list)
    heads: list[dict] = field(default_factory=list)
    flops: dict = field(default_factory=dict)  # preset -> GFLOP per pair at each size

    def to_dict(self) -> dict:
        return {"machine": self.machine, "matmul_gflops": self.matmul_gflops, "flops": self.flops,
                "rows": [asdict(r) for r in self.rows], "heads": self.heads}


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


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
    try:
        with open("/proc/cpuinfo") as f:
            names = [ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")]
        if names:
            info["cpu"] = f"{names[0]} x{len(names)}"
    except OSError:
        pass
    try:
        import onnxruntime as ort

        info["onnxruntime"] = ort.__version__
        info["providers"] = ort.get_available_providers()
    except ImportError:
        pass
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def head_timing(preset: str, size: tuple[int, int], repeats: int) -> dict:
    """The coarse stage's head alone on its real shape ``[1, N, H/4, W/4]``: expectation, 11-step
    bisection and the exact solver (ms, medians)."""
    model = build_model(preset)
    n = model.cfg.coarse_hypotheses
    h, w = size[0] // 4, size[1] // 4
    g = torch.Generator().manual_seed(0)
    prob = torch.softmax(torch.randn(1, n, h, w, generator=g) * 3.0, dim=1)
    disp = model.coarse_hypotheses()
    out = {"preset": preset, "shape": f"1x{n}x{h}x{w}"}
    with torch.no_grad():
        for name, fn in (("expectation", lambda: expectation(prob, disp)),
                         ("bisect11", lambda: l1_risk(prob, disp, iters=11)),
                         ("exact", lambda: l1_risk(prob, disp, solver="exact"))):
            out[name + "_ms"] = 1000 * _time(fn, repeats)[0]
    return out


def run(presets: list[str], sizes: list[str], repeats: dict[str, int], *, checkpoint: str | None = None,
        device: str = "auto", fp16: bool = True, progress: Callable[[str], None] = print) -> Report:
    """Measure every variant; see the module docstring. ``repeats`` maps preset -> repeats."""
    from stereorisk.checkpoint import model_from_checkpoint
    from stereorisk.runtime import DeviceError, cpu_supports_bf16, openvino_available, openvino_model, ort_session

    from .pipeline import ExportOptions, export_model

    report = Report(machine=machine(), matmul_gflops=matmul_gflops())
    progress(f"matmul: {report.matmul_gflops:.1f} GFLOP/s")
    import onnxruntime as ort

    cuda = "CUDAExecutionProvider" in ort.get_available_providers() and device != "cpu"
    for preset in presets:
        if checkpoint:
            model, _ = model_from_checkpoint(checkpoint)
        else:
            torch.manual_seed(0)
            model = build_model(preset)
        model.configure_head(iters=11)
        model.eval()
        reps = repeats.get(preset, 3)
        warm = 1 if reps > 1 else 0
        report.flops[preset] = {}
        with tempfile.TemporaryDirectory() as tmp:
            h0, w0 = SIZES[sizes[0]]
            opts = ExportOptions(formats=("onnx", "ts"), out=Path(tmp) / "m", iters=11, height=h0, width=w0,
                                 dynamic=True, verify=False)
            t0 = time.perf_counter()
            files = export_model(model, opts, base=Path(tmp) / "m").files
            onnx_path, ts_path = files
            progress(f"{preset}: ONNX + TorchScript export {time.perf_counter() - t0:.0f} s")
            sessions = {"onnxruntime cpu": ort_session(onnx_path, "cpu")[0]}
            if cuda:
                try:
                    sessions["onnxruntime cuda fp32"] = ort_session(onnx_path, "cuda")[0]
                    if fp16:
                        f16 = export_model(model, dataclasses.replace(opts, formats=("onnx",), fp16=True),
                                           base=Path(tmp) / "m").files[0]
                        sessions["onnxruntime cuda fp16"] = ort_session(f16, "cuda")[0]
                except Exception as exc:  # noqa: BLE001 - report and measure the rest
                    progress(f"CUDA provider unavailable: {str(exc).splitlines()[0]}")
            runners: dict[str, Callable] = {}
            if openvino_available():  # the OpenVINO backend, as `--device openvino [--precision bf16]` runs it
                onnx_bytes = onnx_path.read_bytes()
                runners["openvino cpu fp32"] = openvino_model(onnx_bytes, "fp32")[0]
                try:
                    runners["openvino cpu bf16"] = openvino_model(onnx_bytes, "bf16")[0]
                except DeviceError as exc:  # a CPU without native bf16
                    progress(f"OpenVINO bf16 skipped: {exc}")
            ts = torch.jit.load(str(ts_path))  # traced once; the trace is size-generic (checked by the exporter tests)
            for k, size_name in enumerate(sizes):
                h, w = SIZES[size_name]
                g = torch.Generator().manual_seed(k)
                left = torch.randint(0, 256, (1, 3, h, w), generator=g).float()
                right = torch.randint(0, 256, (1, 3, h, w), generator=g).float()
                flops = model_flops(model, h, w)
                report.flops[preset][size_name] = flops / 1e9
                feeds = {"left": left.numpy(), "right": right.numpy()}
                variants: list[tuple[str, Callable[[], object]]] = [
                    ("eager", lambda: model(left, right)), ("torchscript", lambda: ts(left, right))]
                variants += [(name, lambda s=sess: s.run(["disparity"], feeds)) for name, sess in sessions.items()]
                variants += [(name, lambda r=run_ov: r(feeds["left"], feeds["right"], ("disparity",)))
                             for name, run_ov in runners.items()]
                if cpu_supports_bf16():  # `--precision bf16`: autocast, FP32_PARTS kept in fp32
                    def eager_bf16():
                        with torch.autocast("cpu", dtype=torch.bfloat16):
                            return model(left, right)

                    variants.append(("eager bf16", eager_bf16))
                for name, fn in variants:
                    with torch.no_grad():
                        sec, peak = _time(fn, reps, warmup=warm)
                    row = Row(preset, f"{size_name} {h}x{w}", name, 1000 * sec, reps, peak, flops / sec / 1e9)
                    report.rows.append(row)
                    progress(f"{preset} {size_name} {name}: {row.median_ms:.0f} ms")
                if k:
                    continue
                # Same weights, other heads, eager, at the first size: what the L1-risk head costs.
                for variant, change, undo in (("eager, expectation head", {"head": "expectation"}, {"head": "risk"}),
                                              ("eager, exact solver", {"solver": "exact"}, {"solver": "bisect"})):
                    model.configure_head(**change)
                    with torch.no_grad():
                        sec, peak = _time(lambda: model(left, right), reps, warmup=warm)
                    model.configure_head(**undo)
                    report.rows.append(Row(preset, f"{size_name} {h}x{w}", variant, 1000 * sec, reps, peak,
                                           flops / sec / 1e9))
                    progress(f"{preset} {size_name} {variant}: {1000 * sec:.0f} ms")
        report.heads.append(head_timing(preset, SIZES[sizes[0]], max(reps, 3)))
    return report


def markdown(report: Report) -> str:
    """The report as Markdown tables (machine, end-to-end rows with ratios to eager, heads)."""
    m = report.machine
    lines = [f"Machine: {m.get('cpu')}, {m.get('threads')} torch threads, torch {m.get('torch')}, "
             f"onnxruntime {m.get('onnxruntime', '-')}; fp32 matmul {report.matmul_gflops:.1f} GFLOP/s.", "",
             "| preset | size | variant | median ms | vs eager | peak RSS MB | GFLOP/s | % of matmul |",
             "|---|---|---|---:|---:|---:|---:|---:|"]
    eager = {(r.preset, r.size): r.median_ms for r in report.rows if r.variant == "eager"}
    for r in report.rows:
        ratio = r.median_ms / eager[(r.preset, r.size)] if (r.preset, r.size) in eager else float("nan")
        frac = 100 * r.gflops / report.matmul_gflops if np.isfinite(r.gflops) else float("nan")
        lines.append(f"| {r.preset} | {r.size} | {r.variant} | {r.median_ms:.0f} | {ratio:.2f}x | "
                     f"{r.peak_rss_mb:.0f} | {r.gflops:.1f} | {frac:.0f} % |")
    lines += ["", "| preset | coarse head shape | expectation ms | bisect-11 ms | exact ms | exact / expectation |",
              "|---|---|---:|---:|---:|---:|"]
    for h in report.heads:
        lines.append(f"| {h['preset']} | {h['shape']} | {h['expectation_ms']:.1f} | {h['bisect11_ms']:.1f} | "
                     f"{h['exact_ms']:.1f} | {h['exact_ms'] / h['expectation_ms']:.1f}x |")
    return "\n".join(lines).replace("nan", "-")
