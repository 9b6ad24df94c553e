"""The run loop of ``infer`` and ``submit``: the model computes while helper threads read the next
pairs and write the last one's files (OpenCV and onnxruntime release the GIL), so a run costs about
its pure inference time.
"""

from __future__ import annotations

import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from stereorisk.pairs import NoMorePairs, Pair, read_pair

@dataclass
class RunStats:
    """A run's counts: frames predicted, seconds inside the model and seconds in all."""

    frames: int = 0
    compute_s: float = 0.0  # time inside the model only
    wall_s: float = 0.0

    @property
    def ms_per_frame(self) -> float:
        return 1000.0 * self.compute_s / max(self.frames, 1)


def run_pairs(predict: Callable[[np.ndarray, np.ndarray], Any], pairs: list[Pair],
              sink: Callable[[Pair, Any], None], progress: Callable[[int], None] | None = None,
              prefetch: int = 2, load: Callable[[Pair], tuple[np.ndarray, np.ndarray]] | None = None,
              check: Callable[[int, int], None] | None = None) -> RunStats:
    """Predict every pair, calling ``sink(pair, predict(left, right))`` for each, in order.

    ``load(pair)`` reads a pair's images (default: its two files, :func:`read_pair` with ``check``;
    videos: the next frames, called in order, :func:`stereorisk.pairs.video_pairs`).

    Reading the next pairs and running ``sink`` happen on helper threads while the model computes
    (OpenCV and onnxruntime release the GIL), so a run costs about its pure inference time.
    An exception anywhere stops the run and is re-raised here.
    """
    stats = RunStats()
    t_start = time.perf_counter()
    loaded: queue.Queue = queue.Queue(maxsize=prefetch)
    stop = threading.Event()

    def reader() -> None:
        try:
            for pair in pairs:
                if stop.is_set():
                    return
                try:
                    item = (pair, *(load(pair) if load is not None else read_pair(pair, check)))
                except NoMorePairs:
                    break
                while not stop.is_set():
                    try:
                        loaded.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
        except BaseException as exc:  # noqa: BLE001 - handed to the main thread
            loaded.put(exc)
            return
        loaded.put(None)

    thread = threading.Thread(target=reader, daemon=True)
    thread.start()
    pending = None
    with ThreadPoolExecutor(max_workers=1) as writer:
        try:
            while True:
                item = loaded.get()
                if item is None:
                    break
                if isinstance(item, BaseException):
                    raise item
                pair, left, right = item
                t0 = time.perf_counter()
                disp = predict(left, right)
                stats.compute_s += time.perf_counter() - t0
                if pending is not None:
                    pending.result()  # one write in flight at a time; surfaces write errors
                pending = writer.submit(sink, pair, disp)
                stats.frames += 1
                if progress is not None:
                    progress(stats.frames)
            if pending is not None:
                pending.result()
        finally:
            stop.set()
    stats.wall_s = time.perf_counter() - t_start
    return stats

