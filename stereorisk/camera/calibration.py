"""Stereo calibration files -> depth and point clouds.

A rectified pair needs four numbers to turn disparity into geometry: the focal length ``f`` (px),
the baseline ``B`` (m), the principal point ``(cx, cy)`` of the left camera (px) and ``doffs``, the
difference of the two cameras' principal points ``cx_right - cx_left`` (px; 0 when rectified to a
shared principal point, as KITTI and OpenCV's ``CALIB_ZERO_DISPARITY`` do). Then

    Z = f * B / (d + doffs)                          [m; d in px at the calibration's resolution]
    X = (u - cx) * Z / f,  Y = (v - cy) * Z / fy     [m; camera frame: x right, y down, z forward]

Readers (each refuses a file that is not what it claims, with a one-line :class:`CalibrationError`):

- KITTI ``calib_cam_to_cam.txt`` (``P_rect_02`` / ``P_rect_03``) and the stereo benchmarks'
  per-frame ``calib/NNNNNN.txt`` (``P2`` / ``P3``): ``B = (P2[0,3] - P3[0,3]) / f``.
- Middlebury ``calib.txt``: ``cam0=[f 0 cx; 0 f cy; 0 0 1]``, ``cam1``, ``doffs``, ``baseline`` (mm).
- OpenCV stereo calibration (``cv2.FileStorage`` YAML / XML) with ``Q`` (from ``cv2.stereoRectify``)
  or ``P1`` and ``P2``.
- ROS ``sensor_msgs/CameraInfo`` YAML of both cameras, ``left.yaml,right.yaml`` (``projection_matrix``
  or ``P``: the right one's ``P[0,3] = -f * B``, doffs from the two ``P[0,2]``), as
  ``camera_calibration`` writes them. The right camera's file alone is refused: it cannot give the
  left camera's principal point, so doffs would be a guess.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stereorisk.errors import StereoRiskError
from stereorisk.io import checked_file
from stereorisk.errors import one_line

MAX_CALIB_BYTES = 1 << 20  # calibration files are a few kB


class CalibrationError(StereoRiskError):
    """A calibration file that cannot be read or does not describe a rectified stereo pair."""


MAX_PRINCIPAL_PX = 100_000  # bound on cx, cy, doffs when a file gives no image size


@dataclass(frozen=True)
class StereoCalibration:
    """A rectified pair's geometry: ``f``/``fy`` (px), ``cx``/``cy`` (px) of the left camera,
    ``baseline`` (m), ``doffs`` (px, ``cx_right - cx_left``); ``size`` ``(width, height)`` px when the
    file states the image size it was made for."""

    f: float
    cx: float
    cy: float
    baseline: float
    doffs: float = 0.0
    fy: float | None = None
    size: tuple[int, int] | None = None
    source: str = ""

    def __post_init__(self) -> None:
        for name in ("f", "cx", "cy", "baseline", "doffs"):
            if not math.isfinite(getattr(self, name)):
                raise CalibrationError(f"{self.source}: {name} is {getattr(self, name)}, not a finite number")
        if not 1.0 <= self.f <= 1e6 or (self.fy is not None and not 1.0 <= self.fy <= 1e6):
            raise CalibrationError(f"{self.source}: focal length {self.f:g} px is not a camera's (expected 1 to 1e6 px)")
        if not 1e-4 <= self.baseline <= 100.0:
            raise CalibrationError(f"{self.source}: baseline {self.baseline:g} m is not a stereo rig's (expected 0.1 mm "
                                   "to 100 m); is the right camera's matrix the left one's, or are the cameras swapped?")
        # The principal point lies on or near the image, and doffs (cx_right - cx_left) is at most
        # an image width: beyond that every point is at infinity or behind the camera (an empty
        # or absurd cloud). Without the image size, 1e5 px bounds both (no sensor is that wide).
        w, h = self.size if self.size is not None else (MAX_PRINCIPAL_PX, MAX_PRINCIPAL_PX)
        if self.size is not None and min(self.size) < 1:
            raise CalibrationError(f"{self.source}: image size {w}x{h} px is not a camera's")
        if not (-w <= self.cx <= 2 * w and -h <= self.cy <= 2 * h):
            raise CalibrationError(f"{self.source}: principal point ({self.cx:g}, {self.cy:g}) px lies far off a "
                                   f"{w}x{h} image; check cx/cy (in px of this resolution)")
        if not -w / 2 <= self.doffs <= w:
            raise CalibrationError(f"{self.source}: doffs {self.doffs:g} px (cx_right - cx_left) is outside "
                                   f"[{-w / 2:g}, {w:g}] for a {w} px wide image: no disparity would give a positive depth")

    def check_size(self, width: int, height: int, what: str = "the pair") -> None:
        """A :class:`CalibrationError` when the file names another image size than ``what``'s."""
        if self.size is not None and tuple(self.size) != (width, height):
            raise CalibrationError(f"{self.source} is for {self.size[0]}x{self.size[1]} images and {what} is "
                                   f"{width}x{height}; pass the calibration of this resolution")

    def depth(self, disp: np.ndarray) -> np.ndarray:
        """Depth ``[H,W]`` float32 in metres from disparity ``[H,W]`` (px); NaN where there is none
        (non-finite disparity, or ``d + doffs <= 0``: at or beyond infinity)."""
        d = disp.astype(np.float64) + self.doffs
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(np.isfinite(d) & (d > 0), self.f * self.baseline / d, np.nan)
        return z.astype(np.float32)

    def depth_interval(self, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(near, far)`` ``[H,W]`` float32 m of a disparity interval ``lower`` .. ``upper`` ``[H,W]``
        (px): the near end from the disparity's upper end, the far end from its lower end (NaN where
        that reaches infinity: no finite far bound)."""
        return self.depth(upper), self.depth(lower)

    def points(self, depth: np.ndarray) -> np.ndarray:
        """``[H,W,3]`` float32 camera-frame points (m) of a depth map ``[H,W]`` (m)."""
        h, w = depth.shape
        u = np.arange(w, dtype=np.float64)[None, :]
        v = np.arange(h, dtype=np.float64)[:, None]
        z = depth.astype(np.float64)
        x = (u - self.cx) * z / self.f
        y = (v - self.cy) * z / (self.fy or self.f)
        return np.stack(np.broadcast_arrays(x, y, z), axis=-1).astype(np.float32)


def _numbers(text: str, where: str, count: int) -> np.ndarray:
    try:
        values = np.array([float(t) for t in re.split(r"[\s,;\[\]]+", text.strip()) if t], dtype=np.float64)
    except ValueError:
        raise CalibrationError(f"{where}: expected {count} numbers, got {text.strip()[:60]!r}") from None
    if values.size != count or not np.isfinite(values).all():
        raise CalibrationError(f"{where}: expected {count} finite numbers, got {values.size}")
    return values


def _key_values(path: Path, sep: str) -> dict[str, str]:
    out = {}
    for line in path.read_text(errors="replace").splitlines():
        if sep in line:
            key, value = line.split(sep, 1)
            out[key.strip()] = value.strip()
    return out


def read_kitti(path: Path) -> StereoCalibration:
    """KITTI ``calib_cam_to_cam.txt`` (``P_rect_02``/``P_rect_03``, ``S_rect_02`` the size) or a
    stereo benchmark ``calib/NNNNNN.txt`` (``P2``/``P3``); the pair is the colour cameras 2 and 3."""
    kv = _key_values(path, ":")
    keys = next(((a, b) for a, b in (("P_rect_02", "P_rect_03"), ("P2", "P3")) if a in kv and b in kv), None)
    if keys is None:
        raise CalibrationError(f"{path}: no P_rect_02/P_rect_03 (or P2/P3) lines; not a KITTI calibration file")
    p2, p3 = (_numbers(kv[k], f"{path}: {k}", 12).reshape(3, 4) for k in keys)
    size = None
    if "S_rect_02" in kv:
        w, h = _numbers(kv["S_rect_02"], f"{path}: S_rect_02", 2)
        size = (int(round(w)), int(round(h)))
    f = p2[0, 0]
    return StereoCalibration(f=f, fy=p2[1, 1], cx=p2[0, 2], cy=p2[1, 2], baseline=(p2[0, 3] - p3[0, 3]) / f,
                             doffs=p3[0, 2] - p2[0, 2], size=size, source=str(path))


def read_middlebury(path: Path) -> StereoCalibration:
    """Middlebury ``calib.txt``: ``cam0``/``cam1`` intrinsics, ``doffs`` (px), ``baseline`` (mm),
    ``width``/``height``."""
    kv = _key_values(path, "=")
    missing = [k for k in ("cam0", "cam1", "baseline") if k not in kv]
    if missing:
        raise CalibrationError(f"{path}: no {missing[0]}= line; not a Middlebury calib.txt")
    k0, k1 = (_numbers(kv[k], f"{path}: {k}", 9).reshape(3, 3) for k in ("cam0", "cam1"))
    # rectified views share focal lengths and the principal point's row (cx may differ: doffs)
    if not np.allclose([k1[0, 0], k1[1, 1], k1[1, 2]], [k0[0, 0], k0[1, 1], k0[1, 2]], rtol=1e-3, atol=0.5):
        raise CalibrationError(f"{path}: cam1 has another focal length or principal row than cam0 (f {k0[0, 0]:g} vs "
                               f"{k1[0, 0]:g}, cy {k0[1, 2]:g} vs {k1[1, 2]:g}); a rectified pair's cameras share them")
    baseline_mm = float(_numbers(kv["baseline"], f"{path}: baseline", 1)[0])
    doffs = float(_numbers(kv["doffs"], f"{path}: doffs", 1)[0]) if "doffs" in kv else k1[0, 2] - k0[0, 2]
    size = None
    if "width" in kv and "height" in kv:
        size = (int(_numbers(kv["width"], f"{path}: width", 1)[0]), int(_numbers(kv["height"], f"{path}: height", 1)[0]))
    return StereoCalibration(f=k0[0, 0], fy=k0[1, 1], cx=k0[0, 2], cy=k0[1, 2], baseline=baseline_mm / 1000.0,
                             doffs=doffs, size=size, source=str(path))


MAX_NESTING = 16  # a stereo calibration nests 2-3 levels; OpenCV's parsers recurse per level
MAX_YAML_NODES = 20_000  # scalars, lists and maps: a camchain of two cameras holds ~100


def check_yaml_events(path: Path, text: str) -> None:
    """Refuse, before PyYAML builds anything, a document with any anchor or alias (whatever its
    name: PyYAML's anchors may start with ``-`` and most other characters, so a text filter misses
    some, and 1 KB of nested aliases expands to 10^9 values), more than :data:`MAX_YAML_NODES`
    nodes or nesting deeper than :data:`MAX_NESTING`: from the parser's event stream, which
    expands nothing."""
    import yaml

    nodes = depth = 0
    try:
        for event in yaml.parse(text, Loader=yaml.SafeLoader):
            if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None) is not None:
                raise CalibrationError(f"{path}: holds YAML anchors or aliases (&name / *name); write the values out")
            if isinstance(event, (yaml.ScalarEvent, yaml.SequenceStartEvent, yaml.MappingStartEvent)):
                nodes += 1
                if nodes > MAX_YAML_NODES:
                    raise CalibrationError(f"{path}: more than {MAX_YAML_NODES:,} YAML values; not a calibration file")
            if isinstance(event, (yaml.SequenceStartEvent, yaml.MappingStartEvent)):
                depth += 1
                if depth > MAX_NESTING:
                    raise CalibrationError(f"{path}: nested deeper than {MAX_NESTING} levels; not a calibration file")
            elif isinstance(event, (yaml.SequenceEndEvent, yaml.MappingEndEvent)):
                depth -= 1
    except yaml.YAMLError as exc:
        raise CalibrationError(f"{path}: not valid YAML ({one_line(exc, 100)})") from None


def check_opencv_text(path: Path, text: str) -> None:
    """Refuse what OpenCV's YAML/XML parsers would expand or recurse on before they see it: XML
    entities and DOCTYPEs (entity bombs), YAML anchors and aliases, nesting deeper than
    :data:`MAX_NESTING` (indentation, brackets or XML tags)."""
    if re.search(r"<!(ENTITY|DOCTYPE)", text, flags=re.I):
        raise CalibrationError(f"{path}: holds XML entity or DOCTYPE declarations, which a calibration file never needs")
    if re.search(r"(^|[\s:\[{,-])[&*][^\s,\]}]", text, flags=re.M):  # any anchor name, not only word characters
        raise CalibrationError(f"{path}: holds YAML anchors or aliases (&name / *name); write the values out")
    depth = deepest = 0
    for token in re.finditer(r"[\[{]|[\]}]|<[A-Za-z_][^>]*?(?<!/)>|</[^>]*>", text):
        t = token.group()
        depth += 1 if t in "[{" or (t.startswith("<") and not t.startswith("</")) else -1
        deepest = max(deepest, depth)
    indents = [len(line) - len(line.lstrip(" ")) for line in text.splitlines() if line.strip()]
    if deepest > MAX_NESTING or (indents and max(indents) > 2 * MAX_NESTING * 4):
        raise CalibrationError(f"{path}: nested deeper than {MAX_NESTING} levels; not a calibration file")


def opencv_storage(path: Path):
    import cv2

    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError, ValueError) as exc:  # some syntax errors surface as SystemError
        raise CalibrationError(f"{path}: OpenCV cannot parse it ({one_line(exc, 100, last=True)})") from None
    if not fs.isOpened():
        raise CalibrationError(f"{path}: OpenCV cannot open it as YAML or XML")
    return fs


def opencv_matrix(node, rows: int, cols: int, where: str) -> np.ndarray | None:
    """A ``rows x cols`` matrix from an OpenCV ``!!opencv-matrix`` node, a ``{rows, cols, data}`` map
    (ROS) or a flat list; None when the node is empty."""
    if node.empty():
        return None
    if node.isMap():
        data = node.getNode("data")
        if data.empty():
            m = node.mat()
            return None if m is None else np.asarray(m, np.float64).reshape(rows, cols)
        node = data
    if node.isSeq():
        values = np.array([node.at(i).real() for i in range(node.size())], np.float64)
    else:
        m = node.mat()
        values = np.asarray(m, np.float64).ravel() if m is not None else np.array([])
    if values.size != rows * cols or not np.isfinite(values).all():
        raise CalibrationError(f"{where}: expected a {rows}x{cols} matrix of finite numbers, got {values.size} values")
    return values.reshape(rows, cols)


DISTORTION_SIZES = (4, 5, 8, 12, 14)  # the coefficient counts OpenCV's camera models take


def read_opencv_nodes(path: Path, what: str, matrices: dict[str, tuple[int, int]], distortions: tuple[str, ...] = (),
                      text: str | None = None) -> tuple[tuple[int, int] | None, dict[str, np.ndarray | None]]:
    """``(size, values)`` of the nodes of one OpenCV YAML / XML file, checked (:func:`check_opencv_text`
    first, on ``text`` if the caller read it already): ``matrices`` maps a node name (``"a|b"``: the
    first of those present, stored as ``a``) to its ``(rows, cols)``; each of ``distortions`` is a
    vector of :data:`DISTORTION_SIZES` finite coefficients. Absent nodes are None. ``size``: ``(width,
    height)`` px from ``image_width``/``image_height`` (or ``width``/``height``), None without. A
    node of another type is a one-line :class:`CalibrationError` saying the file is not a ``what``."""
    import cv2

    check_opencv_text(path, path.read_text(errors="replace") if text is None else text)
    fs = opencv_storage(path)
    try:
        size = None
        for wk, hk in (("image_width", "image_height"), ("width", "height")):
            if size is None and not fs.getNode(wk).empty() and not fs.getNode(hk).empty():
                size = (int(fs.getNode(wk).real()), int(fs.getNode(hk).real()))
        values: dict[str, np.ndarray | None] = {}
        for spec, (rows, cols) in matrices.items():
            names = spec.split("|")
            node = next((fs.getNode(n) for n in names if not fs.getNode(n).empty()), fs.getNode(names[0]))
            values[names[0]] = opencv_matrix(node, rows, cols, f"{path}: {names[0]}")
        for name in distortions:
            node = fs.getNode(name)
            m = None if node.empty() else node.mat()
            d = None if m is None else np.asarray(m, np.float64).ravel()
            if d is not None and (d.size not in DISTORTION_SIZES or not np.isfinite(d).all()):
                raise CalibrationError(f"{path}: {name} is not {', '.join(map(str, DISTORTION_SIZES))} finite distortion coefficients")
            values[name] = d
    except (cv2.error, SystemError, ValueError, TypeError, OverflowError) as exc:  # a node of another type
        if isinstance(exc, CalibrationError):
            raise
        raise CalibrationError(f"{path}: not a {what} OpenCV can read ({one_line(exc, 100, last=True)})") from None
    finally:
        fs.release()
    return size, values


def read_opencv(path: Path) -> StereoCalibration:
    """OpenCV stereo calibration (YAML / XML): ``Q`` (``cv2.stereoRectify``), or ``P1`` and ``P2``;
    (a ROS CameraInfo YAML, ``projection_matrix``/``P``, is refused alone: see :func:`read_ros_pair`)."""
    size, got = read_opencv_nodes(path, "stereo calibration", {"Q": (4, 4), "P1": (3, 4), "P2": (3, 4), "projection_matrix|P": (3, 4)})
    q, p1, p2, ros = got["Q"], got["P1"], got["P2"], got["projection_matrix"]
    if q is not None:
        # Q = [[1,0,0,-cx],[0,1,0,-cy],[0,0,0,f],[0,0,-1/Tx,(cx-cx')/Tx]] with Tx = -B
        if q[3, 2] == 0:
            raise CalibrationError(f"{path}: Q[3,2] is 0 (no baseline); not a stereo Q matrix")
        return StereoCalibration(f=q[2, 3], cx=-q[0, 3], cy=-q[1, 3], baseline=1.0 / q[3, 2], doffs=q[3, 3] / q[3, 2],
                                 size=size, source=str(path))
    if p1 is not None and p2 is not None:
        return StereoCalibration(f=p1[0, 0], fy=p1[1, 1], cx=p1[0, 2], cy=p1[1, 2], baseline=-p2[0, 3] / p2[0, 0],
                                 doffs=p2[0, 2] - p1[0, 2], size=size, source=str(path))
    if ros is not None:
        if ros[0, 3] == 0:
            raise CalibrationError(f"{path}: its projection matrix has P[0,3] = 0, the left camera's; pass the right "
                                   "camera's CameraInfo (its P[0,3] = -f * baseline)")
        # its P holds the right camera's cx only: doffs = cx_right - cx_left is unknown, and a wrong one
        # is a wrong depth everywhere (doffs 0 put Middlebury's Motorcycle at 4.73 m instead of 2.68)
        raise CalibrationError(f"{path}: a right camera's CameraInfo alone does not say the left camera's cx (doffs = "
                               "cx_right - cx_left); pass both cameras' files: `calib` left.yaml,right.yaml")
    raise CalibrationError(f"{path}: no Q, P1/P2 or projection_matrix; not an OpenCV stereo or ROS CameraInfo file")


def _ros_projection(path: Path) -> tuple[np.ndarray, tuple[int, int] | None]:
    """A ROS CameraInfo YAML's projection matrix (3x4) and image size."""
    size, got = read_opencv_nodes(path, "CameraInfo", {"projection_matrix|P": (3, 4)})
    if got["projection_matrix"] is None:
        raise CalibrationError(f"{path}: no projection_matrix (or P); not a ROS CameraInfo file")
    return got["projection_matrix"], size


def read_ros_pair(left: Path, right: Path) -> StereoCalibration:
    """The two cameras' ROS CameraInfo files of a rectified pair: f, cx, cy from the left projection
    matrix (``P[0,3] = 0``), the baseline from the right one's ``P[0,3] = -f B``, doffs from the
    two ``P[0,2]`` (``cx_right - cx_left``)."""
    (pl, size_l), (pr, size_r) = _ros_projection(left), _ros_projection(right)
    return ros_pair_calibration(pl, size_l, pr, size_r, str(left), str(right))


def ros_pair_calibration(pl: np.ndarray, size_l, pr: np.ndarray, size_r, left: str, right: str) -> StereoCalibration:
    """A rectified pair's calibration from its two ROS ``CameraInfo`` projection matrices (3x4 px)
    and image sizes ``(width, height)``, as files (:func:`read_ros_pair`) or a bag's topics name them
    (``left``, ``right``); the same checks either way."""
    if pl[0, 3] != 0:
        raise CalibrationError(f"{left}: P[0,3] = {pl[0, 3]:g}, not the left camera's (0); pass left.yaml,right.yaml in that order")
    if size_l != size_r:
        raise CalibrationError(f"{left} and {right} name different image sizes; pass the two files of one calibration")
    if not math.isclose(pl[0, 0], pr[0, 0], rel_tol=1e-6):
        raise CalibrationError(f"{left} and {right} have different rectified focal lengths ({pl[0, 0]:g}, {pr[0, 0]:g} px); "
                               "pass the two files of one stereo calibration")
    return StereoCalibration(f=pl[0, 0], fy=pl[1, 1], cx=pl[0, 2], cy=pl[1, 2], baseline=-pr[0, 3] / pr[0, 0],
                             doffs=pr[0, 2] - pl[0, 2], size=size_l, source=f"{left},{right}")


def is_kalibr(text: str) -> bool:
    """Kalibr's camchain.yaml: ``cam0:`` / ``cam1:`` with ``T_cn_cnm1``, the transform between them."""
    return "T_cn_cnm1" in text and "cam0:" in text


def is_zed(text: str) -> bool:
    """A ZED ``SN*.conf``: INI sections ``[LEFT_CAM_HD]`` ... and ``[STEREO]``."""
    return "[STEREO]" in text and "[LEFT_CAM_" in text


def read_calibration(path: str | Path) -> StereoCalibration:
    """Read any supported calibration file (see the module docstring), chosen by its content.
    Arithmetic on the file's numbers raises no numpy warnings: an overflow gives a non-finite
    value, refused in one line by :class:`StereoCalibration`."""
    with np.errstate(all="ignore"):
        return _read_calibration(path)


def _read_calibration(path: str | Path) -> StereoCalibration:
    parts = str(path).split(",")
    if len(parts) == 2 and not Path(path).exists():  # left.yaml,right.yaml: both cameras' CameraInfo
        left, right = (checked_file(p, MAX_CALIB_BYTES, CalibrationError, "calibration file", "any calibration file")
                       for p in parts)
        return read_ros_pair(left, right)
    path = checked_file(path, MAX_CALIB_BYTES, CalibrationError, "calibration file", "any calibration file")
    head = path.read_bytes()[:4096]
    if b"\0" in head:
        raise CalibrationError(f"{path}: a binary file, not a calibration text file")
    text = head.decode("utf-8", "replace")
    whole = path.read_text(errors="replace")  # at most MAX_CALIB_BYTES (checked_file)
    if is_zed(whole):  # ZED SN*.conf: the raw cameras too
        raise CalibrationError(f"{path} is a ZED factory calibration of the raw cameras: pass it as `rectify` {path.name} for "
                               "raw frames; for the ZED SDK's rectified images pass their rectified calibration (e.g. the "
                               "ROS wrapper's CameraInfo files as `calib` left.yaml,right.yaml)")
    if is_kalibr(whole):  # Kalibr: the raw cameras, not a rectified pair
        raise CalibrationError(f"{path} is a Kalibr camchain: it describes the raw cameras; pass it as `rectify` {path.name} "
                               "(depth then comes from the rectified views)")
    if path.suffix.lower() in (".yaml", ".yml", ".xml") or text.lstrip().startswith(("%YAML", "<?xml")):
        return read_opencv(path)
    if re.search(r"^\s*cam0\s*=", text, flags=re.M):
        return read_middlebury(path)
    if re.search(r"^\s*(P_rect_02|P2)\s*:", text, flags=re.M):
        return read_kitti(path)
    raise CalibrationError(f"{path}: not a KITTI, Middlebury, OpenCV or ROS calibration file")


def write_ply(path: Path, points: np.ndarray, colors: np.ndarray, uncertainty: np.ndarray | None = None) -> None:
    """Binary little-endian PLY of ``points`` ``[N,3]`` float32 (m) with ``colors`` ``[N,3]`` uint8 RGB
    and, where given, a float ``uncertainty`` ``[N]`` per point (m: the width of its depth interval)."""
    n = len(points)
    extra = "property float uncertainty\n" if uncertainty is not None else ""
    header = ("ply\nformat binary_little_endian 1.0\ncomment stereorisk point cloud, metres, camera frame "
              "(x right, y down, z forward)\n"
              f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
              f"property uchar red\nproperty uchar green\nproperty uchar blue\n{extra}end_header\n").encode("ascii")
    fields = [("p", "<f4", (3,)), ("c", "u1", (3,))] + ([("u", "<f4")] if uncertainty is not None else [])
    rec = np.empty(n, dtype=fields)
    rec["p"], rec["c"] = points, colors
    if uncertainty is not None:
        rec["u"] = uncertainty
    with open(path, "wb") as f:
        f.write(header)
        f.write(rec.tobytes())


def point_cloud(calib: StereoCalibration, depth: np.ndarray, rgb: np.ndarray, max_depth: float,
                uncertainty: np.ndarray | None = None,
                max_uncertainty: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``(points [N,3] float32 m, colors [N,3] uint8, uncertainty [N] m or None)`` of the pixels with
    a finite depth of at most ``max_depth`` m (invalid and far points dropped). With ``uncertainty``
    ``[H,W]`` (m, the depth interval's width): points without a finite one (an interval reaching
    infinity) are dropped too, and with ``max_uncertainty`` those wider than it times their depth
    (flying pixels at depth edges, phantom points)."""
    keep = np.isfinite(depth) & (depth > 0) & (depth <= max_depth)
    if uncertainty is not None:
        keep &= np.isfinite(uncertainty)
        if max_uncertainty is not None:
            with np.errstate(invalid="ignore"):
                keep &= uncertainty <= max_uncertainty * depth
    width = None if uncertainty is None else uncertainty[keep].astype(np.float32)
    return calib.points(depth)[keep], rgb[keep], width
