"""``stereorisk validate``: zips in the servers' layout pass, each way a server rejects one is found."""

from __future__ import annotations

import zipfile

import cv2
import numpy as np
import pytest

from stereorisk.submit import BENCHMARKS, validate_zip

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
