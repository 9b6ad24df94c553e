"""Image and disparity file I/O, all through OpenCV (8/16-bit PNG, PFM).

Every reader returns numpy arrays: images as uint8 RGB ``[H,W,3]``, disparities as float32 ``[H,W]``
in pixels of the file's own resolution. Writers are atomic (temporary name, then rename).
"""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

# OpenCV's own decoder limit, read once when cv2 loads: a backstop for formats whose header
# image_size() does not parse (TIFF, WebP). Set before the import; a user's own setting wins.
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(100_000_000))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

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


# Caps on what a file handed to the tool may make it allocate: 100 MP per image (a 12 MP photo is
# 12; KITTI 0.5) and 1 GiB per file (a 100 MP 16-bit PPM is 600 MB).
MAX_IMAGE_PIXELS = 100_000_000
MAX_FILE_BYTES = 1 << 30


def image_size(head: bytes) -> tuple[int, int] | None:
    """``(width, height)`` declared by the first bytes of a PNG, JPEG, BMP or PNM/PFM file (the
    header, read before anything is decoded); None for other formats or a header not understood."""
    if head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) >= 24:
        return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    if head[:2] == b"BM" and len(head) >= 26:
        return abs(int.from_bytes(head[18:22], "little", signed=True)), abs(int.from_bytes(head[22:26], "little", signed=True))
    if head[:2] == b"\xff\xd8":  # JPEG: walk the markers to the first start-of-frame
        i = 2
        while i + 9 <= len(head):
            if head[i] != 0xFF:
                return None
            marker, length = head[i + 1], int.from_bytes(head[i + 2:i + 4], "big")
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                return int.from_bytes(head[i + 7:i + 9], "big"), int.from_bytes(head[i + 5:i + 7], "big")
            i += 2 + length
        return None
    if head[:1] == b"P" and head[1:2] in b"123456fF":
        tokens = []
        for line in head.split(b"\n")[:8]:
            tokens += line.split(b"#")[0].split()
            if len(tokens) >= 3:
                try:
                    return int(tokens[1]), int(tokens[2])
                except ValueError:
                    return None
    return None


def checked_file(path: str | os.PathLike, max_bytes: int, error: type[Exception], what: str, largest: str) -> Path:
    """``path`` as a Path once it is an existing file of at most ``max_bytes``; else ``error`` with one
    line (``what``: the kind of file expected, ``largest``: what no file of this kind exceeds)."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: no such {what}")
    size = path.stat().st_size
    if size > max_bytes:
        raise error(f"{path}: {size / 2**20:.1f} MiB is larger than {largest}")
    return path


def _imread(path: str | os.PathLike, flags: int) -> np.ndarray:
    p = Path(path)
    if not p.is_file():
        raise ImageReadError(f"{p}: no such file" if not p.exists() else f"{p}: not a file")
    try:
        size = p.stat().st_size
        if size > MAX_FILE_BYTES:
            raise ImageReadError(f"{p}: {size / 2**30:.1f} GiB is too large for an image file (limit "
                                 f"{MAX_FILE_BYTES / 2**30:.0f} GiB); pass a smaller image")
        with open(p, "rb") as f:
            declared = image_size(f.read(1 << 16))
        if declared is not None and declared[0] * declared[1] > MAX_IMAGE_PIXELS:
            raise ImageReadError(f"{p}: a {declared[0]}x{declared[1]} image ({declared[0] * declared[1] / 1e6:.0f} MP) is "
                                 f"larger than the {MAX_IMAGE_PIXELS / 1e6:.0f} MP limit; downscale it first")
        # imdecode on bytes: cv2.imread cannot open non-ASCII paths on every platform.
        data = np.fromfile(str(p), dtype=np.uint8)
    except OSError as exc:  # unreadable input: its own message, never mistaken for a write failure
        raise ImageReadError(f"{p}: cannot read it ({exc.strerror or exc}); check that the file is readable") from None
    try:
        img = cv2.imdecode(data, flags) if data.size else None
    except cv2.error:  # OpenCV refuses images over its pixel limit (and some corrupt files) this way
        img = None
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
def atomic_path(final: str | os.PathLike, *, exclusive: bool = False) -> Iterator[Path]:
    """Yield a temporary path next to ``final``; it becomes ``final`` only if the block succeeds.

    ``exclusive``: ``final`` must not exist when the file is complete (a hard link, which fails if
    it does: two runs writing one folder cannot replace each other's files); a
    ``FileExistsError`` otherwise. Without it the complete file replaces ``final`` atomically.
    The temporary file is removed on every failure path, the final rename's included.
    """
    final = Path(final)
    if final.is_dir():
        raise IsADirectoryError(errno.EISDIR, "a folder is in the way of the output file", str(final))
    fd, name = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".tmp" + final.suffix, dir=final.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(name, 0o666 & ~umask)  # mkstemp creates 0600; give the final file normal permissions
    tmp = Path(name)
    try:
        yield tmp
        if exclusive:
            try:
                os.link(tmp, final)
            except FileExistsError:
                raise FileExistsError(errno.EEXIST, "another process created this file during the run", str(final)) from None
            except OSError as exc:  # a file system without hard links: create-exclusive, then replace
                if exc.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.EXDEV, errno.EMLINK):
                    raise
                os.close(os.open(final, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
                os.replace(tmp, final)
        else:
            os.replace(tmp, final)
    finally:
        tmp.unlink(missing_ok=True)


def _write(path: str | os.PathLike, img: np.ndarray, exclusive: bool = False) -> None:
    path = Path(path)
    ext = path.suffix.lower()
    ok, buf = cv2.imencode(ext, img)
    if not ok:
        raise OSError(f"could not encode {path.name} as {ext}")
    with atomic_path(path, exclusive=exclusive) as tmp:
        buf.tofile(str(tmp))


def write_image(path: str | os.PathLike, rgb: np.ndarray, exclusive: bool = False) -> None:
    """Write uint8 RGB ``[H,W,3]`` (or gray ``[H,W]``) atomically (``exclusive``: see :func:`atomic_path`)."""
    _write(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR) if rgb.ndim == 3 else rgb, exclusive)


def encode_kitti_disparity(disp: np.ndarray) -> np.ndarray:
    """KITTI encoding ``clip(round(d * 256), 1, 65535)`` as uint16; 0 ('no value') where ``disp`` is
    NaN or infinite (a sparse map, e.g. ``infer --max-risk``)."""
    d = np.asarray(disp, np.float64)
    finite = np.isfinite(d)
    return np.where(finite, np.clip(np.round(np.where(finite, d, 0.0) * 256.0), 1, 65535), 0).astype(np.uint16)


def write_kitti_disparity(path: str | os.PathLike, disp: np.ndarray, exclusive: bool = False) -> None:
    """Write a disparity map ``[H,W]`` (px) as a KITTI 16-bit PNG, atomically."""
    _write(path, encode_kitti_disparity(disp), exclusive)


def write_pfm(path: str | os.PathLike, disp: np.ndarray, exclusive: bool = False) -> None:
    """Write float32 ``[H,W]`` as PFM (OpenCV: little-endian, rows bottom to top), atomically."""
    _write(path, np.ascontiguousarray(disp, dtype=np.float32), exclusive)


def write_depth_png(path: str | os.PathLike, depth: np.ndarray, exclusive: bool = False) -> None:
    """Write depth ``[H,W]`` (m) as a 16-bit PNG in millimetres (``round(Z * 1000)``), 0 where there is
    no depth or it exceeds 65.535 m (the format's range), atomically."""
    mm = np.round(np.asarray(depth, np.float64) * 1000.0)
    ok = np.isfinite(mm) & (mm >= 1) & (mm <= 65535)
    _write(path, np.where(ok, np.where(ok, mm, 0), 0).astype(np.uint16), exclusive)


def write_npy(path: str | os.PathLike, disp: np.ndarray, exclusive: bool = False) -> None:
    """Write float32 ``[H,W]`` as ``.npy``, atomically."""
    with atomic_path(path, exclusive=exclusive) as tmp, open(tmp, "wb") as f:
        np.save(f, np.asarray(disp, np.float32))
