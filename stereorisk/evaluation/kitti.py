"""KITTI benchmark submissions: the test set's pairs in, a ready-to-upload zip out; and checking a
zip made by any tool as the benchmark server reads it (:func:`validate_zip`).

Layouts (the benchmarks' stereo devkits):

- KITTI 2015: ``testing/image_2|image_3/NNNNNN_10.png``, 200 pairs; the zip holds
  ``disp_0/NNNNNN_10.png`` (16-bit PNG, disparity * 256, the input image's size).
- KITTI 2012: ``testing/colored_0|colored_1/NNNNNN_10.png``, 195 pairs; the zip holds the PNGs at its
  root (KITTI 2012 has no ``disp_0/`` folder).
"""

from __future__ import annotations

import collections
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from stereorisk.errors import StereoRiskError
from stereorisk.pairs import Pair
from stereorisk.io import checked_file, encode_kitti_disparity, image_size
from stereorisk.errors import one_line


@dataclass(frozen=True)
class Benchmark:
    name: str
    left: str
    right: str
    count: int
    member: str  # zip member name for one frame, from its file name
    upload: str


BENCHMARKS = {
    "kitti15": Benchmark("KITTI 2015", "image_2", "image_3", 200, "disp_0/{name}",
                         "https://www.cvlibs.net/datasets/kitti/user_submit.php (Stereo 2015 benchmark)"),
    "kitti12": Benchmark("KITTI 2012", "colored_0", "colored_1", 195, "{name}",
                         "https://www.cvlibs.net/datasets/kitti/user_submit.php (Stereo 2012 benchmark)"),
}


class SubmissionError(StereoRiskError):
    """A KITTI test folder that is missing, or incomplete for a submission."""


def find_test_folder(bench: Benchmark, root: Path) -> Path:
    """The folder holding the left/right image folders: ``ROOT/testing`` or ``ROOT`` itself."""
    for cand in (root / "testing", root):
        if (cand / bench.left).is_dir() or (cand / bench.right).is_dir():
            return cand
    if not root.exists():
        raise SubmissionError(f"{root}: no such folder; pass the {bench.name} root (holding testing/{bench.left})")
    raise SubmissionError(f"{root}: no {bench.left}/ or {bench.right}/ here or in {root / 'testing'}; "
                       f"pass the {bench.name} root or its testing/ folder")


def list_test_pairs(bench: Benchmark, root: Path, limit: int | None = None) -> list[Pair]:
    """The test pairs ``000000_10.png ...``, after checking the set is complete.

    With ``limit`` (a dry run) only the first ``limit`` pairs must exist.
    """
    folder = find_test_folder(bench, root)
    names = [f"{i:06d}_10.png" for i in range(bench.count)][: limit or None]
    missing = [f"{side}/{n}" for side in (bench.left, bench.right) for n in names
               if not (folder / side / n).is_file()]
    if missing:
        raise SubmissionError(f"{bench.name} test set in {folder} is incomplete: {len(missing)} of {2 * len(names)} "
                           f"images missing (e.g. {', '.join(missing[:3])}); restore them, or pass `limit` N for a dry run")
    return [Pair(folder / bench.left / n, folder / bench.right / n) for n in names]


class SubmissionZip:
    """Collects one 16-bit PNG per frame into an open zip (the caller makes the file atomic)."""

    def __init__(self, bench: Benchmark, path: Path) -> None:
        self.bench = bench
        # PNGs are already deflate-compressed: storing them is as small and much faster.
        self.zip = zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED)

    def add(self, pair: Pair, disp: np.ndarray) -> None:
        ok, buf = cv2.imencode(".png", encode_kitti_disparity(disp))
        if not ok:
            raise OSError(f"could not encode the disparity of {pair.left.name} as PNG")
        self.zip.writestr(self.bench.member.format(name=pair.left.name), buf.tobytes())

    def close(self) -> None:
        self.zip.close()


# --- checking a zip made by any tool -----------------------------------------------------------------

MAX_ZIP_BYTES = 2 << 30  # a KITTI stereo submission is ~60-80 MB
MAX_MEMBER_BYTES = 64 << 20  # one 16-bit PNG of a KITTI frame is < 2 MB; more is not a disparity map
# What a whole submission may inflate to (200 frames of < 2 MB each), and its largest map: the
# declared sizes are checked before anything is inflated (a 13 MB zip of 64 MiB members took 69 s).
MAX_INFLATED_BYTES = 1 << 30
MAX_MAP_PIXELS = 4096 * 4096  # a KITTI frame is 1242x375


def zip_entry_count(path: Path) -> int:
    """The entry count a zip declares in its end-of-central-directory record (or the ZIP64 one),
    read from its last 64 KiB without parsing the central directory: ``zipfile`` builds every entry
    first (600,000 members: 382 MB and 7 s before a count could refuse them). A
    :class:`SubmissionError` where there is no such record."""
    import struct

    size = path.stat().st_size
    with open(path, "rb") as f:
        f.seek(max(0, size - (1 << 16) - 22))
        tail = f.read()
    at = tail.rfind(b"PK\x05\x06")
    if at < 0 or len(tail) - at < 22:
        raise SubmissionError(f"{path}: not a readable zip (no end-of-central-directory record); the server rejects it")
    count = struct.unpack_from("<H", tail, at + 10)[0]
    loc = at - 20  # a ZIP64 end-of-central-directory locator stands just before the record
    if count == 0xFFFF and loc >= 0 and tail[loc:loc + 4] == b"PK\x06\x07":
        offset = struct.unpack_from("<Q", tail, loc + 8)[0]
        with open(path, "rb") as f:
            f.seek(offset)
            record = f.read(56)
        if len(record) < 56 or record[:4] != b"PK\x06\x06":
            raise SubmissionError(f"{path}: a ZIP64 zip whose end record is broken; the server rejects it")
        count = struct.unpack_from("<Q", record, 32)[0]
    return count


def open_zip(path: Path, limit: int, what: str) -> "zipfile.ZipFile":
    """``zipfile.ZipFile(path)`` once its declared entry count (:func:`zip_entry_count`) is at most
    ``limit``; one-line :class:`SubmissionError` otherwise, or when it is not a readable zip."""
    count = zip_entry_count(path)
    if count > limit:
        raise SubmissionError(f"{path}: holds {count:,} entries; a {what} submission holds far fewer: the server rejects it")
    try:
        return zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise SubmissionError(f"{path}: not a readable zip ({exc}); the server rejects it") from None


def max_entries(bench: "Benchmark") -> int:
    """The most entries a zip may hold before its names are compared (frames, plus room for stray
    files that the report names)."""
    return 4 * bench.count + 1000


@dataclass
class Finding:
    """One row of :func:`validate_zip`: ``check`` name, ``ok`` (False: the server would reject the
    zip), ``detail`` (what was found and the fix); ``warning`` rows do not reject."""

    check: str
    ok: bool
    detail: str
    warning: bool = False


def _png_format(data: bytes) -> tuple[int, int] | None:
    """``(bit depth, colour type)`` from a PNG's IHDR (colour type 0: gray), or None for another format."""
    if len(data) < 29 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        return None
    return data[24], data[25]


def validate_zip(bench: Benchmark, path: Path, data: Path | None = None) -> list[Finding]:
    """Check a submission zip the way the benchmark server reads it: member names and count, one
    16-bit single-channel PNG per test frame, each of its test image's size (``data``: the benchmark
    root, to read the test images' sizes), no other files. Returns every finding (see :class:`Finding`)."""
    path = checked_file(path, MAX_ZIP_BYTES, SubmissionError, "zip file", f"any {bench.name} submission")
    archive = open_zip(path, max_entries(bench), bench.name)
    names = [f"{i:06d}_10.png" for i in range(bench.count)]
    expected = {bench.member.format(name=n): n for n in names}
    sizes: dict[str, tuple[int, int]] = {}
    if data is not None:
        folder = find_test_folder(bench, data)
        for n in names:
            p = folder / bench.left / n
            if p.is_file():
                with open(p, "rb") as f:
                    size = image_size(f.read(64 * 1024))
                if size is not None:
                    sizes[n] = size
    findings: list[Finding] = []
    with archive:
        if len(archive.infolist()) > max_entries(bench):
            raise SubmissionError(f"{path}: holds {len(archive.infolist())} entries; a {bench.name} submission holds "
                                  f"{bench.count} maps: the server rejects it")
        infos = [i for i in archive.infolist() if not i.is_dir()]
        members = [i.filename for i in infos]
        counts = collections.Counter(members)
        present = set(members)
        dupes = sorted(m for m, c in counts.items() if c > 1)
        missing = [m for m in expected if m not in present]
        extra = [m for m in members if m not in expected]
        inflated = sum(i.file_size for i in infos if i.filename in expected)
        if inflated > MAX_INFLATED_BYTES:
            raise SubmissionError(f"{path}: its maps inflate to {inflated / 2**30:.1f} GiB (declared), more than any "
                                  f"{bench.name} submission ({MAX_INFLATED_BYTES / 2**30:.0f} GiB); the server rejects it")
        findings.append(Finding("frames", not missing, f"{len(expected) - len(missing)} of {len(expected)} present"
                                + (f"; missing {len(missing)} (e.g. {', '.join(missing[:3])})" if missing else "")))
        hint = ""
        if extra and any(m.endswith(tuple(expected)) for m in extra):
            hint = f"; the frames must be at {bench.member.format(name='NNNNNN_10.png')} in the zip, not inside another folder"
        findings.append(Finding("other files", not extra, "none" if not extra else
                                f"{len(extra)} not in the layout (e.g. {', '.join(extra[:3])}){hint}"))
        if dupes:
            findings.append(Finding("duplicates", False, f"{len(dupes)} names twice (e.g. {dupes[0]})"))
        bad_png, bad_size, empty = [], [], []
        for info in infos:
            name = expected.get(info.filename)
            if name is None:
                continue
            if info.file_size > MAX_MEMBER_BYTES:
                bad_png.append(f"{info.filename} ({info.file_size / 2**20:.0f} MiB)")
                continue
            try:
                raw = archive.read(info)
            except (zipfile.BadZipFile, zlib.error, RuntimeError, NotImplementedError, EOFError, OSError) as exc:
                # CRC mismatch, bad deflate stream, encryption, deflate64 ...: the server cannot read it either
                bad_png.append(f"{info.filename} (unreadable member: {one_line(exc, 80)})")
                continue
            fmt = _png_format(raw)
            if fmt != (16, 0):
                bad_png.append(f"{info.filename} ({'not a PNG' if fmt is None else f'{fmt[0]}-bit, colour type {fmt[1]}'})")
                continue
            w, h = image_size(raw[:64])
            if w * h > MAX_MAP_PIXELS:  # before decoding: a PNG header may declare any size
                bad_png.append(f"{info.filename} ({w}x{h}, larger than any {bench.name} frame)")
                continue
            if name in sizes and (w, h) != sizes[name]:
                bad_size.append(f"{info.filename} ({w}x{h}, the image is {sizes[name][0]}x{sizes[name][1]})")
            img = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_UNCHANGED)
            if img is None:
                bad_png.append(f"{info.filename} (does not decode)")
            elif not img.any():
                empty.append(info.filename)
        findings.append(Finding("16-bit gray PNGs", not bad_png, "all" if not bad_png else
                                f"{len(bad_png)} not (e.g. {', '.join(bad_png[:2])}); write disparity * 256 as uint16 PNG"))
        if data is not None:
            findings.append(Finding("image sizes", not bad_size, f"all match {data}" if not bad_size else
                                    f"{len(bad_size)} differ (e.g. {', '.join(bad_size[:2])}); predict at the test image's size"))
        else:
            findings.append(Finding("image sizes", True, "not checked (pass `data` ROOT)", warning=True))
        if empty:
            findings.append(Finding("valid pixels", True, f"{len(empty)} maps are all 0 (no disparity; the devkit fills "
                                    f"them by interpolation), e.g. {empty[0]}", warning=True))
    return findings
