"""Image and disparity file I/O, all through OpenCV (8/16-bit PNG, PFM).

Every reader returns numpy arrays: images as uint8 RGB ``[H,W,3]``, disparities as float32 ``[H,W]``
in pixels of the file's own resolution. Writers are atomic (temporary name, then rename).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "read_image",
    "read_kitti_disparity",
    "read_pfm",
    "write_kitti_disparity",
    "write_pfm",
    "write_image",
    "atomic_path",
]


class ImageReadError(ValueError):
    """A file that is missing or cannot be decoded as an image."""


def _imread(path: str | os.PathLike, flags: int) -> np.ndarray:
    p = Path(path)
    if not p.is_file():
        raise ImageReadError(f"{p}: no such file" if not p.exists() else f"{p}: not a file")
    # imdecode on bytes: cv2.imread cannot open non-ASCII paths on every platform.
    data = np.fromfile(str(p), dtype=np.uint8)
    img = cv2.imdecode(data, flags) if data.size else None
    if img is None:
        raise ImageReadError(f"{p}: not a readable image (empty, truncated or not an image file)")
    return img


def to_rgb8(img: np.ndarray) -> np.ndarray:
    """Convert an OpenCV-decoded image (gray, BGR, BGRA; 8 or 16 bit) to uint8 RGB ``[H,W,3]``.

    Gray is replicated to three channels, alpha is dropped, 16-bit values are scaled by 255/65535.
    """
    if img.dtype == np.uint16:
        img = (img.astype(np.float32) * (255.0 / 65535.0) + 0.5).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise ImageReadError(f"unsupported image dtype {img.dtype}")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read any 8/16-bit gray, RGB or RGBA image as uint8 RGB ``[H,W,3]``."""
    return to_rgb8(_imread(path, cv2.IMREAD_UNCHANGED))


def read_kitti_disparity(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """KITTI 16-bit PNG: disparity = value / 256 (px), value 0 = no ground truth.

    Returns ``(disp float32 [H,W], valid bool [H,W])``.
    """
    raw = _imread(path, cv2.IMREAD_UNCHANGED)
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ImageReadError(f"{path}: expected a 16-bit single-channel disparity PNG, got {raw.dtype} {raw.shape}")
    return raw.astype(np.float32) / 256.0, raw > 0


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """Read a single-channel PFM (either endianness; rows are stored bottom to top) as float32 ``[H,W]``.

    OpenCV's PFM decoder handles the byte order given by the scale's sign and the row flip.
    """
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.ndim == 3:  # a 3-channel PFM ("PF"): disparity lives in the first channel
        img = img[..., 0]
    return np.ascontiguousarray(img, dtype=np.float32)


@contextlib.contextmanager
def atomic_path(final: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``final``; it is renamed onto ``final`` only if the block succeeds."""
    final = Path(final)
    fd, name = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".tmp" + final.suffix, dir=final.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(name, 0o666 & ~umask)  # mkstemp creates 0600; give the final file normal permissions
    tmp = Path(name)
    try:
        yield tmp
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, final)


def _write(path: str | os.PathLike, img: np.ndarray) -> None:
    path = Path(path)
    ext = path.suffix.lower()
    ok, buf = cv2.imencode(ext, img)
    if not ok:
        raise OSError(f"could not encode {path.name} as {ext}")
    with atomic_path(path) as tmp:
        buf.tofile(str(tmp))


def write_image(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Write uint8 RGB ``[H,W,3]`` (or gray ``[H,W]``) atomically."""
    _write(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR) if rgb.ndim == 3 else rgb)


def encode_kitti_disparity(disp: np.ndarray) -> np.ndarray:
    """KITTI encoding ``clip(round(d * 256), 1, 65535)`` as uint16 (0 is reserved for 'no value')."""
    return np.clip(np.round(np.asarray(disp, np.float64) * 256.0), 1, 65535).astype(np.uint16)


def write_kitti_disparity(path: str | os.PathLike, disp: np.ndarray) -> None:
    """Write a disparity map ``[H,W]`` (px) as a KITTI 16-bit PNG, atomically."""
    _write(path, encode_kitti_disparity(disp))


def write_pfm(path: str | os.PathLike, disp: np.ndarray) -> None:
    """Write float32 ``[H,W]`` as PFM (OpenCV: little-endian, rows bottom to top), atomically."""
    _write(path, np.ascontiguousarray(disp, dtype=np.float32))


def write_npy(path: str | os.PathLike, disp: np.ndarray) -> None:
    """Write float32 ``[H,W]`` as ``.npy``, atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.save(f, np.asarray(disp, np.float32))
