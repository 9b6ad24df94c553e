"""Reading rig files: stereorisk calibrate's OpenCV YAML (or any OpenCV YAML/XML with K1 D1 K2 D2
R1 R2 P1 P2 Q), Kalibr's ``camchain.yaml`` and a ZED camera's ``SN*.conf``, each held to the checks
``--calib`` applies (:func:`~stereorisk.camera.rig.check_rig`), one line naming what is wrong.

Untrusted files: size-capped, no YAML anchors or aliases, every number finite and in range, the
declared image size within the pixel cap before any map is built.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stereorisk.camera.rig import RigCalibration, RigError, check_rig


RIG_FIELDS = ("K1", "D1", "K2", "D2", "R1", "R2", "P1", "P2", "Q")


def check_rig_size(path: Path, size: tuple[int, int]) -> None:
    """A :class:`RigError` for a declared image size above the pixel cap every image is held to
    (:data:`~stereorisk.io.MAX_IMAGE_PIXELS`): the rectifier's maps would be 16 bytes a pixel."""
    from stereorisk.io import MAX_IMAGE_PIXELS

    if len(size) == 2 and size[0] * size[1] > MAX_IMAGE_PIXELS:
        raise RigError(f"{path}: declares {size[0]}x{size[1]} images, larger than the {MAX_IMAGE_PIXELS / 1e6:.0f} MP "
                       "limit every image is held to; not a rig of a real camera")


def read_rig(path: str | Path, size: tuple[int, int] | None = None) -> RigCalibration:
    """A rig file as :func:`~stereorisk.camera.rig.write_rig` writes it (or any OpenCV YAML/XML holding ``image_width``,
    ``image_height`` and K1 D1 K2 D2 R1 R2 P1 P2 Q, e.g. from ``cv2.stereoRectify``), Kalibr's
    ``camchain.yaml`` (:func:`read_kalibr`) or a ZED camera's ``SN*.conf`` (:func:`read_zed`, at
    ``size`` ``(width, height)`` px: it holds one calibration per resolution); a one-line
    :class:`RigError` naming what is missing or wrong."""
    from stereorisk.camera.calibration import MAX_CALIB_BYTES, CalibrationError, check_opencv_text, is_kalibr, is_zed, read_opencv_nodes
    from stereorisk.io import checked_file

    shapes = {"K1": (3, 3), "K2": (3, 3), "R1": (3, 3), "R2": (3, 3), "P1": (3, 4), "P2": (3, 4), "Q": (4, 4)}
    try:
        path = checked_file(path, MAX_CALIB_BYTES, CalibrationError, "rig file", "the YAML 'stereorisk calibrate' wrote")
        text = path.read_text(errors="replace")
        check_opencv_text(path, text)  # no anchors / aliases, no deep nesting: for PyYAML too
        if is_kalibr(text):
            return _checked(read_kalibr(path, text), path)
        if is_zed(text):
            return _checked(read_zed(path, text, size), path)
        size, got = read_opencv_nodes(path, "rig file", shapes, distortions=("D1", "D2"), text=text)
    except CalibrationError as exc:
        raise RigError(str(exc)) from None
    size = size or (0, 0)
    missing = [n for n in RIG_FIELDS if got.get(n) is None]
    check_rig_size(path, size)
    if missing or not all(0 < v <= 65536 for v in size):
        what = f"no {', '.join(missing)}" if missing else f"image size {size[0]}x{size[1]}"
        raise RigError(f"{path}: {what}; not a rectified rig (write one with 'stereorisk calibrate')")
    eye = np.eye(3)
    return _checked(RigCalibration(size, got["K1"], got["D1"], got["K2"], got["D2"], eye, np.zeros(3), got["R1"], got["R2"],
                                   got["P1"], got["P2"], got["Q"], rms=float("nan"), views=[str(path)]), path)


def _checked(rig: RigCalibration, path: Path) -> RigCalibration:
    check_rig(rig, str(path))
    return rig


def read_kalibr(path: Path, text: str) -> RigCalibration:
    """A Kalibr ``camchain.yaml`` of a stereo pair (``cam0`` = left, ``cam1`` = right; ``pinhole``
    cameras with ``radtan`` or no distortion): ``intrinsics [fu, fv, pu, pv]``, ``distortion_coeffs
    [k1, k2, r1, r2]`` (OpenCV's k1 k2 p1 p2), ``resolution [w, h]`` and ``cam1.T_cn_cnm1``, the 4x4
    transform from cam0's frame to cam1's (OpenCV's R, T). Rectified as :func:`~stereorisk.camera.rig.calibrate_rig` rectifies."""
    import cv2

    try:
        import yaml
    except ImportError:
        raise RigError(f"{path}: reading a Kalibr camchain needs PyYAML: pip install 'stereorisk[camera]'") from None
    from stereorisk.camera.calibration import CalibrationError, check_yaml_events

    try:
        check_yaml_events(path, text)  # no anchor or alias of any name, a bounded node count
    except CalibrationError as exc:
        raise RigError(str(exc)) from None
    try:
        data = yaml.safe_load(text)  # plain data only (no object construction), no aliases (checked above)
        cams = [data[k] for k in ("cam0", "cam1")]
        model = [(c.get("camera_model"), c.get("distortion_model", "none")) for c in cams]
        if any(m != "pinhole" or d not in ("radtan", "none") for m, d in model):
            raise RigError(f"{path}: camera/distortion models {model}; only pinhole cameras with radtan (or no) distortion "
                           "are supported (OpenCV's fisheye model is not)")
        ks = [np.array([[c["intrinsics"][0], 0, c["intrinsics"][2]], [0, c["intrinsics"][1], c["intrinsics"][3]], [0, 0, 1]],
                       np.float64) for c in cams]
        ds = [np.array([*(c.get("distortion_coeffs") or [0, 0, 0, 0])[:4], 0.0], np.float64) for c in cams]
        sizes = [tuple(int(v) for v in c["resolution"]) for c in cams]
        t = np.array(cams[1]["T_cn_cnm1"], np.float64)
    except RigError:
        raise
    except OverflowError:  # .inf as an image size, a 400-digit focal length
        raise RigError(f"{path}: a number too large for its field (an infinite size, a focal length beyond any float); "
                       "not a Kalibr camchain of a real camera") from None
    except (yaml.YAMLError, KeyError, IndexError, TypeError, ValueError, AttributeError) as exc:
        raise RigError(f"{path}: not a Kalibr camchain of two pinhole cameras ({type(exc).__name__}: {str(exc)[:80]})") from None
    if sizes[0] != sizes[1] or len(sizes[0]) != 2 or not all(0 < v <= 65536 for v in sizes[0]):
        raise RigError(f"{path}: resolutions {sizes}; a stereo pair's two cameras have one image size")
    check_rig_size(path, sizes[0])
    rigid = t.shape == (4, 4) and np.isfinite(t).all()
    r, tvec = (t[:3, :3], t[:3, 3]) if rigid else (np.eye(3), np.zeros(3))
    if not rigid or np.abs(r.T @ r - np.eye(3)).max() > 1e-3 or not 1e-4 <= np.linalg.norm(tvec) <= 100:
        raise RigError(f"{path}: cam1.T_cn_cnm1 is not a 4x4 rigid transform with a 0.1 mm-100 m baseline")
    if not all(np.isfinite(k).all() and k[0, 0] > 0 and k[1, 1] > 0 for k in ks) or not all(np.isfinite(d).all() for d in ds):
        raise RigError(f"{path}: intrinsics or distortion coefficients that are not finite, positive focal lengths")
    r1, r2, p1, p2, q, _, _ = cv2.stereoRectify(ks[0], ds[0], ks[1], ds[1], sizes[0], r, tvec.reshape(3, 1),
                                                flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    return RigCalibration(sizes[0], ks[0], ds[0], ks[1], ds[1], r, tvec, r1, r2, p1, p2, q, rms=float("nan"), views=[str(path)])


# A ZED camera's resolutions (one view, px) and their names in its SN*.conf sections.
ZED_RESOLUTIONS = {(2208, 1242): "2K", (1920, 1080): "FHD", (1920, 1200): "FHD1200", (1280, 720): "HD",
                   (960, 600): "SVGA", (672, 376): "VGA"}


def read_zed(path: Path, text: str, size: tuple[int, int] | None) -> RigCalibration:
    """A ZED camera's factory calibration (``SN*.conf``, the file its SDK downloads) at ``size``:
    ``[LEFT_CAM_RES]`` / ``[RIGHT_CAM_RES]`` (fx fy cx cy k1 k2 p1 p2 k3) and ``[STEREO]``
    (``Baseline``, ``TY_RES``, ``TZ_RES`` in mm: the right camera's position in the left one's frame;
    ``RX_RES``, ``CV_RES``, ``RZ_RES``: the rotation as a Rodrigues vector, rad), rectified as
    :func:`~stereorisk.camera.rig.calibrate_rig` rectifies (Stereolabs' own OpenCV sample does the same)."""
    import configparser

    import cv2

    if size is None or tuple(size) not in ZED_RESOLUTIONS:
        known = ", ".join(f"{w}x{h}" for w, h in ZED_RESOLUTIONS)
        got = f"{size[0]}x{size[1]}" if size else "no size"
        raise RigError(f"{path}: a ZED calibration holds the resolutions {known} (one view); the pair is {got}")
    res = ZED_RESOLUTIONS[tuple(size)]
    ini = configparser.ConfigParser(interpolation=None)  # %(name)s is text: nested references would expand without bound
    try:
        ini.read_string(text)
        cams = [ini[f"{side}_CAM_{res}"] for side in ("LEFT", "RIGHT")]
        ks = [np.array([[float(c["fx"]), 0, float(c["cx"])], [0, float(c["fy"]), float(c["cy"])], [0, 0, 1]]) for c in cams]
        ds = [np.array([float(c.get(k, "0")) for k in ("k1", "k2", "p1", "p2", "k3")]) for c in cams]
        st = ini["STEREO"]
        centre = np.array([float(st["baseline"]), float(st.get(f"ty_{res}", "0")), float(st.get(f"tz_{res}", "0"))]) / 1000.0
        rvec = np.array([float(st.get(f"{k}_{res}", "0")) for k in ("rx", "cv", "rz")])
    except OverflowError:
        raise RigError(f"{path}: a number too large for its field; not a ZED calibration of a real camera") from None
    except (configparser.Error, KeyError, ValueError) as exc:
        raise RigError(f"{path}: not a ZED calibration with a {res} section ({type(exc).__name__}: {str(exc)[:80]})") from None
    values = [*ks, *ds, centre, rvec]
    if not all(np.isfinite(v).all() for v in values) or not all(k[0, 0] > 0 and k[1, 1] > 0 for k in ks) \
            or not 1e-4 <= np.linalg.norm(centre) <= 100 or np.linalg.norm(rvec) > 0.5:
        raise RigError(f"{path}: its {res} calibration has non-finite or impossible values (focal lengths, a 0.1 mm-100 m "
                       "baseline, a rotation under 0.5 rad)")
    r = cv2.Rodrigues(rvec)[0]
    t = -r @ centre  # the right camera at `centre` in the left frame: X_right = R X_left + T
    r1, r2, p1, p2, q, _, _ = cv2.stereoRectify(ks[0], ds[0], ks[1], ds[1], tuple(size), r, t.reshape(3, 1),
                                                flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    return RigCalibration(tuple(size), ks[0], ds[0], ks[1], ds[1], r, t, r1, r2, p1, p2, q, rms=float("nan"), views=[str(path)])
