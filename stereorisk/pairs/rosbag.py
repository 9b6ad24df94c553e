"""Stereo pairs from a ROS 2 bag (rosbag2: a folder with ``metadata.yaml`` and SQLite or MCAP
storage), read with ``rosbags`` (pure Python: no ROS install; the ``ros`` extra).

The left and right image topics (``sensor_msgs/Image``: mono8, rgb8, bgr8, rgba8, bgra8, mono16,
16UC1; or ``sensor_msgs/CompressedImage``: JPEG, PNG) are paired by header stamp within a
tolerance: each left frame takes the right frame nearest in stamp, each right frame serves one left
frame, and what is left over or too far apart is dropped and counted by reason. The cameras'
``CameraInfo`` topics (given, or found next to the image topics: ``.../camera_info``) give the
rectified projection matrices for depth.

A bag is untrusted like an image: every message is size-checked before it is decoded (its declared
width x height under the pixel cap, ``step * height`` within its data), an unknown encoding is one
line, and a bag that cannot be read is one line too.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import cv2
import numpy as np

from stereorisk.errors import StereoRiskError, one_line
from stereorisk.io import MAX_FILE_BYTES, MAX_IMAGE_PIXELS, image_size, to_rgb8, to_uint8
from stereorisk.pairs.files import NoMorePairs, Pair

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
# encoding -> (channels, numpy dtype, OpenCV conversion to RGB or None)
ENCODINGS = {
    "mono8": (1, np.uint8, cv2.COLOR_GRAY2RGB), "8UC1": (1, np.uint8, cv2.COLOR_GRAY2RGB),
    "mono16": (1, np.uint16, cv2.COLOR_GRAY2RGB), "16UC1": (1, np.uint16, cv2.COLOR_GRAY2RGB),
    "rgb8": (3, np.uint8, None), "bgr8": (3, np.uint8, cv2.COLOR_BGR2RGB), "8UC3": (3, np.uint8, cv2.COLOR_BGR2RGB),
    "rgba8": (4, np.uint8, cv2.COLOR_RGBA2RGB), "bgra8": (4, np.uint8, cv2.COLOR_BGRA2RGB),
}
MAX_BUFFERED = 256  # frames read ahead while a pair's partner is still to come (a bag in receive order: a few)
DEFAULT_TOLERANCE_S = 0.005  # hardware-synchronised stereo cameras stamp both views alike; software sync within ms


class BagError(StereoRiskError):
    """A bag, topic or message that cannot be read as stereo frames; the message says why."""


def require_rosbags():
    """The ``rosbags`` package, or a one-line :class:`BagError` naming the extra that brings it."""
    try:
        import rosbags.rosbag2  # noqa: F401 - the import is the check
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise BagError("reading ROS 2 bags needs the rosbags package: pip install 'stereorisk[ros]'") from None
    return get_typestore(Stores.ROS2_HUMBLE)


def is_bag(path: str | Path) -> bool:
    """A rosbag2 folder (it holds ``metadata.yaml``)."""
    p = Path(path)
    return p.is_dir() and (p / "metadata.yaml").is_file()


@dataclass(frozen=True)
class CameraModel:
    """What a ``CameraInfo`` message declares: the image size ``(width, height)`` px and the 3x4
    rectified projection matrix ``P`` (px; the right camera's ``P[0,3] = -f * baseline``)."""

    size: tuple[int, int]
    P: np.ndarray
    topic: str


@dataclass
class BagPairs:
    """A bag's stereo pairs (named by the left stamp in ns), their reader (``load(pair)``, called in
    order), the frame size ``(width, height)`` px, the left frame id, both camera models (or None),
    ``dropped`` (frames not paired, by reason) and ``stamps`` ``{key: (left ns, right ns)}``."""

    pairs: list[Pair]
    load: Callable[[Pair], tuple[np.ndarray, np.ndarray]]
    size: tuple[int, int]
    frame_id: str
    left_info: CameraModel | None = None
    right_info: CameraModel | None = None
    dropped: dict[str, int] = field(default_factory=dict)
    stamps: dict[str, tuple[int, int]] = field(default_factory=dict)
    first: Callable[[], tuple[np.ndarray, np.ndarray]] | None = None  # the first pair, from a reader of its own
    recorded: dict[str, tuple[int, int]] = field(default_factory=dict)  # {key: the two frames' record times, ns}
    topics: tuple[str, str] = ("", "")

    @property
    def fps(self) -> float:
        """Frames per second from the left stamps (the median interval; 10 for one pair)."""
        left = sorted(ls for ls, _ in self.stamps.values())
        gaps = np.diff(left)
        return float(1e9 / np.median(gaps)) if len(gaps) and np.median(gaps) > 0 else 10.0

    def describe(self) -> str:
        """``made N pairs; dropped ...`` in one line."""
        drops = ", ".join(f"{n} {why}" for why, n in self.dropped.items() if n)
        return f"{len(self.pairs)} pairs made" + (f"; dropped {drops}" if drops else "; no frame dropped")


def _open(path: Path):
    from rosbags.rosbag2 import Reader

    try:
        reader = Reader(path)
        reader.open()
    except Exception as exc:  # noqa: BLE001 - rosbags raises its own and the storages' errors: all mean unreadable
        raise BagError(f"{path}: not a readable ROS 2 bag ({one_line(exc, 120)})") from None
    return reader


def _connection(reader, path: Path, topic: str, types: tuple[str, ...]):
    found = [c for c in reader.connections if c.topic == topic]
    if not found:
        images = sorted({c.topic for c in reader.connections if c.msgtype in IMAGE_TYPES})
        raise BagError(f"{path}: no topic {topic}; its image topics: {', '.join(images) or 'none'}")
    if found[0].msgtype not in types:
        raise BagError(f"{path}: {topic} holds {found[0].msgtype}, not {' or '.join(types)}")
    return found[0]


def _messages(reader, connections, typestore, path: Path, span: tuple[int, int] | None = None,
              times: dict | None = None) -> Iterator[tuple[Any, Any]]:
    """``(connection, message)`` in bag order (``span``: only those the bag recorded at ``[start,
    stop)`` ns; ``times`` receives each message's record time by ``(topic, stamp)``); a message too
    large or not of its type is one line."""
    window = {"start": span[0], "stop": span[1]} if span is not None else {}
    try:
        for conn, t, raw in reader.messages(connections=connections, **window):
            if len(raw) > MAX_FILE_BYTES:
                raise BagError(f"{path}: a {conn.topic} message of {len(raw) >> 20} MiB; no camera frame is that large")
            try:
                msg = typestore.deserialize_cdr(raw, conn.msgtype)
            except Exception as exc:  # noqa: BLE001 - a message that does not decode as its type
                raise BagError(f"{path}: a {conn.topic} message is not a valid {conn.msgtype} ({one_line(exc, 80)})") from None
            if times is not None:
                times[(conn.topic, stamp_ns(msg))] = t
            yield conn, msg
    except BagError:
        raise
    except Exception as exc:  # noqa: BLE001 - a truncated or corrupt storage file
        raise BagError(f"{path}: the bag breaks off or is corrupt ({one_line(exc, 120)})") from None


def stamp_ns(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def frame_size_of(msg, topic: str) -> tuple[int, int]:
    """``(width, height)`` px a frame declares (a compressed one: its JPEG/PNG header), checked
    against the pixel cap before any decoding."""
    if hasattr(msg, "encoding"):
        w, h = int(msg.width), int(msg.height)
    else:
        size = image_size(bytes(msg.data[:64 * 1024]))
        if size is None:
            raise BagError(f"{topic}: a CompressedImage of format {str(msg.format)[:40]!r} that is not JPEG or PNG")
        w, h = size
    if not (0 < w and 0 < h and w * h <= MAX_IMAGE_PIXELS):
        raise BagError(f"{topic}: a frame declares {w}x{h} px; not a camera frame stereorisk reads (at most "
                       f"{MAX_IMAGE_PIXELS / 1e6:.0f} MP)")
    return w, h


def check_frame(msg, topic: str) -> tuple[int, int]:
    """What a frame declares, checked without decoding it: its size (:func:`frame_size_of`) and, for
    a raw ``Image``, a known encoding and ``step * height`` within its data; returns ``(width, height)``."""
    w, h = frame_size_of(msg, topic)
    if hasattr(msg, "encoding"):
        enc = str(msg.encoding)
        if enc not in ENCODINGS:
            raise BagError(f"{topic}: encoding {enc[:40]!r} is not one stereorisk reads ({', '.join(ENCODINGS)})")
        channels, dtype, _ = ENCODINGS[enc]
        step, size = int(msg.step), len(msg.data)
        if step < w * channels * np.dtype(dtype).itemsize or step * h > size:
            raise BagError(f"{topic}: a {w}x{h} {enc} frame with step {step} needs {step * h} bytes and holds {size}")
    return w, h


def decode_frame(msg, topic: str) -> np.ndarray:
    """A ``sensor_msgs/Image`` or ``CompressedImage`` as uint8 RGB ``[H,W,3]`` (16-bit scaled by
    255/65535, as 16-bit PNGs are); what it declares is checked first (:func:`check_frame`)."""
    w, h = check_frame(msg, topic)
    data = np.frombuffer(bytes(msg.data), np.uint8) if not isinstance(msg.data, np.ndarray) else msg.data.view(np.uint8)
    if not hasattr(msg, "encoding"):
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        if img is None or img.shape[:2] != (h, w):
            raise BagError(f"{topic}: a CompressedImage that does not decode ({str(msg.format)[:40]})")
        return to_rgb8(img)
    channels, dtype, code = ENCODINGS[str(msg.encoding)]
    row, step = w * channels * np.dtype(dtype).itemsize, int(msg.step)
    rows = data[:step * h].reshape(h, step)[:, :row]
    img = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<"))
    img = img.astype(dtype).reshape(h, w, channels)
    img = to_uint8(img)
    img = img[:, :, 0] if channels == 1 else img
    return np.ascontiguousarray(cv2.cvtColor(img, code) if code is not None else img)


def _match(left: list[int], right: list[int], tolerance_ns: int) -> tuple[list[tuple[int, int]], dict[str, int]]:
    """Pair sorted stamps: each left takes the nearest unused right within ``tolerance_ns``."""
    pairs, used, j = [], set(), 0
    far = 0
    for s in left:
        while j + 1 < len(right) and abs(right[j + 1] - s) <= abs(right[j] - s):
            j += 1
        if right and abs(right[j] - s) <= tolerance_ns and j not in used:
            pairs.append((s, right[j]))
            used.add(j)
        else:
            far += 1
    dropped = {"left frames without a right frame within the tolerance": far,
               "right frames without a left frame": len(right) - len(used)}
    return pairs, dropped


def _info_model(reader, path: Path, topic: str | None, typestore) -> CameraModel | None:
    if topic is None:
        return None
    conn = _connection(reader, path, topic, (INFO_TYPE,))
    for _, msg in _messages(reader, [conn], typestore, path):
        P = np.asarray(msg.p, dtype=np.float64).reshape(3, 4)
        if not np.isfinite(P).all():
            raise BagError(f"{path}: {topic}: its projection matrix is not finite")
        return CameraModel((int(msg.width), int(msg.height)), P, topic)
    raise BagError(f"{path}: {topic} holds no message")


def _sibling_info(reader, image_topic: str) -> str | None:
    """``.../camera_info`` beside ``.../image_rect`` (the image_pipeline's naming), when the bag has it."""
    base = image_topic.rsplit("/", 1)[0]
    topics = {c.topic for c in reader.connections if c.msgtype == INFO_TYPE}
    return f"{base}/camera_info" if f"{base}/camera_info" in topics else None


def bag_pairs(path: str | Path, left_topic: str, right_topic: str, *, tolerance_s: float = DEFAULT_TOLERANCE_S,
              left_info: str | None = None, right_info: str | None = None) -> BagPairs:
    """The stereo pairs of a bag's two image topics (see the module docstring); one pass over the
    bag reads the stamps (and the first frame's size), the returned ``load`` reads the frames
    again, in order, as the run asks for them. Raises :class:`BagError`."""
    typestore, path = require_rosbags(), Path(path)
    if left_topic == right_topic:
        raise BagError(f"`left_topic` and `right_topic` are both {left_topic}; pass the two cameras' image topics")
    if not 0 <= tolerance_s <= 1.0:
        raise BagError(f"`stamp_tolerance` {tolerance_s:g}: a tolerance in seconds, 0-1")
    reader = _open(path)
    try:
        conns = [_connection(reader, path, t, IMAGE_TYPES) for t in (left_topic, right_topic)]
        stamps: dict[str, list[int]] = {left_topic: [], right_topic: []}
        size = frame_id = None
        recorded: dict[tuple[str, int], int] = {}  # (topic, stamp) -> the bag's record time (ns)
        for conn, msg in _messages(reader, conns, typestore, path, times=recorded):
            frame = check_frame(msg, conn.topic)
            if size is None:
                size, frame_id = frame, str(msg.header.frame_id)
            elif frame != size:
                raise BagError(f"{path}: {conn.topic} holds {frame[0]}x{frame[1]} and {size[0]}x{size[1]} frames; "
                               "a run takes frames of one size")
            stamps[conn.topic].append(stamp_ns(msg))
        if size is None:
            raise BagError(f"{path}: {left_topic} and {right_topic} hold no frames")
        infos = [_info_model(reader, path, t or _sibling_info(reader, img), typestore)
                 for t, img in ((left_info, left_topic), (right_info, right_topic))]
    finally:
        reader.close()
    lefts, rights = sorted(set(stamps[left_topic])), sorted(set(stamps[right_topic]))
    duplicates = len(stamps[left_topic]) - len(lefts) + len(stamps[right_topic]) - len(rights)
    matched, dropped = _match(lefts, rights, round(tolerance_s * 1e9))
    dropped["frames with a stamp seen before on their topic"] = duplicates
    if not matched:
        raise BagError(f"{path}: no left and right frames within {tolerance_s * 1000:g} ms of each other; pass a larger "
                       "`stamp_tolerance` or the topics of one stereo camera")
    pairs = [Pair(path, path, f"{ls:019d}.png") for ls, _ in matched]
    plan = {p.key: (ls, rs) for p, (ls, rs) in zip(pairs, matched)}
    record = {p.key: (recorded[(left_topic, ls)], recorded[(right_topic, rs)]) for p, (ls, rs) in zip(pairs, matched)}
    frames = _FrameReader(path, conns, typestore, plan, left_topic)

    def first() -> tuple[np.ndarray, np.ndarray]:
        reader = _FrameReader(path, conns, typestore, plan, left_topic)
        try:
            return reader.load(pairs[0])
        finally:
            reader.close()

    return BagPairs(pairs, frames.load, size, frame_id or "", infos[0], infos[1], dropped, plan, first, record,
                    (left_topic, right_topic))


class _FrameReader:
    """The planned pairs' frames, read in bag order on demand (frames of later pairs wait in a small
    buffer; frames no pair uses are skipped undecoded)."""

    def __init__(self, path: Path, conns, typestore, plan: dict[str, tuple[int, int]], left_topic: str,
                 span: tuple[int, int] | None = None) -> None:
        self.path, self.conns, self.typestore, self.plan, self.left_topic = path, conns, typestore, plan, left_topic
        self.span = span
        self.wanted = {(left_topic, ls) for ls, _ in plan.values()} | {(conns[1].topic, rs) for _, rs in plan.values()}
        self.buffer: dict[tuple[str, int], Any] = {}
        self._it, self._closed = None, False

    def close(self) -> None:
        if self._it is not None and not self._closed:
            self._closed = True
            self._reader.close()

    def load(self, pair: Pair) -> tuple[np.ndarray, np.ndarray]:
        ls, rs = self.plan[pair.key]
        keys = ((self.left_topic, ls), (self.conns[1].topic, rs))
        if self._it is None:
            self._reader = _open(self.path)
            self._it = _messages(self._reader, self.conns, self.typestore, self.path, self.span)
        while not all(k in self.buffer for k in keys):
            item = next(self._it, None)
            if item is None:
                self.close()
                raise NoMorePairs(f"{self.path}: the bag ended before the frames of {pair.key}")
            conn, msg = item
            key = (conn.topic, stamp_ns(msg))
            if key in self.wanted and key not in self.buffer:
                self.buffer[key] = msg
                if len(self.buffer) > MAX_BUFFERED:
                    raise BagError(f"{self.path}: more than {MAX_BUFFERED} frames lie between a left frame and its right "
                                   "one in the bag's order; re-record or reindex the bag")
        left, right = (self.buffer.pop(k) for k in keys)
        if not self.buffer and pair.key == next(reversed(self.plan)):
            self.close()
        return decode_frame(left, keys[0][0]), decode_frame(right, keys[1][0])


def bag_range(path: str | Path, topics: tuple[str, str], plan: dict[str, tuple[int, int]],
              recorded: dict[str, tuple[int, int]]) -> Callable[[Pair], tuple[np.ndarray, np.ndarray]]:
    """A reader of some of a bag's pairs (``plan``: ``{key: (left stamp, right stamp)}``, in order;
    ``recorded``: their frames' record times) that reads only the stretch of the bag holding them:
    what an ``infer --ray`` actor runs on its share of a bag. Returns ``load(pair)``, called in order."""
    typestore, path = require_rosbags(), Path(path)
    reader = _open(path)
    try:
        conns = [_connection(reader, path, t, IMAGE_TYPES) for t in topics]
    finally:
        reader.close()
    times = [t for k in plan for t in recorded[k]]
    return _FrameReader(path, conns, typestore, plan, topics[0], (min(times), max(times) + 1)).load


__all__ = ["BagError", "BagPairs", "CameraModel", "DEFAULT_TOLERANCE_S", "bag_pairs", "bag_range", "decode_frame",
           "is_bag", "require_rosbags"]
