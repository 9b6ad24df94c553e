"""Rig and calibration files as an attacker or a careless user writes them (issue 53, classes 1, 2
and 4): YAML anchors and aliases of any name, documents of too many values, numbers that fit no
float or int, and ZED files whose values reference each other. Each crafted file, made here, goes
through ``stereorisk infer --rectify`` in a process of its own under a memory limit and a time
limit: one line on stderr, a non-zero exit, no traceback, nothing written."""

from __future__ import annotations

import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from . import fixtures
from .test_rig import KALIBR, ZED

MEMORY_LIMIT = 3 << 30  # the billion-laughs camchain asked for 3.5 GB before the fix
TIME_LIMIT_S = 60  # the nested ZED references ran until killed


def _limited() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))


def _rectify(tmp_path: Path, rig: Path, size: tuple[int, int] = (752, 480)) -> tuple[int, str, float]:
    """``infer L R --rectify RIG --model sgbm``: exit code, stderr and seconds; asserts nothing was written."""
    w, h = size
    img = fixtures.rgb(np.random.default_rng(0), h, w)
    for name in ("l.png", "r.png"):
        fixtures.write_rgb(tmp_path / name, img)
    out = tmp_path / "out"
    exe = shutil.which("stereorisk", path=str(Path(sys.executable).parent))
    t0 = time.perf_counter()
    r = subprocess.run([exe, "infer", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", "sgbm", "--rectify",
                        str(rig), "--no-check", "--out", str(out)], capture_output=True, text=True,
                       timeout=TIME_LIMIT_S, preexec_fn=_limited)
    seconds = time.perf_counter() - t0
    assert not out.exists() or not any(out.iterdir()), "a refused rig wrote files"
    return r.returncode, r.stderr, seconds


def _rectify_here(tmp_path: Path, rig: Path, monkeypatch, capsys, size: tuple[int, int] = (752, 480)) -> tuple[int, str]:
    """:func:`_rectify` in this process (for inputs that cannot hang or allocate): exit code, stderr."""
    from .test_bad_inputs import run_cli

    w, h = size
    img = fixtures.rgb(np.random.default_rng(0), h, w)
    for name in ("l.png", "r.png"):
        fixtures.write_rgb(tmp_path / name, img)
    out = tmp_path / "out"
    rc, _, err = run_cli(monkeypatch, capsys, "infer", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", "sgbm",
                         "--rectify", str(rig), "--no-check", "--out", str(out))
    assert not out.exists() or not any(out.iterdir()), "a refused rig wrote files"
    return rc, err


def _assert_one_line(rc: int, err: str, *words: str) -> None:
    """A non-zero exit, no traceback and one ``error:`` line (beside what the run reports as it starts)."""
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert rc != 0 and "Traceback" not in err, err[-2000:]
    assert len(lines) == 1, err[-2000:]
    for w in words:
        assert w in lines[0], (w, lines[0])


@pytest.mark.parametrize("anchor", ["-a", "a"])  # "-a": what the old text filter let through
def test_yaml_anchors_of_any_name_are_refused_before_they_expand(tmp_path: Path, anchor: str) -> None:
    """A 1 KB camchain of nested aliases (9 levels of 10: 10^9 values once expanded)."""
    levels = [f"l0: &{anchor}0 [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]"]
    levels += [f"l{i}: &{anchor}{i} [" + ", ".join([f"*{anchor}{i - 1}"] * 10) + "]" for i in range(1, 10)]
    bomb = tmp_path / "camchain.yaml"
    bomb.write_text(KALIBR + "\n".join(levels) + "\n")
    assert bomb.stat().st_size < 2048
    rc, err, seconds = _rectify(tmp_path, bomb)
    _assert_one_line(rc, err, "anchors or aliases")
    assert seconds < TIME_LIMIT_S / 2


def test_a_yaml_document_of_too_many_values_is_refused(tmp_path: Path, monkeypatch, capsys) -> None:
    many = tmp_path / "camchain.yaml"
    many.write_text(KALIBR + "extra: [" + ", ".join(["0"] * 30_000) + "]\n")
    rc, err = _rectify_here(tmp_path, many, monkeypatch, capsys)
    _assert_one_line(rc, err, "YAML values")


@pytest.mark.parametrize(("old", "new"), [
    ("resolution: [752, 480]\n  rostopic: /cam0", "resolution: [.inf, 128]\n  rostopic: /cam0"),
    ("intrinsics: [458.654,", "intrinsics: [" + "9" * 400 + ","),
    ("resolution: [752, 480]\n  rostopic: /cam0", "resolution: [" + "7" * 400 + ", 480]\n  rostopic: /cam0"),
])
def test_numbers_that_fit_no_field_are_one_line(tmp_path: Path, old: str, new: str, monkeypatch, capsys) -> None:
    assert old in KALIBR
    rig = tmp_path / "camchain.yaml"
    rig.write_text(KALIBR.replace(old, new, 1))
    rc, err = _rectify_here(tmp_path, rig, monkeypatch, capsys)
    _assert_one_line(rc, err, "camchain.yaml")


def test_zed_values_are_read_as_written_not_interpolated(tmp_path: Path) -> None:
    """1 KB of nested ``%(name)s`` references: configparser's default interpolation expands them
    without bound; read as text they are simply not numbers."""
    refs = "\n".join(f"v{i}=" + "%(v" + str(i + 1) + ")s" * 8 for i in range(40)) + "\nv40=1\n"
    conf = tmp_path / "SN1.conf"
    conf.write_text(ZED.replace("fx=700.819", "fx=%(v0)s", 1).replace("[LEFT_CAM_HD]\n", "[LEFT_CAM_HD]\n" + refs, 1))
    rc, err, seconds = _rectify(tmp_path, conf, size=(1280, 720))
    _assert_one_line(rc, err, "SN1.conf")
    assert seconds < TIME_LIMIT_S / 2
    # and a ZED file whose numbers do not fit a float
    conf.write_text(ZED.replace("fx=700.819", "fx=" + "9" * 400, 1))
    rc, err, _ = _rectify(tmp_path, conf, size=(1280, 720))
    _assert_one_line(rc, err, "SN1.conf")


def test_a_rig_declaring_a_huge_size_is_refused_before_anything_is_allocated(tmp_path: Path) -> None:
    """Class 3: a 30000x30000 rig (its maps: 14 GB) is refused by the pixel cap; one under the cap but
    not the pair's size is compared with the pair before any map is built (under a 3 GB limit)."""
    import dataclasses

    from stereorisk.camera.rig import write_rig
    from stereorisk.camera.rigfiles import read_rig

    (tmp_path / "camchain.yaml").write_text(KALIBR)
    rig = read_rig(tmp_path / "camchain.yaml")
    write_rig(tmp_path / "huge.yaml", dataclasses.replace(rig, size=(30000, 30000)))
    rc, err, _ = _rectify(tmp_path, tmp_path / "huge.yaml")
    _assert_one_line(rc, err, "MP limit")
    write_rig(tmp_path / "big.yaml", dataclasses.replace(rig, size=(12000, 8000)))  # 96 MP: 1.5 GB of maps
    rc, err, _ = _rectify(tmp_path, tmp_path / "big.yaml")
    _assert_one_line(rc, err, "12000x8000")


@pytest.mark.parametrize(("change", "words"), [
    ("K1 zeros", "K1's focal lengths"),
    ("focal 1e300", "focal lengths"),
    ("P zeros", "singular rectification"),
    ("R1 not a rotation", "R1 is not a rotation"),
])
def test_rig_contents_are_held_to_the_calib_checks(tmp_path: Path, change: str, words: str, monkeypatch, capsys) -> None:
    """Class 5: each rig file holds a value no camera has; one line naming it (exit 0 on garbage
    views, or an OpenCV traceback, before)."""
    import dataclasses

    from stereorisk.camera.rig import write_rig
    from stereorisk.camera.rigfiles import read_rig

    (tmp_path / "camchain.yaml").write_text(KALIBR)
    rig = read_rig(tmp_path / "camchain.yaml")
    k1 = rig.K1.copy()
    k1[0, 0] = k1[1, 1] = 1e300
    edits = {"K1 zeros": {"K1": np.zeros((3, 3))}, "focal 1e300": {"K1": k1},
             "P zeros": {"P1": np.zeros((3, 4)), "P2": np.zeros((3, 4))}, "R1 not a rotation": {"R1": 2 * rig.R1}}[change]
    write_rig(tmp_path / "bad.yaml", dataclasses.replace(rig, **edits))
    rc, err = _rectify_here(tmp_path, tmp_path / "bad.yaml", monkeypatch, capsys)
    _assert_one_line(rc, err, words)


def test_calibrate_refuses_views_that_repeat_one_pose(tmp_path: Path, monkeypatch, capsys) -> None:
    """Class 6: six copies of one board view gave a focal length of 8.8e9 px and a 13,718 km baseline
    with exit 0; now one line that says how many distinct poses there are and what to vary."""
    from . import rig_views

    name, left, right = rig_views.board_views(rig_views.known_rig(), 1)[0]
    for k in range(6):
        for side, img in (("left", left), ("right", right)):
            (tmp_path / side).mkdir(exist_ok=True)
            assert cv2.imwrite(str(tmp_path / side / f"view{k}.png"), img)
    from .test_bad_inputs import run_cli

    rc, _, err = run_cli(monkeypatch, capsys, "calibrate", str(tmp_path / "left"), str(tmp_path / "right"), "--board", "9x6",
                         "--square", "0.03", "--out", str(tmp_path / "rig.yaml"))
    _assert_one_line(rc, err, "1 distinct pose", "tilt the board")
    assert not (tmp_path / "rig.yaml").exists()


def _infer_ray(tmp_path: Path, out: Path, *extra: str) -> tuple[int, str, float]:
    """``infer L R --out OUT --ray [extra]`` in a process of its own under the limits."""
    img = fixtures.rgb(np.random.default_rng(0), 64, 96)
    for name in ("l.png", "r.png"):
        fixtures.write_rgb(tmp_path / name, img)
    exe = shutil.which("stereorisk", path=str(Path(sys.executable).parent))
    t0 = time.perf_counter()
    r = subprocess.run([exe, "infer", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", "sgbm", "--out", str(out),
                        "--no-check", "--ray", *extra], capture_output=True, text=True, timeout=TIME_LIMIT_S, preexec_fn=_limited)
    return r.returncode, r.stderr, time.perf_counter() - t0


def _infer_ray_here(tmp_path: Path, out: Path | str, monkeypatch, capsys, *extra: str) -> tuple[int, str]:
    """:func:`_infer_ray` in this process, for manifests that are read bounded whatever they hold."""
    from .test_bad_inputs import run_cli

    img = fixtures.rgb(np.random.default_rng(0), 64, 96)
    for name in ("l.png", "r.png"):
        fixtures.write_rgb(tmp_path / name, img)
    rc, _, err = run_cli(monkeypatch, capsys, "infer", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", "sgbm",
                         "--out", str(out), "--no-check", "--ray", *extra)
    return rc, err


@pytest.mark.parametrize("kind", ["dev-zero", "fifo", "sparse", "nested"])
def test_a_resume_manifest_is_read_as_a_bounded_regular_file(tmp_path: Path, kind: str, monkeypatch, capsys) -> None:
    """Class 7: before Ray starts, with or without --resume, the manifest is a regular file read
    bounded, with a nesting limit (a MemoryError, a hang, a 20 GB read, a RecursionError before).
    The device and the FIFO run in a process of their own under the limits."""
    import os

    pytest.importorskip("ray")
    out = tmp_path / "out"
    out.mkdir()
    manifest = out / "infer-manifest.json"
    if kind == "dev-zero":
        manifest.symlink_to("/dev/zero")
    elif kind == "fifo":
        os.mkfifo(manifest)
    elif kind == "sparse":
        with open(manifest, "wb") as f:
            f.truncate(20 << 30)
    else:
        manifest.write_text("[" * 100_000 + "]" * 100_000)
    if kind in ("dev-zero", "fifo"):
        for extra in ((), ("--resume",)):
            rc, err, seconds = _infer_ray(tmp_path, out, *extra)
            _assert_one_line(rc, err, "infer-manifest.json")
            assert seconds < TIME_LIMIT_S / 2
    else:
        rc, err = _infer_ray_here(tmp_path, out, monkeypatch, capsys, "--resume")
        _assert_one_line(rc, err, "infer-manifest.json")


def test_another_jobs_manifest_is_refused_without_echoing_it_whole(tmp_path: Path, monkeypatch, capsys) -> None:
    import json

    pytest.importorskip("ray")
    out = tmp_path / "out"
    out.mkdir()
    (out / "infer-manifest.json").write_text(json.dumps({"kind": "stereorisk infer --ray manifest", "done": [],
                                                         "job": {"model": "x" * 20_000_000, "pairs": 1}}))
    rc, err = _infer_ray_here(tmp_path, out, monkeypatch, capsys, "--resume")
    _assert_one_line(rc, err, "another job")
    assert len(err) < 1000


def test_an_object_store_that_never_answers_is_one_line_within_its_deadline(tmp_path: Path, monkeypatch, capsys) -> None:
    """Class 8: a ``gs://`` --out with no network or credentials hung (pyarrow's GCS client retries for
    minutes); now its first request has a deadline and the error names the scheme and what to check.
    Here the deadline is 2 s; either the store fails fast or it is cut off at the deadline."""
    pytest.importorskip("ray")
    pytest.importorskip("pyarrow")
    from stereorisk.infer.ray import store as cluster

    monkeypatch.setattr(cluster, "STORE_TIMEOUT_S", 2.0)
    t0 = time.perf_counter()
    rc, err = _infer_ray_here(tmp_path, "gs://stereorisk-no-such-bucket/out", monkeypatch, capsys)
    _assert_one_line(rc, err, "gs://", "credentials")
    assert time.perf_counter() - t0 < 30


def test_calibrate_checks_its_output_before_the_work(tmp_path: Path, monkeypatch, capsys) -> None:
    """Class 6: a dangling link as --out was found only after the whole calibration ran."""
    from .test_bad_inputs import run_cli

    (tmp_path / "rig.yaml").symlink_to(tmp_path / "nowhere" / "rig.yaml")
    rc, _, err = run_cli(monkeypatch, capsys, "calibrate", str(tmp_path / "no-left"), str(tmp_path / "no-right"),
                         "--board", "9x6", "--square", "0.03", "--out", str(tmp_path / "rig.yaml"))
    _assert_one_line(rc, err, "dangling symbolic link")  # before the (missing) views are even looked at
