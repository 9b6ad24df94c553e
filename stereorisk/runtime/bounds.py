"""What one run may cost: memory and CPU-time estimates of a stereorisk network of a contract at a
pair's size, the bounds an ONNX run is held to (address space, CPU time), what memory is free, and
the one-line error of a run that failed or went over.

Estimates are calibrated on this project's CPUs (docs/safety.md); imports no torch.
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Callable

from stereorisk.errors import StereoRiskError
from stereorisk.errors import one_line
from stereorisk.runtime.inputs import MIN_SIZE, Padding


# Address space an ONNX run may take beyond twice its estimate: the reader/writer threads' decoding,
# and the malloc arenas onnxruntime's worker threads reserve on their first allocations (64 MB of
# address space each, one per thread: so much per CPU core).
RUN_HEADROOM = (2 << 30) + (128 << 20) * (os.cpu_count() or 1)
# CPU time an ONNX run may take: CPU_FACTOR times the estimate of a stereorisk network of its
# contract (pair_cpu_seconds) plus CPU_FLOOR_S. A graph of allowed operators can still chain large
# MatMuls (a 2 KB file kept two cores busy for 44 s); stopped between two nodes once over. The
# factor covers CPUs several times slower than the one measured; STEREORISK_CPU_FACTOR raises it.
CPU_FACTOR = 10.0
CPU_FLOOR_S = 10.0


class ModelRunError(StereoRiskError):
    """A model that passed every check and then failed inside its runtime (a graph whose nodes do
    not fit together at run time); the message is one line."""


def run_error(exc: BaseException, width: int, height: int, seconds: float | None, limit: int | None) -> ModelRunError:
    """The one-line error of a failed run: over its CPU time (``seconds``, where the bound fired),
    over its address space (``limit``, where the failure is an allocation), or the runtime's own."""
    if seconds:
        return ModelRunError(f"the model ran for more than {seconds:.0f} CPU seconds on a {width}x{height} pair, "
                             f"{CPU_FACTOR:g}x what a stereorisk network of its contract needs: not a stereorisk "
                             "export, refused (on a much slower CPU, raise STEREORISK_CPU_FACTOR)")
    if limit and ("alloc" in str(exc).lower() or isinstance(exc, MemoryError)):
        return ModelRunError(f"the model needed more than {limit / 1e9:.1f} GB for a {width}x{height} pair, more than a "
                             "stereorisk network of its contract: not a stereorisk export, refused")
    return ModelRunError(f"the model failed while running ({one_line(exc)}); a stereorisk export runs on any "
                         "pair of its sizes: re-export the model")


def _volume_elements(config: dict[str, Any]) -> float:
    """Cost-volume elements per input pixel: coarse hypotheses x channels at 1/4 resolution plus
    refined hypotheses x channels at 1/2 resolution (what dominates the network's activations)."""
    from stereorisk.config import ModelConfig

    if "arch" in config:  # ACVNet / GwcNet: the full-resolution probability volume and 64-channel 1/4 volumes
        planes = float(config.get("max_disp", 192))
        return planes + 64 * (planes / 4) / 16
    d = ModelConfig()
    g = lambda k: float(config.get(k, getattr(d, k)))  # noqa: E731
    return g("coarse_hypotheses") * g("coarse_channels") / 16 + g("fine_hypotheses") * g("fine_channels") / 4


def pair_memory_bytes(config: dict[str, Any], height: int, width: int, runtime: str = "onnxruntime") -> int:
    """Estimated peak memory (bytes) of one pair at ``height`` x ``width`` (input px, padded here).

    Calibrated on this project's CPU by peak RSS over two sizes per preset (bytes per padded pixel,
    onnxruntime: tiny 368, small 565; OpenVINO: small 1,410; PyTorch eager: tiny 2,070, small 4,980,
    paper 13,170) and rounded up: ``400 + 6 e`` for onnxruntime, 2.5x that for OpenVINO and
    ``min(2000 + 60 e, 16000)`` for PyTorch, ``e`` the cost-volume elements per pixel
    (:func:`_volume_elements`). ``runtime``: ``onnxruntime``, ``openvino`` or ``torch``.
    """
    hp, wp = Padding(height, width).padded
    e = _volume_elements(config)
    per_px = {"onnxruntime": 400 + 6 * e, "openvino": 2.5 * (400 + 6 * e)}.get(runtime, min(2000 + 60 * e, 16000))
    return int(hp * wp * per_px)


def pair_cpu_seconds(config: dict[str, Any], height: int, width: int) -> float:
    """Estimated CPU time (s, all threads) of one pair at ``height`` x ``width`` (input px, padded
    here) on onnxruntime's CPU provider: ``(2 + 0.6 e)`` us per padded pixel, ``e`` the cost-volume
    elements per pixel (:func:`_volume_elements`). Measured on an AVX2 AMD EPYC at 256x128-512x256,
    1 and 2 threads: 0.13-0.57 us per pixel per ``e`` (paper, small, tiny, ACVNet, GwcNet-gc)."""
    hp, wp = Padding(height, width).padded
    return hp * wp * (2.0 + 0.6 * _volume_elements(config)) * 1e-6


def run_cpu_seconds_at_most(config: dict[str, Any], height: int, width: int, batch: int = 1) -> float:
    """The CPU seconds an ONNX run of ``batch`` pairs may take before it is stopped (:data:`CPU_FACTOR`,
    or ``STEREORISK_CPU_FACTOR`` where set, times :func:`pair_cpu_seconds`, plus :data:`CPU_FLOOR_S`)."""
    try:
        factor = float(os.environ.get("STEREORISK_CPU_FACTOR", CPU_FACTOR))
    except ValueError:
        factor = CPU_FACTOR
    if not math.isfinite(factor) or factor < 1:
        factor = CPU_FACTOR
    return factor * batch * pair_cpu_seconds(config, height, width) + CPU_FLOOR_S


@contextlib.contextmanager
def cpu_seconds_at_most(seconds: float | None, stop: Callable[[], None]) -> Iterator[list[bool]]:
    """Call ``stop`` once this process has used ``seconds`` of CPU time (all threads) in the block;
    yields a list that holds True once it fired. ``stop`` sets an onnxruntime ``RunOptions``'
    terminate flag or cancels an OpenVINO request: both are checked between nodes, so one node
    runs to its end (its size is what :func:`address_space_at_most` bounds). ``seconds`` None: no bound."""
    fired: list[bool] = []
    if seconds is None:
        yield fired
        return
    done = threading.Event()
    start = time.process_time()

    def watch() -> None:
        while not done.wait(0.05):
            if time.process_time() - start > seconds:
                fired.append(True)
                stop()
                return

    watcher = threading.Thread(target=watch, name="stereorisk-cpu-bound", daemon=True)
    watcher.start()
    try:
        yield fired
    finally:
        done.set()
        watcher.join()


def available_memory_bytes() -> int | None:
    """Memory this process can still allocate: the least of the system's available memory, the
    cgroup's limit (containers) and the address-space limit (``ulimit -v``); None where unknown."""
    import os
    import resource

    limits = []
    try:
        with open("/proc/meminfo") as f:
            info = {ln.split(":")[0]: int(ln.split()[1]) * 1024 for ln in f if ln.split()[1:2] and ln.split()[1].isdigit()}
        limits.append(info["MemAvailable"])
    except (OSError, KeyError, ValueError, IndexError):
        pass
    try:
        top = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if top != "max":
            limits.append(int(top) - int(Path("/sys/fs/cgroup/memory.current").read_text()))
    except (OSError, ValueError):
        pass
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        try:
            with open(f"/proc/{os.getpid()}/status") as f:
                vm = next(int(ln.split()[1]) * 1024 for ln in f if ln.startswith("VmSize:"))
            limits.append(soft - vm)
        except (OSError, StopIteration, ValueError):
            limits.append(soft)
    return max(0, min(limits)) if limits else None


def check_memory(height: int, width: int, config: dict[str, Any], runtime: str, what: str = "this model") -> None:
    """A ``StereoRiskError`` (one line: what is needed, what is free, what fits) when a pair of this size
    would not fit in the memory this process can get."""
    need, free = pair_memory_bytes(config, height, width, runtime), available_memory_bytes()
    if free is None or need <= free:
        return
    scale = math.sqrt(free / need) * 0.9
    fit_w, fit_h = max(MIN_SIZE, int(width * scale) // 32 * 32), max(MIN_SIZE, int(height * scale) // 32 * 32)
    raise StereoRiskError(f"a {width}x{height} pair needs about {need / 1e9:.1f} GB with {what} ({runtime}), and "
                          f"{free / 1e9:.1f} GB is free: downscale the pair (about {fit_w}x{fit_h} fits) or use a "
                          "smaller model preset")
