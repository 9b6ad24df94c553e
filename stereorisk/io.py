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

import cv2
import numpy as np

from stereorisk.errors import StereoRiskError
from stereorisk import OPENCV_MAX_PIXELS  # the package set it in the environment before any import of cv2
from stereorisk.errors import one_line

__all__ = [
    "read_image",
    "read_kitti_disparity",
    "read_pfm",
    "write_kitti_disparity",
    "write_pfm",
    "write_image",
    "atomic_path",
    "make_out_dir",
    "remove_created_dirs",
]


class ImageReadError(StereoRiskError):
    """A file that is missing or cannot be decoded as an image."""


# Caps on what a file handed to the tool may make it allocate: 100 MP per image (a 12 MP photo is
# 12; KITTI 0.5) and 1 GiB per file (a 100 MP 16-bit PPM is 600 MB).
MAX_IMAGE_PIXELS = OPENCV_MAX_PIXELS
MAX_FILE_BYTES = 1 << 30


def _at(src, i: int, n: int) -> bytes:
    """``n`` bytes at offset ``i`` of ``src`` (bytes, or a binary file read with seeks)."""
    if isinstance(src, (bytes, bytearray, memoryview)):
        return bytes(src[i:i + n])
    src.seek(i)
    return src.read(n)


MAX_JPEG_SEGMENTS = 100_000  # markers walked before the frame header (a real file has ~20)


def _jpeg_size(src) -> tuple[int, int] | None:
    # Walk the segments to the first start-of-frame wherever it lies (APP segments of any size
    # come first: a header check bounded to the first bytes is passed by one 64 KiB APP1).
    i = 2
    for _ in range(MAX_JPEG_SEGMENTS):
        seg = _at(src, i, 9)
        if len(seg) < 4 or seg[0] != 0xFF:
            return None
        marker = seg[1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if 0xD0 <= marker <= 0xD7 or marker == 0x01:  # standalone markers: no length
            i += 2
            continue
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            return (int.from_bytes(seg[7:9], "big"), int.from_bytes(seg[5:7], "big")) if len(seg) == 9 else None
        if marker in (0xD9, 0xDA):  # end of image or scan data before any frame header
            return None
        i += 2 + int.from_bytes(seg[2:4], "big")
    return None


def _tiff_size(src) -> tuple[int, int] | None:
    # The first IFD (OpenCV decodes the first page): ImageWidth (256) and ImageLength (257).
    order = "little" if _at(src, 0, 2) == b"II" else "big"
    offset = int.from_bytes(_at(src, 4, 4), order)
    count = int.from_bytes(_at(src, offset, 2), order)
    if not 0 < count <= 4096:
        return None
    table = _at(src, offset + 2, 12 * count)
    found: dict[int, int] = {}
    for k in range(len(table) // 12):
        tag, kind = int.from_bytes(table[12 * k:12 * k + 2], order), int.from_bytes(table[12 * k + 2:12 * k + 4], order)
        if tag in (256, 257) and kind in (3, 4):  # SHORT or LONG
            value = table[12 * k + 8:12 * k + 12]
            found[tag] = int.from_bytes(value[:2] if kind == 3 else value, order)
    return (found[256], found[257]) if len(found) == 2 else None


def _webp_size(src) -> tuple[int, int] | None:
    head = _at(src, 0, 30)
    kind = head[12:16]
    if kind == b"VP8 " and len(head) >= 30:
        return int.from_bytes(head[26:28], "little") & 0x3FFF, int.from_bytes(head[28:30], "little") & 0x3FFF
    if kind == b"VP8L" and len(head) >= 25:
        bits = int.from_bytes(head[21:25], "little")
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if kind == b"VP8X" and len(head) >= 30:
        return int.from_bytes(head[24:27], "little") + 1, int.from_bytes(head[27:30], "little") + 1
    return None


def image_format(head: bytes) -> str | None:
    """The image format that the first bytes name, of those whose size stereorisk reads from the
    header (png, jpeg, bmp, pnm, tiff, webp); None for any other bytes."""
    if head[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    if head[:2] == b"\xff\xd8":
        return "jpeg"
    if head[:2] == b"BM":
        return "bmp"
    if head[:1] == b"P" and head[1:2] in b"123456fF" and len(head) > 2:
        return "pnm"
    if head[:4] in (b"II*\x00", b"MM\x00*"):
        return "tiff"
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return "webp"
    return None


def image_size(src) -> tuple[int, int] | None:
    """``(width, height)`` declared by the header of a PNG, JPEG, BMP, PNM/PFM, TIFF or WebP
    image, read before anything is decoded. ``src``: the file's bytes, or a binary file (then
    structures beyond the first bytes are read with seeks: a JPEG's frame header after large APP
    segments, a TIFF's first IFD). None for other formats or a header not understood."""
    head = _at(src, 0, 64)
    fmt = image_format(head)
    if fmt == "png" and len(head) >= 24:
        return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    if fmt == "bmp" and len(head) >= 26:
        return abs(int.from_bytes(head[18:22], "little", signed=True)), abs(int.from_bytes(head[22:26], "little", signed=True))
    if fmt == "jpeg":
        return _jpeg_size(src)
    if fmt == "tiff":
        return _tiff_size(src)
    if fmt == "webp":
        return _webp_size(src)
    if fmt == "pnm":
        tokens = []
        for line in _at(src, 0, 4096).split(b"\n")[:8]:
            tokens += line.split(b"#")[0].split()
            if len(tokens) >= 3:
                try:
                    return int(tokens[1]), int(tokens[2])
                except ValueError:
                    return None
    return None


def declared_image_size(path: str | os.PathLike) -> tuple[int, int]:
    """``(width, height)`` of an image file from its header alone, after the size caps: the file
    at most :data:`MAX_FILE_BYTES`, a format whose header is read here, at most
    :data:`MAX_IMAGE_PIXELS`. An :class:`ImageReadError` (one line) otherwise; nothing is decoded."""
    p = Path(path)
    if not p.is_file():
        raise ImageReadError(f"{p}: no such file" if not p.exists() else f"{p}: not a file")
    try:
        size = p.stat().st_size
        if size > MAX_FILE_BYTES:
            raise ImageReadError(f"{p}: {size / 2**30:.1f} GiB is too large for an image file (limit "
                                 f"{MAX_FILE_BYTES / 2**30:.0f} GiB); pass a smaller image")
        with open(p, "rb") as f:
            fmt = image_format(f.read(64))
            declared = image_size(f) if fmt else None
    except OSError as exc:  # unreadable input: its own message, never mistaken for a write failure
        raise ImageReadError(f"{p}: cannot read it ({exc.strerror or exc}); check that the file is readable") from None
    if fmt is None:
        raise ImageReadError(f"{p}: not a readable image (empty, or not a PNG, JPEG, BMP, PNM/PFM, TIFF or WebP "
                             "file: the formats whose size is checked before decoding); convert it to PNG")
    if declared is None or min(declared) < 1:
        raise ImageReadError(f"{p}: not a readable image (its {fmt.upper()} header gives no image size)")
    if declared[0] * declared[1] > MAX_IMAGE_PIXELS:
        raise ImageReadError(f"{p}: a {declared[0]}x{declared[1]} image ({declared[0] * declared[1] / 1e6:.0f} MP) is "
                             f"larger than the {MAX_IMAGE_PIXELS / 1e6:.0f} MP limit; downscale it first")
    return declared



def declared_pair_size(left: str | os.PathLike, right: str | os.PathLike) -> tuple[int, int]:
    """``(height, width)`` px of a pair from its two files' headers (nothing decoded,
    :func:`declared_image_size`); a ``StereoRiskError`` when the two differ (the same words as
    :func:`~stereorisk.runtime.check_pair`)."""
    (lw, lh), (rw, rh) = declared_image_size(left), declared_image_size(right)
    if (lw, lh) != (rw, rh):
        raise StereoRiskError(f"left image {lw}x{lh} and right image {rw}x{rh} differ in size; pass a rectified pair of equal size")
    return lh, lw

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
    declared_image_size(p)  # caps and the header's size before any byte is decoded
    try:
        # imdecode on bytes: cv2.imread cannot open non-ASCII paths on every platform.
        data = np.fromfile(str(p), dtype=np.uint8)
    except OSError as exc:
        raise ImageReadError(f"{p}: cannot read it ({exc.strerror or exc}); check that the file is readable") from None
    try:
        img = cv2.imdecode(data, flags) if data.size else None
    except cv2.error:  # OpenCV refuses images over its pixel limit (and some corrupt files) this way
        img = None
    if img is None:
        raise ImageReadError(f"{p}: not a readable image (empty, truncated or not an image file)")
    return img


def to_uint8(img: np.ndarray) -> np.ndarray:
    """An 8- or 16-bit image of any channels as uint8, 16-bit values scaled by 255/65535 (rounded):
    the one scaling for 16-bit PNGs, videos and ROS ``mono16`` frames."""
    if img.dtype == np.uint16:
        return (img.astype(np.float32) * (255.0 / 65535.0) + 0.5).astype(np.uint8)
    if img.dtype != np.uint8:
        raise ImageReadError(f"unsupported image dtype {img.dtype}")
    return img


def to_rgb8(img: np.ndarray) -> np.ndarray:
    """Convert an OpenCV-decoded image (gray, BGR, BGRA; 8 or 16 bit) to uint8 RGB ``[H,W,3]``.

    Gray is replicated to three channels, alpha is dropped, 16-bit values are scaled by 255/65535.
    """
    img = to_uint8(img)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_image(path: str | os.PathLike, *, stored_channels: bool = False):
    """Read any 8/16-bit gray, RGB or RGBA image as uint8 RGB ``[H,W,3]``; with
    ``stored_channels``, ``(image, channels as stored)`` from the same single decode."""
    raw = _imread(path, cv2.IMREAD_UNCHANGED)
    rgb = to_rgb8(raw)
    return (rgb, 1 if raw.ndim == 2 else raw.shape[2]) if stored_channels else rgb


def read_npy_disparity(path: str | os.PathLike) -> np.ndarray:
    """A ``.npy`` disparity map (px) as float32 ``[H,W]``, from a 2-D array of numbers (float,
    int or uint); an :class:`ImageReadError` otherwise. Bounded before reading: the file at most
    :data:`MAX_FILE_BYTES`, its header's shape at most :data:`MAX_IMAGE_PIXELS` and the data it
    declares present in the file (a sparse file or a lying header allocates nothing); objects
    (pickles) are refused, never unpickled."""
    p = checked_file(path, MAX_FILE_BYTES, ImageReadError, ".npy file", "any disparity map (1 GiB)")
    try:
        with open(p, "rb") as f:
            version = np.lib.format.read_magic(f)
            if version not in ((1, 0), (2, 0)):
                raise StereoRiskError(f"unknown .npy version {version}")
            read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, _, dtype = read_header(f)
            data_start = f.tell()
    except (ValueError, OSError, SyntaxError) as exc:
        raise ImageReadError(f"{p}: not a readable .npy array ({one_line(exc, 120)})") from None
    if len(shape) != 2 or dtype.kind not in "fiu" or dtype.hasobject:
        raise ImageReadError(f"{p}: its array is {dtype} of shape {shape}; expected a 2-D disparity map (px) of numbers")
    if shape[0] * shape[1] > MAX_IMAGE_PIXELS:
        raise ImageReadError(f"{p}: a {shape[1]}x{shape[0]} map is larger than the {MAX_IMAGE_PIXELS / 1e6:.0f} MP limit")
    if shape[0] * shape[1] * dtype.itemsize > p.stat().st_size - data_start:
        raise ImageReadError(f"{p}: truncated .npy (its header declares {shape[1]}x{shape[0]} {dtype}, more than the file holds)")
    try:
        arr = np.load(p, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise ImageReadError(f"{p}: not a readable .npy array ({one_line(exc, 120)})") from None
    return arr.astype(np.float32)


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
                why = ("a dangling symbolic link is in the way of the output file" if os.path.islink(final)
                       and not final.exists() else "another process created this file during the run")
                raise FileExistsError(errno.EEXIST, why, str(final)) from None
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


class OutDirError(StereoRiskError):
    """An output folder that cannot be made or written to; says what to choose instead."""


# Folders make_out_dir created in this process, deepest first: a command that fails before writing
# into them removes them again (remove_created_dirs), so a failed run leaves no empty --out behind.
_CREATED_DIRS: list[Path] = []


def remove_created_dirs() -> None:
    """Remove the folders :func:`make_out_dir` created that are still empty (never one that existed
    before the run, nor one a file was written into)."""
    for p in sorted(_CREATED_DIRS, key=lambda d: len(d.parts), reverse=True):  # children before their parent
        with contextlib.suppress(OSError):  # not empty, or gone: leave it
            p.rmdir()
    _CREATED_DIRS.clear()


def make_out_dir(path: Path) -> Path:
    """``path`` as an existing, writable folder, created with its missing parents where needed (those
    are removed again by :func:`remove_created_dirs` if the run fails before writing into them)."""
    if path.exists() and not path.is_dir():
        raise OutDirError(f"`out` {path}: exists and is not a folder; choose a folder path")
    missing = [p for p in (path, *path.parents) if not p.exists()]  # deepest first
    try:
        path.mkdir(parents=True, exist_ok=True)
        _CREATED_DIRS.extend(missing)
    except OSError as exc:
        raise OutDirError(f"`out` {path}: cannot create the folder ({exc.strerror}); choose a writable location") from None
    if not os.access(path, os.W_OK):
        raise OutDirError(f"`out` {path}: the folder is not writable; choose another `out`")
    return path
