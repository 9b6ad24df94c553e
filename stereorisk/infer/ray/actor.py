"""The Ray actor: a predictor per actor, the pairs of its batch computed and written as a local run writes them."""

from __future__ import annotations

import json
import os
import socket
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from stereorisk.errors import one_line
from stereorisk.pairs import NoMorePairs, Pair, read_pair
from stereorisk.infer.processing import PairProcessor
from stereorisk.infer.ray.common import is_uri
from stereorisk.infer.ray.store import Store, fetch
from stereorisk.infer.ray.job import ClusterJob, _row_targets


class PairActor:
    """One model per actor (Ray Data's actor pool): constructed once with a :class:`ClusterJob`, then
    called on batches of rows; returns one result row per pair (``status``: ``done``, ``complete``
    (all its files were there), ``failed`` with its ``reason``, or ``absent``: a frame its video
    declared and did not hold)."""

    def __init__(self, job: ClusterJob) -> None:
        from stereorisk.runtime.predict import Predictor, default_model, split_model_spec

        self.job = job
        self.name = f"{socket.gethostname()}:{os.getpid()}"
        self._tmp = tempfile.TemporaryDirectory(prefix="stereorisk-actor-")
        spec: str | Path
        if job.model_bytes is not None:  # the driver's file, through the object store: one read per actor
            import ray

            arch, path = split_model_spec(job.model)
            local = Path(self._tmp.name) / "model" / path.name
            local.parent.mkdir()
            local.write_bytes(ray.get(job.model_bytes))
            spec = f"{arch}:{local}" if arch else local
        else:
            spec = job.model if job.model is not None else default_model(job.options.precision)
        predictor = Predictor.from_path(spec, job.options)
        self.processor = PairProcessor(predictor, job.settings, job.calibration, job.rectifier)
        self.store = Store(job.out)

    def __call__(self, batch: dict[str, Any]) -> dict[str, list]:
        rows = [{k: (v[i].item() if hasattr(v[i], "item") else v[i]) for k, v in batch.items()} for i in range(len(batch["key"]))]
        results = []
        images = [r for r in rows if r["kind"] == "image"]
        if images:
            results += self._map([(r["key"], self._missing(_row_targets(r)[r["key"]]), r) for r in images], self._read_images)
        for row in rows:
            if row["kind"] == "bag":
                results += self._bag(row)
            elif row["kind"] != "image":
                results += self._video(row)
        out: dict[str, list] = {"key": [], "status": [], "reason": [], "seconds": [], "span": [], "actor": []}
        for result in results:
            for name, value in zip(out, (*result, self.name)):
                out[name].append(value)
        return out

    def _missing(self, paths: dict[str, str]) -> dict[str, str]:
        """The files of a pair still to write: a resumed job's files that exist were written whole by
        this job (atomically), so they are kept; ``force`` writes them all."""
        return dict(paths) if self.job.force else {f: r for f, r in paths.items() if not self.store.exists(r)}

    def _video(self, row: dict) -> list[tuple[str, str, str, float]]:
        from stereorisk.pairs.video import VideoError, open_range

        targets = _row_targets(row)
        try:
            frames = open_range(Path(row["left"]), Path(row["right"]) if row["right"] else None,
                                row["kind"] == "sbs", int(row["start"]))
        except (VideoError, OSError) as exc:
            return [(key, "failed", one_line(exc), 0.0, [0.0, 0.0]) for key in targets]
        except NoMorePairs as exc:  # the recording holds fewer frames than its header declared
            return [(key, "absent", one_line(exc), 0.0, [0.0, 0.0]) for key in targets]
        try:  # every frame is read, complete or not: the next one read is the next frame
            return self._map([(key, self._missing(paths), None) for key, paths in targets.items()],
                             lambda item: frames.next_pair())
        finally:
            frames.close()

    def _bag(self, row: dict) -> list[tuple[str, str, str, float]]:
        """A row of a ROS 2 bag's pairs: read from the stretch of the bag that holds them
        (:func:`~stereorisk.pairs.rosbag.bag_range`), in order."""
        from stereorisk.pairs.rosbag import BagError, bag_range

        targets, frames = _row_targets(row), json.loads(row["frames"])
        plan = {k: tuple(v[0]) for k, v in frames.items()}
        try:
            load = bag_range(row["left"], tuple(json.loads(row["right"])), plan, {k: tuple(v[1]) for k, v in frames.items()})
        except (BagError, OSError) as exc:
            return [(key, "failed", one_line(exc), 0.0, [0.0, 0.0]) for key in targets]
        # every frame is read, complete or not: the bag's reader goes forward only
        return self._map([(key, self._missing(paths), None) for key, paths in targets.items()],
                         lambda item: load(Pair(Path(row["left"]), Path(row["left"]), item[0])))

    def _map(self, items: list[tuple[str, dict[str, str], Any]], load: Callable) -> list[tuple[str, str, str, float]]:
        """``(key, status, reason, seconds, span)`` for each ``(key, missing files, row)`` (``seconds``
        in the model; ``span``: wall-clock ``(start, end)`` of its compute and write, epoch seconds), through
        :func:`~stereorisk.infer.loop.run_pairs` (the next pair read and the last one written on
        helper threads while the model computes, as in a local run); a pair's failure is its
        result, never the batch's. ``load(item)`` gives the pair's views; a video's ``NoMorePairs``
        ends the list (its remaining frames are ``absent``)."""
        from stereorisk.infer.loop import run_pairs

        done: dict[str, tuple] = {}

        def fetch(item):
            key, missing, _ = item
            try:
                views = load(item) if missing or item[2] is None else None  # an image pair with all its files is not read
            except NoMorePairs:
                raise
            except (ValueError, OSError, MemoryError) as exc:  # unreadable or mismatched images, a model limit
                return _Outcome("failed", one_line(exc)), None
            return (views if missing else (_Outcome("complete"), None))

        def compute(left, right):
            if isinstance(left, _Outcome):
                return left
            t0, start = time.perf_counter(), time.time()
            try:
                return self.processor.compute(left, right), time.perf_counter() - t0, start
            except (ValueError, MemoryError) as exc:
                return _Outcome("failed", one_line(exc))

        def sink(item, result) -> None:
            key, missing, _ = item
            if isinstance(result, _Outcome):
                done[key] = (result.status, result.reason, 0.0, [0.0, 0.0])
                return
            maps, seconds, start = result
            try:
                self._write(key, maps, missing)
                done[key] = ("done", "", seconds, [start, time.time()])
            except FileExistsError as exc:
                done[key] = ("failed", f"{exc.filename}: {exc.strerror}", 0.0, [0.0, 0.0])
            except (ValueError, OSError, MemoryError) as exc:
                done[key] = ("failed", one_line(exc), 0.0, [0.0, 0.0])

        run_pairs(compute, items, sink, load=fetch)
        return [(key, *done.get(key, ("absent", "the video ended before this frame", 0.0, [0.0, 0.0])))
                for key, _, _ in items]

    def _write(self, key: str, maps: tuple, missing: dict[str, str]) -> None:
        job, store = self.job, self.store
        if store.local is not None:
            self.processor.write(key, maps, {f: store.local / r for f, r in missing.items()}, exclusive=not job.force)
            return
        with tempfile.TemporaryDirectory(dir=self._tmp.name) as tmp:
            local = {f: Path(tmp) / r for f, r in missing.items()}
            self.processor.write(key, maps, local)
            for f, r in missing.items():
                store.put(r, local[f], exclusive=not job.force)

    def _read_images(self, item):
        row = item[2]
        check = self.processor.size_check()
        if not (is_uri(row["left"]) or is_uri(row["right"])):
            return read_pair(Pair(Path(row["left"]), Path(row["right"]), row["key"]), check)
        with tempfile.TemporaryDirectory(dir=self._tmp.name) as tmp:
            (Path(tmp) / "l").mkdir()
            (Path(tmp) / "r").mkdir()
            left, right = (fetch(u, Path(tmp) / side) if is_uri(u) else Path(u) for u, side in ((row["left"], "l"), (row["right"], "r")))
            return read_pair(Pair(left, right, row["key"]), check)


@dataclass(frozen=True)
class _Outcome:
    """What flows through the pipeline in place of a pair's views or maps when the pair ends early."""

    status: str
    reason: str = ""


