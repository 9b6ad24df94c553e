"""``stereorisk validate``: zips in the servers' layout pass, each way a server rejects one is found."""

from __future__ import annotations

import zipfile

import cv2
import numpy as np
import pytest

from stereorisk.evaluation.kitti import BENCHMARKS, validate_zip

from . import fixtures
from .test_bad_inputs import run_cli


def png16(h: int, w: int, value: int = 2560) -> bytes:
    return cv2.imencode(".png", np.full((h, w), value, np.uint16))[1].tobytes()


def make_zip(path, bench: str, count: int | None = None, size=(40, 70), edit=None):
    b = BENCHMARKS[bench]
    members = {b.member.format(name=f"{i:06d}_10.png"): png16(*size) for i in range(count if count is not None else b.count)}
    if edit is not None:
        edit(members)
    with zipfile.ZipFile(path, "w") as z:
        for name, data in members.items():
            z.writestr(name, data)
    return path


def verdict(findings) -> dict[str, bool]:
    return {f.check: f.ok for f in findings}


@pytest.mark.parametrize("bench", ["kitti15", "kitti12"])
def test_a_complete_zip_passes(tmp_path, bench):
    findings = validate_zip(BENCHMARKS[bench], make_zip(tmp_path / "s.zip", bench))
    assert all(f.ok for f in findings), findings


def test_each_rejection_is_found(tmp_path):
    b = BENCHMARKS["kitti15"]
    cases = {
        "missing": (lambda m: m.pop("disp_0/000007_10.png"), "frames", "missing 1 (e.g. disp_0/000007_10.png)"),
        "nested": (lambda m: m.update({"sub/" + k: m.pop(k) for k in list(m)}), "other files", "not inside another folder"),
        "8-bit": (lambda m: m.update({"disp_0/000003_10.png": cv2.imencode(".png", np.zeros((40, 70), np.uint8))[1].tobytes()}),
                  "16-bit gray PNGs", "disp_0/000003_10.png (8-bit, colour type 0)"),
        "colour": (lambda m: m.update({"disp_0/000004_10.png": cv2.imencode(".png", np.zeros((40, 70, 3), np.uint16))[1].tobytes()}),
                   "16-bit gray PNGs", "16-bit, colour type 2"),
        "jpeg": (lambda m: m.update({"disp_0/000005_10.png": cv2.imencode(".jpg", np.zeros((40, 70), np.uint8))[1].tobytes()}),
                 "16-bit gray PNGs", "not a PNG"),
        "extra": (lambda m: m.update({"README.txt": b"hi"}), "other files", "README.txt"),
    }
    for name, (edit, check, words) in cases.items():
        findings = validate_zip(b, make_zip(tmp_path / f"{name}.zip", "kitti15", edit=edit))
        row = next(f for f in findings if f.check == check)
        assert not row.ok and words in row.detail, (name, row)
        # a nested layout also misses every frame; every other case breaks one check only
        assert sum(not f.ok for f in findings) == (2 if name == "nested" else 1), (name, findings)


def test_sizes_against_the_test_images_and_the_cli(tmp_path, monkeypatch, capsys):
    fixtures.kitti_test_tree(tmp_path / "k12", "kitti12", 195, sizes=((40, 70),))
    good = make_zip(tmp_path / "good.zip", "kitti12", size=(40, 70))
    bad = make_zip(tmp_path / "bad.zip", "kitti12", size=(40, 70),
                   edit=lambda m: m.update({"000009_10.png": png16(40, 72)}))
    code, out, err = run_cli(monkeypatch, capsys, "validate", "kitti12", str(good), "--data", str(tmp_path / "k12"))
    assert code == 0 and "the layout is what the KITTI 2012 server reads" in out, err
    code, out, err = run_cli(monkeypatch, capsys, "validate", "kitti12", str(bad), "--data", str(tmp_path / "k12"))
    assert code == 1 and "000009_10.png (72x40, the image is 70x40)" in out.replace("\n", " ") + err
    (tmp_path / "junk.zip").write_bytes(b"not a zip")
    code, _, err = run_cli(monkeypatch, capsys, "validate", "kitti15", str(tmp_path / "junk.zip"))
    assert code == 1 and "not a readable zip" in err and "Traceback" not in err


def test_a_dry_run_of_submit_is_reported_incomplete(tmp_path, monkeypatch, capsys):
    fixtures.kitti_test_tree(tmp_path / "k15", "kitti15", 2)
    code, _, err = run_cli(monkeypatch, capsys, "submit", "kitti15", str(tmp_path / "k15"), "--model", "sgbm", "--limit", "2",
                           "--out", str(tmp_path / "dry.zip"))
    assert code == 0, err
    findings = validate_zip(BENCHMARKS["kitti15"], tmp_path / "dry.zip", tmp_path / "k15")
    assert verdict(findings) == {"frames": False, "other files": True, "16-bit gray PNGs": True, "image sizes": True}


def _patched_member(path, name: str, edit) -> None:
    """Edit the bytes of member ``name`` in place (its local header stays): ``edit(data) -> data``
    of the same length, so the zip's directory still points at it."""
    with zipfile.ZipFile(path) as z:
        info = z.getinfo(name)
    raw = bytearray(path.read_bytes())
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    raw[start:start + info.compress_size] = edit(bytes(raw[start:start + info.compress_size]))
    path.write_bytes(bytes(raw))


def _set_encrypted_flag(path, name: str) -> None:
    """Set bit 0 ("encrypted") of ``name``'s central-directory flags, which readers go by."""
    raw = bytearray(path.read_bytes())
    entry = raw.index(b"PK\x01\x02")
    while True:
        n = int.from_bytes(raw[entry + 28:entry + 30], "little")
        if raw[entry + 46:entry + 46 + n] == name.encode():
            raw[entry + 8] |= 1
            path.write_bytes(bytes(raw))
            return
        entry = raw.index(b"PK\x01\x02", entry + 4)


def test_bombs_and_corrupt_members_are_bounded_and_reported(tmp_path, monkeypatch, capsys):
    import struct
    import time

    from stereorisk.evaluation.kitti import MAX_INFLATED_BYTES, SubmissionError, max_entries

    b = BENCHMARKS["kitti15"]
    # entries: counted before any name is compared (a 100k-entry zip was O(n^2))
    many = tmp_path / "many.zip"
    with zipfile.ZipFile(many, "w") as z:
        for i in range(max_entries(b) + 1):
            z.writestr(f"x/{i}", b"")
    t0 = time.perf_counter()
    with pytest.raises(SubmissionError, match="entries"):
        validate_zip(b, many)
    assert time.perf_counter() - t0 < 30  # generous: the refusal reads the directory only
    # declared inflation: 20 maps of 60 MiB of zeros deflate to ~1 MB in all
    bomb = tmp_path / "bomb.zip"
    zeros = b"\0" * (60 << 20)
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as z:
        for i in range(20):
            z.writestr(b.member.format(name=f"{i:06d}_10.png"), zeros)
    assert bomb.stat().st_size < 2 << 20 and 20 * len(zeros) > MAX_INFLATED_BYTES
    with pytest.raises(SubmissionError, match="inflate to"):
        validate_zip(b, bomb)
    # corrupt members: a CRC mismatch, a broken deflate stream, an encrypted flag, a huge PNG header
    names = [b.member.format(name=f"{i:06d}_10.png") for i in range(4)]
    huge = b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + struct.pack(">IIBBBBB", 60000, 60000, 16, 0, 0, 0, 0)
    stored = make_zip(tmp_path / "stored.zip", "kitti15", edit=lambda m: m.update({names[3]: huge}))
    _patched_member(stored, names[0], lambda d: d[:-8] + bytes(x ^ 0xFF for x in d[-8:]))  # CRC fails
    deflated = tmp_path / "deflated.zip"
    with zipfile.ZipFile(stored) as zin, zipfile.ZipFile(deflated, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            zout.writestr(info.filename, png16(40, 70) if info.filename == names[0] else zin.read(info))
    _patched_member(deflated, names[1], lambda d: b"\xff" * len(d))  # not a deflate stream
    _set_encrypted_flag(deflated, names[2])
    for zpath, broken in ((stored, [names[0], names[3]]), (deflated, [names[1], names[2], names[3]])):
        row = {f.check: f for f in validate_zip(b, zpath)}["16-bit gray PNGs"]
        assert not row.ok and f"{len(broken)} not" in row.detail, row.detail
        code, out, err = run_cli(monkeypatch, capsys, "validate", "kitti15", str(zpath))
        assert code == 1 and "Traceback" not in out + err


def test_the_entry_count_is_read_from_the_end_record_before_the_directory(tmp_path, monkeypatch, capsys):
    """Issue 53, class 9: ``zip_entry_count`` reads the end-of-central-directory record (and ZIP64's)
    as zipfile counts, and a zip declaring 600,000 entries is refused by that count alone: its
    central directory (here: none at all) is never parsed."""
    import struct

    from stereorisk.evaluation.kitti import zip_entry_count

    for n in (3, 70_000):  # 70,000 > 65,535: zipfile writes the ZIP64 records
        path = tmp_path / f"z{n}.zip"
        with zipfile.ZipFile(path, "w") as z:
            for i in range(n):
                z.writestr(f"{i}", b"")
        with zipfile.ZipFile(path) as z:
            assert zip_entry_count(path) == len(z.infolist()) == n
    # a ZIP64 end record declaring 600,000 entries, a locator, a classic end record saying 0xFFFF
    zip64_end = b"PK\x06\x06" + struct.pack("<QHHIIQQQQ", 44, 45, 45, 0, 0, 600_000, 600_000, 0, 0)
    locator = b"PK\x06\x07" + struct.pack("<IQI", 0, 0, 1)
    end = b"PK\x05\x06" + struct.pack("<HHHHIIH", 0, 0, 0xFFFF, 0xFFFF, 0xFFFFFFFF, 0xFFFFFFFF, 0)
    crafted = tmp_path / "many.zip"
    crafted.write_bytes(zip64_end + locator + end)
    assert zip_entry_count(crafted) == 600_000
    rc, text, err = run_cli(monkeypatch, capsys, "validate", "kitti15", str(crafted))
    flat = " ".join((text + err).split())
    assert rc != 0 and "600,000 entries" in flat and "Traceback" not in flat, flat
