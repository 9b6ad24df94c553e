"""``infer --rerun FILE.rrd``: a run as a Rerun recording (the ``rerun`` extra), on a timeline of
frames (``frame``: the pair's index) and, for a bag, of its stamps (``stamp``):

- ``world/camera``: the pinhole camera of the calibration (f, principal point, image size; x right,
  y down, z forward), where the run has one;
- ``world/camera/image``: the left view; ``world/camera/disparity`` (px, coloured 0 to the model's
  range: the colour scale), ``world/camera/risk`` (px, the expected |error|, with ``--format risk``
  or ``--max-risk``), ``world/camera/depth`` (m, with a calibration);
- ``world/points``: the point cloud coloured by the image, and ``world/points_uncertainty`` coloured
  by the depth interval's width (with ``--format interval``).

Written under a temporary name and renamed into place when the run ends: an interrupted run leaves
no recording that looks complete. ``--rerun`` alone (or ``--rerun rerun+http://HOST:PORT/proxy``)
streams to a running viewer instead, when one answers on that address (``rerun`` starts one on
localhost, port 9876).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stereorisk.camera.calibration import StereoCalibration, point_cloud
from stereorisk.colormap import risk_to_color
from stereorisk.errors import StereoRiskError
from stereorisk.io import atomic_path


VIEWER = "viewer"  # --rerun without a value: the viewer on localhost
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
CONNECT_TIMEOUT_S = 2.0


def viewer_url(target: str) -> str | None:
    """The gRPC URL ``--rerun`` streams to (None for a file target)."""
    return DEFAULT_URL if target == VIEWER else target if target.startswith("rerun+http://") else None


def check_viewer(url: str) -> None:
    """A one-line :class:`RerunError` unless something listens at ``url``'s host and port."""
    import socket
    from urllib.parse import urlparse

    where = urlparse(url.replace("rerun+http://", "http://", 1))
    try:
        with socket.create_connection((where.hostname or "127.0.0.1", where.port or 9876), timeout=CONNECT_TIMEOUT_S):
            pass
    except OSError:
        raise RerunError(f"`rerun`: no Rerun viewer answers at {where.hostname}:{where.port or 9876}; start one with "
                         "'rerun' (pip install 'stereorisk[rerun]') or pass `rerun` FILE.rrd") from None


class RerunError(StereoRiskError):
    """A Rerun recording that cannot be made; says what to install or choose."""


def require_rerun():
    """The ``rerun`` module, or a one-line :class:`RerunError` naming the extra that brings it."""
    try:
        import rerun
    except ImportError:
        raise RerunError("`rerun` needs the Rerun SDK: pip install 'stereorisk[rerun]'") from None
    return rerun


class RerunLog:
    """One run's recording: :meth:`add` a pair's maps, :meth:`close` (``ok``: rename into place)."""

    def __init__(self, target: str | Path, calibration: StereoCalibration | None, *, max_disp: float,
                 max_depth: float = 100.0, exclusive: bool = True) -> None:
        rr = self.rr = require_rerun()
        self.calib, self.max_disp, self.max_depth = calibration, max_disp, max_depth
        self.url = viewer_url(str(target))
        self.rec = rr.RecordingStream("stereorisk")
        if self.url is not None:  # stream to a running viewer
            check_viewer(self.url)
            self.path = self._tmp = None
            self.rec.connect_grpc(self.url)
        else:  # the recording goes to a temporary file that io.atomic_path renames into place
            self.path = Path(target)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._atomic = atomic_path(self.path, exclusive=exclusive)
            self._tmp = self._atomic.__enter__()
            self.rec.save(str(self._tmp))
        self._camera_logged = False
        self.frames = 0

    def _camera(self, width: int, height: int) -> None:
        if self.calib is None or self._camera_logged:
            return
        rr, c = self.rr, self.calib
        self.rec.log("world/camera", rr.Pinhole(focal_length=[c.f, c.fy or c.f], principal_point=[c.cx, c.cy],
                                                resolution=[width, height], camera_xyz=rr.ViewCoordinates.RDF),
                     static=True)
        self._camera_logged = True

    def add(self, index: int, stamp_ns: int | None, left_rgb: np.ndarray, disparity: np.ndarray,
            risk: np.ndarray | None = None, lower: np.ndarray | None = None, upper: np.ndarray | None = None) -> None:
        """One pair: the left view ``[H,W,3]`` uint8 and its maps ``[H,W]`` (px)."""
        rr, rec = self.rr, self.rec
        rec.set_time("frame", sequence=index)
        if stamp_ns is not None:
            rec.set_time("stamp", timestamp=np.datetime64(int(stamp_ns), "ns"))
        h, w = disparity.shape
        self._camera(w, h)
        rec.log("world/camera/image", rr.Image(left_rgb))
        rec.log("world/camera/disparity", rr.DepthImage(np.nan_to_num(disparity, nan=0.0), meter=1.0, colormap="turbo",
                                                         depth_range=[0.0, self.max_disp]))
        if risk is not None:
            rec.log("world/camera/risk", rr.Image(risk_to_color(risk)))
        if self.calib is not None:
            with np.errstate(all="ignore"):
                depth = self.calib.depth(disparity)
            rec.log("world/camera/depth", rr.DepthImage(np.nan_to_num(depth, nan=0.0), meter=1.0))
            width = None
            if lower is not None:
                with np.errstate(all="ignore"):
                    near, far = self.calib.depth_interval(lower, upper)
                    width = far - near
            points, colours, spread = point_cloud(self.calib, depth, left_rgb, self.max_depth, width)
            rec.log("world/points", rr.Points3D(points, colors=colours))
            if spread is not None:
                rel = np.clip(spread / np.maximum(points[:, 2], 1e-6), 0.0, 1.0)
                rec.log("world/points_uncertainty", rr.Points3D(points, colors=(np.stack([rel, 1 - rel, 0 * rel], 1) * 255)
                                                                .astype(np.uint8)))
        self.frames += 1

    def add_scored(self, index: int, name: str, left_rgb: np.ndarray, prediction: np.ndarray, truth: np.ndarray) -> None:
        """One evaluated pair (``eval --rerun``): the left view, the prediction and the ground truth
        (px, on one colour scale, 0 where there is none) and the error map |prediction - truth| (px,
        coloured as the risk is), on the ``pair`` timeline; the scene's name as a text log."""
        rr, rec = self.rr, self.rec
        rec.set_time("pair", sequence=index)
        valid = np.isfinite(truth) & (truth > 0)
        scale = [0.0, self.max_disp]
        rec.log("eval/name", rr.TextLog(str(name)[:200]))
        rec.log("eval/image", rr.Image(left_rgb))
        rec.log("eval/prediction", rr.DepthImage(np.nan_to_num(prediction, nan=0.0), meter=1.0, colormap="turbo",
                                                 depth_range=scale))
        rec.log("eval/ground_truth", rr.DepthImage(np.where(valid, truth, 0.0).astype(np.float32), meter=1.0,
                                                   colormap="turbo", depth_range=scale))
        error = np.where(valid, np.abs(prediction - truth), np.nan).astype(np.float32)
        rec.log("eval/error", rr.Image(risk_to_color(error)))
        self.frames += 1

    def close(self, ok: bool = True) -> None:
        """Flush and end the recording: renamed into place when ``ok``, else removed."""
        try:
            self.rec.flush()
            self.rec.disconnect()
        finally:
            if self._tmp is not None:
                keep = ok and self.frames
                try:  # exclusive: a recording that appeared meanwhile is a FileExistsError, never replaced
                    self._atomic.__exit__(*((None, None, None) if keep else (RuntimeError, RuntimeError("aborted"), None)))
                except FileExistsError:
                    raise RerunError(f"{self.path} appeared while the run wrote its recording; pass `force` or choose "
                                     "another `rerun`") from None


__all__ = ["DEFAULT_URL", "VIEWER", "RerunError", "RerunLog", "check_viewer", "require_rerun", "viewer_url"]
