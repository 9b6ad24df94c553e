"""``infer BAG --bag-out OUT``: a run's results as a ROS 2 bag (rosbag2, MCAP storage) that Foxglove,
``ros2 bag play`` and rosbags open, each message with its left frame's stamp and frame id:

- ``/stereorisk/disparity``: ``stereo_msgs/DisparityImage`` (32FC1 px, ``f`` px and ``T`` m from the
  calibration, the valid window, the disparity range searched);
- ``/stereorisk/depth``: ``sensor_msgs/Image`` 32FC1 in metres, NaN where there is none (REP 118);
- ``/stereorisk/risk``: 32FC1 px, the expected |error| (with ``--format risk`` or ``--max-risk``);
- ``/stereorisk/depth_lower`` and ``/stereorisk/depth_upper``: the depth interval's ends, m (``--format interval``);
- ``/stereorisk/points``: ``sensor_msgs/PointCloud2`` with x, y, z (m), rgb and, with an interval,
  an ``uncertainty`` field (the depth interval's width, m) (``--format ply``).

The bag is written in ``.OUT.partial/`` beside ``OUT`` and renamed into place when the run ends, so
no bag that looks complete is ever half-written. A run that stops early (interrupted, or a pair that
fails) closes what it wrote: ``.OUT.partial/bag`` opens, holding every pair finished so far, and
``--resume`` continues it (its pairs are copied, not computed again; :func:`partial_done`). The input
bag is never touched.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from stereorisk.camera.calibration import StereoCalibration, point_cloud
from stereorisk.errors import StereoRiskError
from stereorisk.pairs.rosbag import require_rosbags

TOPICS = {"disparity": ("/stereorisk/disparity", "stereo_msgs/msg/DisparityImage"),
          "depth": ("/stereorisk/depth", "sensor_msgs/msg/Image"),
          "risk": ("/stereorisk/risk", "sensor_msgs/msg/Image"),
          "depth_lower": ("/stereorisk/depth_lower", "sensor_msgs/msg/Image"),
          "depth_upper": ("/stereorisk/depth_upper", "sensor_msgs/msg/Image"),
          "points": ("/stereorisk/points", "sensor_msgs/msg/PointCloud2")}


class BagOutError(StereoRiskError):
    """A bag that cannot be written where it was asked for; says what to do."""


def partial_folder(path: Path) -> Path:
    """Where a ``--bag-out`` run writes before the bag is complete: ``.NAME.partial`` beside it."""
    return Path(path).with_name(f".{Path(path).name}.partial")


def _topics(maps: set[str]) -> list[str]:
    return ["disparity", "depth", *(("risk",) if "risk" in maps else ()),
            *(("depth_lower", "depth_upper") if "interval" in maps else ()), *(("points",) if "points" in maps else ())]


def partial_done(path: Path, job: dict) -> set[int]:
    """The left stamps (ns) of the pairs an earlier, unfinished ``--bag-out`` run wrote completely
    (a message on every topic of its bag): what ``--resume`` skips. A partial bag of another job
    (input, topics, maps: ``job``) or one that does not open is a one-line :class:`BagOutError`."""
    from rosbags.rosbag2 import Reader

    folder = partial_folder(path)
    try:
        recorded = json.loads((folder / "job.json").read_text()) if (folder / "job.json").stat().st_size < 65536 else None
    except (OSError, ValueError):
        recorded = None
    if recorded != job:
        raise BagOutError(f"{folder} is not the unfinished bag of this run (another input, topics or formats); pass "
                          "`force` to start over")
    stamps: dict[str, set[int]] = {}
    try:
        with Reader(folder / "bag") as reader:
            for conn, t, _ in reader.messages():
                stamps.setdefault(conn.topic, set()).add(t)
    except Exception as exc:  # noqa: BLE001 - any reader error means the partial bag cannot be continued
        raise BagOutError(f"{folder}/bag does not open ({str(exc)[:80]}); pass `force` to start over") from None
    wanted = [TOPICS[k][0] for k in _topics(set(job["maps"]))]
    return set.intersection(*(stamps.get(t, set()) for t in wanted)) if stamps else set()


class BagOut:
    """The results bag of one run: :meth:`add` one pair's maps, :meth:`close` (``ok``: rename into
    place; else keep what was written as an openable partial bag for ``--resume``). ``maps``: which
    optional topics it holds (``risk``, ``interval``, ``points``); ``max_disp`` (px): the range a
    DisparityImage declares; ``job``: what a resumed run must match; ``resume``: continue the
    partial bag (copying its ``keep`` stamps)."""

    def __init__(self, path: Path, calibration: StereoCalibration, frame_id: str, *, maps: set[str], max_disp: float,
                 max_depth: float = 100.0, max_uncertainty: float | None = None, force: bool = False,
                 job: dict | None = None, resume: bool = False, keep: set[int] = frozenset()) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.ts = require_rosbags()
        self.path, self.calib, self.frame_id, self.maps = Path(path), calibration, frame_id, maps
        self.max_disp, self.max_depth, self.max_uncertainty, self.force = max_disp, max_depth, max_uncertainty, force
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._dir = partial_folder(self.path)
        if not resume:  # a new run (--force or nothing there: request.py refused an unfinished one without it)
            shutil.rmtree(self._dir, ignore_errors=True)
        self._dir.mkdir(exist_ok=True)
        shutil.rmtree(self._dir / "next", ignore_errors=True)
        self._writer = Writer(self._dir / "next", version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._conns = {k: self._writer.add_connection(TOPICS[k][0], TOPICS[k][1], typestore=self.ts) for k in _topics(maps)}
        self.messages = 0
        if resume:
            self._copy(keep)
        (self._dir / "job.json").write_text(json.dumps(job or {}))

    def _copy(self, keep: set[int]) -> None:
        """The finished pairs of the partial bag, into the bag being written."""
        from rosbags.rosbag2 import Reader

        by_topic = {TOPICS[k][0]: k for k in self._conns}
        with Reader(self._dir / "bag") as reader:
            for conn, t, raw in reader.messages():
                if t in keep and conn.topic in by_topic:
                    self._writer.write(self._conns[by_topic[conn.topic]], t, raw)
                    self.messages += 1

    def _header(self, stamp_ns: int):
        t = self.ts.types
        return t["std_msgs/msg/Header"](t["builtin_interfaces/msg/Time"](stamp_ns // 10**9, stamp_ns % 10**9), self.frame_id)

    def _image(self, stamp_ns: int, values: np.ndarray):
        """A 32FC1 ``sensor_msgs/Image`` of ``values`` ``[H,W]`` (little-endian, NaN where none)."""
        h, w = values.shape
        data = np.ascontiguousarray(values, dtype="<f4").view(np.uint8).reshape(-1)
        return self.ts.types["sensor_msgs/msg/Image"](self._header(stamp_ns), h, w, "32FC1", 0, w * 4, data)

    def _write(self, key: str, stamp_ns: int, msg) -> None:
        self._writer.write(self._conns[key], stamp_ns, self.ts.serialize_cdr(msg, TOPICS[key][1]))
        self.messages += 1

    def add(self, stamp_ns: int, disparity: np.ndarray, risk: np.ndarray | None, lower: np.ndarray | None,
            upper: np.ndarray | None, left_rgb: np.ndarray) -> None:
        """One pair's maps ``[H,W]`` (px; ``disparity`` NaN where ``--max-risk`` dropped a pixel, which
        the other maps then drop too) and its left view ``[H,W,3]`` uint8 (the points' colours)."""
        dropped = ~np.isfinite(disparity)
        t = self.ts.types
        h, w = disparity.shape
        window = t["sensor_msgs/msg/RegionOfInterest"](0, 0, h, w, False)
        image = self._image(stamp_ns, np.where(dropped, np.float32(np.nan), disparity))
        self._write("disparity", stamp_ns, t["stereo_msgs/msg/DisparityImage"](
            self._header(stamp_ns), image, float(self.calib.f), float(self.calib.baseline), window, 0.0,
            float(self.max_disp), 1.0 / 16))
        with np.errstate(all="ignore"):
            depth = self.calib.depth(disparity)
        self._write("depth", stamp_ns, self._image(stamp_ns, depth))
        if "risk" in self._conns and risk is not None:
            self._write("risk", stamp_ns, self._image(stamp_ns, np.where(dropped, np.float32(np.nan), risk)))
        near = far = None
        if "depth_lower" in self._conns and lower is not None:
            with np.errstate(all="ignore"):
                near, far = (np.where(dropped, np.float32(np.nan), end) for end in self.calib.depth_interval(lower, upper))
            self._write("depth_lower", stamp_ns, self._image(stamp_ns, near))
            self._write("depth_upper", stamp_ns, self._image(stamp_ns, far))
        if "points" in self._conns:
            self._write("points", stamp_ns, self._cloud(stamp_ns, depth, left_rgb, None if near is None else far - near))

    def _cloud(self, stamp_ns: int, depth: np.ndarray, rgb: np.ndarray, uncertainty: np.ndarray | None):
        """A ``PointCloud2`` (unordered, little-endian float32 x y z, ``rgb`` packed as ROS does:
        a float32 holding 0x00RRGGBB, and an ``uncertainty`` in m where there is an interval)."""
        t = self.ts.types
        points, colours, width = point_cloud(self.calib, depth, rgb, self.max_depth, uncertainty, self.max_uncertainty)
        names = ["x", "y", "z", "rgb", *(("uncertainty",) if width is not None else ())]
        record = np.zeros(len(points), dtype=[(n, "<f4") for n in names])
        for i, n in enumerate("xyz"):
            record[n] = points[:, i]
        packed = (colours[:, 0].astype(np.uint32) << 16) | (colours[:, 1].astype(np.uint32) << 8) | colours[:, 2]
        record["rgb"] = packed.view(np.float32)
        if width is not None:
            record["uncertainty"] = width
        field = t["sensor_msgs/msg/PointField"]
        fields = [field(n, 4 * i, 7, 1) for i, n in enumerate(names)]  # 7: FLOAT32
        step = 4 * len(names)
        return t["sensor_msgs/msg/PointCloud2"](self._header(stamp_ns), 1, len(points), fields, False, step,
                                                step * len(points), record.view(np.uint8).reshape(-1), True)

    def close(self, ok: bool = True) -> None:
        """End the bag: renamed into place when ``ok`` (replacing an earlier bag only with ``force``),
        else kept as the partial bag that ``--resume`` continues (it opens: rosbags closes it whole)."""
        self._writer.close()
        shutil.rmtree(self._dir / "bag", ignore_errors=True)
        os.replace(self._dir / "next", self._dir / "bag")
        if not ok:
            return
        if self.path.exists():
            if not self.force:
                raise BagOutError(f"{self.path} appeared while the run wrote its bag; pass `force` or choose another `bag_out`")
            if self.path.is_dir() and not self.path.is_symlink():
                shutil.rmtree(self.path)
            else:  # --force over a file or a link: the link goes, never what it points to
                self.path.unlink()
        os.replace(self._dir / "bag", self.path)
        shutil.rmtree(self._dir, ignore_errors=True)


__all__ = ["TOPICS", "BagOut", "BagOutError", "partial_done", "partial_folder"]
