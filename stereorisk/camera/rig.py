"""Calibrating a stereo rig from views of a chessboard or a ChArUco board (OpenCV).

The recipe is OpenCV's own (``samples/cpp/stereo_calib.cpp``) with what its users learn the hard
way made explicit:

1. Detect the board in both views of every pair: chessboard inner corners
   (``cv2.findChessboardCorners``, refined to sub-pixel accuracy with ``cv2.cornerSubPix``), or
   ChArUco corners with their ids (``cv2.aruco.CharucoDetector``; left and right keep the ids both
   saw). A pair where either view misses the board is skipped and named.
2. Calibrate each camera alone (``cv2.calibrateCamera``: K and the 5 distortion coefficients), then
   the pair with those intrinsics as the start (``cv2.stereoCalibrate``: R, T from the left to the
   right camera's frame, ``X_right = R X_left + T``).
3. Views whose reprojection error is an outlier (above :data:`OUTLIER_FACTOR` times the median
   view's and :data:`OUTLIER_FLOOR_PX`: a mis-detected board, motion blur) are dropped, named, and
   the calibration is run again without them.
4. Rectify (``cv2.stereoRectify`` with ``CALIB_ZERO_DISPARITY``, ``alpha=0``: only valid pixels in the
   rectified views, the same principal point in both so doffs = 0) and write an OpenCV YAML with the
   image size, K1 D1 K2 D2 R T and R1 R2 P1 P2 Q, the file ``--calib`` reads.

:func:`~stereorisk.camera.rigfiles.read_rig` reads such a file back and :class:`Rectifier` undistorts and rectifies raw pairs
with it (``infer --rectify``, ``doctor --rectify``): ``cv2.initUndistortRectifyMap`` once, then
``cv2.remap`` per pair.

Lengths are in the unit of the square size (metres by convention: the baseline then is too).
May import: numpy, OpenCV, ``stereorisk.io`` (the camera layer's basics).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from stereorisk.errors import StereoRiskError
from stereorisk.moved import forwarder

MIN_VIEWS = 5  # fewer pairs leave the distortion badly constrained (OpenCV's docs suggest 10-20)
OUTLIER_FACTOR, OUTLIER_FLOOR_PX = 3.0, 0.5  # a view beyond 3x the median view's RMS (and 0.5 px) is dropped
MAX_SQUARE = 1.0  # m: a larger "square" is almost surely millimetres given as metres
MIN_CORNERS = 6  # per view: fewer ChArUco corners seen by both views do not fix a pose
CHARUCO_DICTIONARIES = ("DICT_4X4_50", "DICT_4X4_100", "DICT_5X5_50", "DICT_5X5_100", "DICT_6X6_250", "DICT_ARUCO_ORIGINAL")


class RigError(StereoRiskError):
    """A board, square size or set of views a rig cannot be calibrated from (one line, says what to do)."""


@dataclass(frozen=True)
class Board:
    """A calibration board. Chessboard: ``cols`` x ``rows`` *inner corners* (OpenCV's pattern size;
    a 10 x 7 squares board is 9 x 6). ChArUco: ``cols`` x ``rows`` *squares*, ``marker`` the
    markers' side, ``dictionary`` their ArUco dictionary. ``square``: a square's side (m)."""

    cols: int
    rows: int
    square: float
    kind: str = "chessboard"
    marker: float | None = None
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.square) and 0 < self.square <= MAX_SQUARE):
            raise RigError(f"`square` {self.square:g}: a square's side must be positive and at most {MAX_SQUARE:g} m "
                           "(give it in metres, e.g. 0.025 for 25 mm)")
        least = 3 if self.kind == "charuco" else 2
        if min(self.cols, self.rows) < least or max(self.cols, self.rows) > 100:
            what = "squares" if self.kind == "charuco" else "inner corners"
            raise RigError(f"`board` {self.cols}x{self.rows}: expected {least} to 100 {what} a side")
        if self.kind == "charuco":
            if self.marker is None or not 0 < self.marker < self.square:
                raise RigError("a ChArUco board needs `marker`, the markers' side, smaller than `square`")
            if self.dictionary not in CHARUCO_DICTIONARIES:
                raise RigError(f"`dictionary` {self.dictionary}: expected one of {', '.join(CHARUCO_DICTIONARIES)}")
        elif self.kind != "chessboard":
            raise RigError(f"board kind {self.kind!r}: expected chessboard or charuco")

    def object_points(self) -> np.ndarray:
        """``[N,3]`` float32 board corners (m, board frame, z = 0): chessboard row-major as OpenCV
        orders its detections; ChArUco by corner id."""
        if self.kind == "charuco":
            return np.asarray(self._charuco().getChessboardCorners(), np.float32).reshape(-1, 3)
        grid = np.mgrid[0:self.cols, 0:self.rows].T.reshape(-1, 2)
        return np.column_stack([grid * self.square, np.zeros(len(grid))]).astype(np.float32)

    def _charuco(self):
        import cv2

        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square, self.marker, d)


def parse_board(text: str, square: float, kind: str = "chessboard", marker: float | None = None,
                dictionary: str = "DICT_5X5_100") -> Board:
    """``"9x6"`` -> :class:`Board` (a one-line :class:`RigError` for anything else)."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.isdigit() for p in parts):
        raise RigError(f"`board` {text!r}: expected COLSxROWS, e.g. 9x6 (inner corners of a chessboard)")
    return Board(int(parts[0]), int(parts[1]), float(square), kind, marker, dictionary)


def detect(gray: np.ndarray, board: Board) -> tuple[np.ndarray, np.ndarray] | None:
    """The board's corners in one view, ``(corners [N,2] float32 px, ids [N] int)``, or None where it
    is not found. Chessboard: all inner corners, sub-pixel refined; ChArUco: the corners seen."""
    import cv2

    if board.kind == "charuco":
        corners, ids, _, _ = cv2.aruco.CharucoDetector(board._charuco()).detectBoard(gray)
        if ids is None or len(ids) < MIN_CORNERS:
            return None
        return corners.reshape(-1, 2).astype(np.float32), ids.ravel().astype(int)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, (board.cols, board.rows), flags)
    if not found:
        return None
    # The refinement window: half a square at the board's smallest spacing, 2-11 px (OpenCV's
    # sample uses 11; a small board in a small image needs less, or it snaps to the next corner).
    c = corners.reshape(board.rows, board.cols, 2)
    spacing = min(np.linalg.norm(np.diff(c, axis=0), axis=-1).min(), np.linalg.norm(np.diff(c, axis=1), axis=-1).min())
    win = int(np.clip(spacing / 2 - 1, 2, 11))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    corners = cv2.cornerSubPix(gray, corners, (win, win), (-1, -1), criteria)
    return corners.reshape(-1, 2).astype(np.float32), np.arange(board.rows * board.cols)


@dataclass
class RigCalibration:
    """A calibrated and rectified stereo rig. ``size`` ``(width, height)`` px; ``K1``/``K2`` 3x3 (px),
    ``D1``/``D2`` 5 distortion coefficients (k1 k2 p1 p2 k3), ``R`` 3x3 and ``T`` 3 (m) from the left
    camera's frame to the right's; ``R1``/``R2`` the rectifying rotations, ``P1``/``P2`` 3x4 the
    rectified projections, ``Q`` 4x4 (disparity -> 3-D); ``rms`` the stereo reprojection error (px),
    ``view_errors`` each kept view's (px, left / right), ``dropped`` the views left out and why."""

    size: tuple[int, int]
    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    rms: float
    views: list[str] = field(default_factory=list)
    view_errors: list[tuple[float, float]] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)

    @property
    def baseline(self) -> float:
        """The distance between the two optical centres (m, the square's unit)."""
        return float(np.linalg.norm(self.T))

    @property
    def focal(self) -> float:
        """The rectified focal length (px)."""
        return float(self.P1[0, 0])

    def rectified(self, source: str = ""):
        """The rectified views' geometry for depth and point clouds
        (:class:`~stereorisk.camera.calibration.StereoCalibration`: f, cx, cy from P1, the baseline
        from P2's ``-f B``, doffs from the two principal points, the rig's image size)."""
        from stereorisk.camera.calibration import StereoCalibration

        return StereoCalibration(f=float(self.P1[0, 0]), fy=float(self.P1[1, 1]), cx=float(self.P1[0, 2]), cy=float(self.P1[1, 2]),
                                 baseline=float(-self.P2[0, 3] / self.P2[0, 0]), doffs=float(self.P2[0, 2] - self.P1[0, 2]),
                                 size=tuple(self.size), source=source or (self.views[0] if self.views else "the rig"))

    def rectified_offsets(self, left: list[np.ndarray], right: list[np.ndarray]) -> np.ndarray:
        """``|y_left - y_right|`` (px, rectified) of matching corners ``[N,2]`` per view: ~0 on a good rig."""
        import cv2

        out = []
        for a, b in zip(left, right):
            ya = cv2.undistortPoints(a.reshape(-1, 1, 2), self.K1, self.D1, R=self.R1, P=self.P1)[:, 0, 1]
            yb = cv2.undistortPoints(b.reshape(-1, 1, 2), self.K2, self.D2, R=self.R2, P=self.P2)[:, 0, 1]
            out.append(np.abs(ya - yb))
        return np.concatenate(out) if out else np.zeros(0)


def _matched(board: Board, a, b) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Object points and the two views' corners of the ids both views saw."""
    (ca, ia), (cb, ib) = a, b
    common = np.intersect1d(ia, ib)
    if len(common) < MIN_CORNERS:
        return None
    def pick(corners: np.ndarray, ids: np.ndarray) -> np.ndarray:
        where = {int(k): n for n, k in enumerate(ids)}
        return corners[[where[int(k)] for k in common]]

    return board.object_points()[common], pick(ca, ia), pick(cb, ib)


def calibrate_rig(views: Iterable[tuple[str, np.ndarray, np.ndarray]], board: Board, progress=None) -> RigCalibration:
    """Calibrate and rectify a rig from ``views``: ``(name, left, right)`` with ``left``/``right``
    ``[H,W]`` uint8 gray (or ``[H,W,3]`` RGB) images of ``board``, all of one size, with a ``len()``: a list, or
    :class:`~stereorisk.camera.views.CalibrationViews`, whose pairs are decoded one at a time (only
    their corners are kept). A one-line :class:`RigError` when fewer than :data:`MIN_VIEWS` pairs
    show the board in both views."""
    import cv2

    total = len(views)
    if not total:
        raise RigError("no stereo pair to calibrate from")
    size = None
    found, skipped = [], []
    for i, (name, left, right) in enumerate(views):
        size = size or (left.shape[1], left.shape[0])
        if (left.shape[1], left.shape[0]) != size or left.shape[:2] != right.shape[:2]:
            raise RigError(f"{name}: {left.shape[1]}x{left.shape[0]} and {right.shape[1]}x{right.shape[0]} px, the first "
                           f"pair {size[0]}x{size[1]}; every view must come from the rig at one resolution")
        gray = [v if v.ndim == 2 else cv2.cvtColor(v, cv2.COLOR_RGB2GRAY) for v in (left, right)]
        a, b = (detect(g, board) for g in gray)
        got = _matched(board, a, b) if a is not None and b is not None else None
        if got is None:
            skipped.append(name)
        else:
            found.append((name, *got))
        if progress:
            progress(i + 1, total)
    if len(found) < MIN_VIEWS:
        raise RigError(f"the {board.kind} {board.cols}x{board.rows} was found in both views of {len(found)} of "
                       f"{total} pair(s); {MIN_VIEWS} are needed (check `board`: a chessboard counts its inner "
                       "corners, a 10x7-square board is 9x6; show the whole board to both cameras)")
    poses = distinct_poses([f[2] for f in found])
    if poses < MIN_VIEWS:  # repeated views give a degenerate solve (a focal length of 1e10 px)
        raise RigError(f"the board was found in {len(found)} pair(s) but in only {poses} distinct pose(s) ({MIN_VIEWS} "
                       "are needed): move and tilt the board between views (nearer and farther, turned left/right "
                       "and up/down)")
    rig = _solve(found, size)
    limit = max(OUTLIER_FACTOR * float(np.median([max(e) for e in rig.view_errors])), OUTLIER_FLOOR_PX)
    bad = [i for i, e in enumerate(rig.view_errors) if max(e) > limit]
    if bad and len(found) - len(bad) >= MIN_VIEWS:
        dropped = [f"{found[i][0]} ({max(rig.view_errors[i]):.2f} px > {limit:.2f})" for i in bad]
        rig = _solve([v for i, v in enumerate(found) if i not in bad], size)
        rig.dropped = dropped
    rig.dropped = [f"{n} (board not found in both views)" for n in skipped] + rig.dropped
    try:
        check_rig(rig, "the calibration")
    except RigError as exc:
        raise RigError(f"{exc}: the views do not determine the rig; use more views with the board tilted and at "
                       "several distances") from None
    return rig


def _solve(found: list, size: tuple[int, int]) -> RigCalibration:
    import cv2

    names = [f[0] for f in found]
    obj = [f[1].reshape(-1, 1, 3) for f in found]
    left = [f[2].reshape(-1, 1, 2) for f in found]
    right = [f[3].reshape(-1, 1, 2) for f in found]
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-6)
    _, k1, d1, _, _ = cv2.calibrateCamera(obj, left, size, None, None, criteria=criteria)
    _, k2, d2, _, _ = cv2.calibrateCamera(obj, right, size, None, None, criteria=criteria)
    # from each camera's own intrinsics, refined together with R, T (OpenCV's stereo_calib sample)
    rms, k1, d1, k2, d2, r, t, _, _, _, _, per_view = cv2.stereoCalibrateExtended(
        obj, left, right, k1, d1, k2, d2, size, np.eye(3), np.zeros((3, 1)), flags=cv2.CALIB_USE_INTRINSIC_GUESS,
        criteria=criteria)
    r1, r2, p1, p2, q, _, _ = cv2.stereoRectify(k1, d1, k2, d2, size, r, t, flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    values = [np.asarray(v, np.float64) for v in (k1, d1.ravel()[:5], k2, d2.ravel()[:5], r, t.ravel(), r1, r2, p1, p2, q)]
    if not all(np.isfinite(v).all() for v in values) or not math.isfinite(rms):
        raise RigError("the calibration did not converge (non-finite values); use more views, with the board tilted "
                       "and at several distances")
    return RigCalibration(size, *values, rms=float(rms), views=names,
                          view_errors=[(float(a), float(b)) for a, b in np.asarray(per_view).reshape(-1, 2)])


MAX_ROTATION_ERROR = 1e-3  # |R^T R - I|: a rotation matrix written to 6+ digits


def check_rig(rig: RigCalibration, source: str) -> None:
    """Hold a rig to the checks ``--calib`` applies (a one-line :class:`RigError` for the first that
    fails): every value finite; each camera's focal lengths 1-1e6 px and its principal point near the
    image; ``R``, ``R1``, ``R2`` rotations; a rectification that is not singular (``P1``/``P2`` with a
    focal length) whose geometry passes :class:`~stereorisk.camera.calibration.StereoCalibration`'s
    checks (focal, baseline 0.1 mm-100 m, principal point, doffs)."""
    from stereorisk.camera.calibration import CalibrationError

    w, h = rig.size
    for name in ("K1", "D1", "K2", "D2", "R", "T", "R1", "R2", "P1", "P2", "Q"):
        if not np.isfinite(np.asarray(getattr(rig, name), np.float64)).all():
            raise RigError(f"{source}: {name} holds values that are not finite; not a calibrated rig")
    for name in ("K1", "K2"):
        k = getattr(rig, name)
        if not (1.0 <= k[0, 0] <= 1e6 and 1.0 <= k[1, 1] <= 1e6):
            raise RigError(f"{source}: {name}'s focal lengths {k[0, 0]:g}, {k[1, 1]:g} px are not a camera's "
                           "(expected 1 to 1e6 px)")
        if not (-w <= k[0, 2] <= 2 * w and -h <= k[1, 2] <= 2 * h):
            raise RigError(f"{source}: {name}'s principal point ({k[0, 2]:g}, {k[1, 2]:g}) px lies far off a {w}x{h} image")
    for name in ("R", "R1", "R2"):
        r = np.asarray(getattr(rig, name), np.float64)
        if np.abs(r.T @ r - np.eye(3)).max() > MAX_ROTATION_ERROR or np.linalg.det(r) <= 0:
            raise RigError(f"{source}: {name} is not a rotation matrix (orthonormal, determinant +1)")
    if not (1.0 <= rig.P1[0, 0] <= 1e6 and 1.0 <= rig.P2[0, 0] <= 1e6):
        raise RigError(f"{source}: P1 / P2 have focal lengths {rig.P1[0, 0]:g} / {rig.P2[0, 0]:g} px: a singular "
                       "rectification; not a rectified rig")
    try:
        rig.rectified(source)
    except CalibrationError as exc:
        raise RigError(str(exc)) from None


MIN_POSE_CHANGE_PX = 2.0  # board corners that moved less than this (mean, px) between two views: one pose


def distinct_poses(corners: list[np.ndarray]) -> int:
    """How many of the views' board corners (``[N,2]`` px each, one camera) show a pose of their own:
    a view whose corners lie within :data:`MIN_POSE_CHANGE_PX` (mean) of an earlier view's repeats it."""
    kept: list[np.ndarray] = []
    for c in corners:
        c = np.asarray(c, np.float64).reshape(-1, 2)
        if all(k.shape != c.shape or np.linalg.norm(k - c, axis=1).mean() > MIN_POSE_CHANGE_PX for k in kept):
            kept.append(c)
    return len(kept)


def rig_yaml(rig: RigCalibration) -> str:
    """The rig as OpenCV YAML text (``cv2.FileStorage``): ``image_width``, ``image_height``, K1 D1 K2
    D2 R T, R1 R2 P1 P2 Q and ``rms``, which :func:`~stereorisk.camera.calibration.read_opencv`
    reads back (``--calib``)."""
    import cv2

    fs = cv2.FileStorage("rig.yaml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    fs.write("image_width", int(rig.size[0]))
    fs.write("image_height", int(rig.size[1]))
    for name in ("K1", "D1", "K2", "D2", "R", "T", "R1", "R2", "P1", "P2", "Q"):
        value = getattr(rig, name)
        fs.write(name, value.reshape(1, -1) if value.ndim == 1 else value)
    fs.write("rms", float(rig.rms))
    fs.write("baseline", rig.baseline)
    return fs.releaseAndGetString()


def write_rig(path: Path, rig: RigCalibration, exclusive: bool = True) -> Path:
    """Write :func:`rig_yaml` at ``path`` atomically (``exclusive``: never over an existing file)."""
    from stereorisk.io import atomic_path

    with atomic_path(path, exclusive=exclusive) as tmp:
        tmp.write_text(rig_yaml(rig))
    return path


class Rectifier:
    """Undistort and rectify raw pairs of a rig (``[H,W]`` or ``[H,W,3]`` uint8, the rig's image size):
    the maps are computed once (``cv2.initUndistortRectifyMap``), each pair is ``cv2.remap``-ed
    (bilinear; pixels that fall outside the raw view are black). The rectified views have the rig's
    size, the principal point and focal length of ``P1``/``P2``."""

    def __init__(self, rig: RigCalibration, source: str = "") -> None:
        self.rig, self.source = rig, source or (rig.views[0] if rig.views else "the rig")
        self._maps: list | None = None

    @property
    def maps(self) -> list:
        """The two views' remap tables (8 bytes a pixel each), built on first use: only once a pair of
        the rig's size has come (a rig file's declared size is never allocated before it is compared)."""
        if self._maps is None:
            import cv2

            rig = self.rig
            self._maps = [cv2.initUndistortRectifyMap(k, d, r, p, rig.size, cv2.CV_32FC1)
                          for k, d, r, p in ((rig.K1, rig.D1, rig.R1, rig.P1), (rig.K2, rig.D2, rig.R2, rig.P2))]
        return self._maps

    def check_size(self, width: int, height: int, what: str = "the pair") -> None:
        """A :class:`RigError` when ``what`` is not of the rig's image size."""
        if (width, height) != tuple(self.rig.size):
            raise RigError(f"{self.source} is for {self.rig.size[0]}x{self.rig.size[1]} images and {what} is "
                           f"{width}x{height}; rectify the views the rig was calibrated at")

    def __call__(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import cv2

        self.check_size(left.shape[1], left.shape[0], "the left view")
        self.check_size(right.shape[1], right.shape[0], "the right view")
        return tuple(cv2.remap(im, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
                     for im, (mx, my) in zip((left, right), self.maps))

    def sample(self, sample: dict) -> dict:
        """A dataset sample (``left``/``right`` ``[H,W,3]`` uint8 raw views) with both views rectified;
        its ground truth is taken as it is: it must already be in the rectified left view's frame (as
        a laser scan projected through ``P1``), since a raw view's disparity is not defined."""
        left, right = self(sample["left"], sample["right"])
        return {**sample, "left": left, "right": right}


# read_rig and the other rig-file readers moved to stereorisk.camera.rigfiles (this path: one release)
__getattr__ = forwarder(__name__)
