"""``infer`` on videos (two files or one side-by-side file) and ``--video``: per-frame maps, one
colour scale for every frame, one-line errors; checked with SGBM on planes of known disparity."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from stereorisk.colormap import disparity_to_color

from . import fixtures
from .test_bad_inputs import run_cli

SHIFTS = (6, 7, 8)


def write_videos(root: Path) -> None:
    """Three frames of a textured plane at 6, 7 and 8 px: ``l.avi``, ``r.avi`` and ``sbs.avi`` (MJPG)."""
    rng = np.random.default_rng(0)
    fourcc = cv2.VideoWriter_fourcc(*"MJPG")
    writers = {n: cv2.VideoWriter(str(root / n), fourcc, 5, size) for n, size in
               (("l.avi", (128, 64)), ("r.avi", (128, 64)), ("sbs.avi", (256, 64)))}
    for shift in SHIFTS:
        wide = cv2.GaussianBlur(fixtures.rgb(rng, 64, 140), (3, 3), 0)
        left, right = wide[:, :128], wide[:, shift:128 + shift]
        writers["l.avi"].write(np.ascontiguousarray(left))
        writers["r.avi"].write(np.ascontiguousarray(right))
        writers["sbs.avi"].write(np.concatenate([left, right], axis=1))
    for w in writers.values():
        w.release()


def maps(folder: Path) -> list[np.ndarray]:
    return [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in sorted(folder.glob("*_disp.pfm"))]


def test_two_videos_and_side_by_side_give_per_frame_maps_and_a_fixed_scale_video(tmp_path, monkeypatch, capsys):
    write_videos(tmp_path)
    code, out, err = run_cli(monkeypatch, capsys, "infer", str(tmp_path / "l.avi"), str(tmp_path / "r.avi"), "--model", "sgbm",
                             "--format", "pfm", "--video", str(tmp_path / "v.mp4"), "--out", str(tmp_path / "two"))
    assert code == 0, err
    code, out, err = run_cli(monkeypatch, capsys, "infer", str(tmp_path / "sbs.avi"), "--sbs", "--model", "sgbm",
                             "--format", "pfm", "--out", str(tmp_path / "one"))
    assert code == 0, err
    two, one = maps(tmp_path / "two" / "l"), maps(tmp_path / "one" / "sbs")
    inner = (slice(8, -8), slice(40, -8))  # where SGBM matches (the left border has no partner)
    assert [round(float(np.median(m[inner]))) for m in two] == list(SHIFTS)
    assert all(np.array_equal(a, b) for a, b in zip(one, two))  # the same frames either way
    cap = cv2.VideoCapture(str(tmp_path / "v.mp4"))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB).astype(np.float32))
    assert len(frames) == 3 and frames[0].shape == (64, 128, 3)
    for frame, disp in zip(frames, two):  # coloured on 0-192 px in every frame, not on each frame's own max
        fixed = np.abs(frame - disparity_to_color(disp, 192.0)).mean()
        own = np.abs(frame - disparity_to_color(disp, None)).mean()
        assert fixed < 12 and own > 3 * fixed, (fixed, own)


def test_video_errors_are_one_line(tmp_path, monkeypatch, capsys):
    write_videos(tmp_path)
    cases = [
        (["infer", str(tmp_path / "l.avi"), "--model", "sgbm"], "pass the right view's video too, or --sbs"),
        (["infer", str(tmp_path / "l.avi"), str(tmp_path / "sbs.avi"), "--model", "sgbm"], "differ; pass the two views"),
        (["infer", str(tmp_path / "l.avi"), str(tmp_path / "r.avi"), "--model", "sgbm", "--video", str(tmp_path / "v.avi")],
         "written as .mp4"),
    ]
    (tmp_path / "bad.mp4").write_bytes(b"not a video")
    cases.append((["infer", str(tmp_path / "bad.mp4"), "--sbs", "--model", "sgbm"], "cannot open it as a video"))
    for args, words in cases:
        code, _, err = run_cli(monkeypatch, capsys, *args, "--out", str(tmp_path / "o"))
        assert code == 1 and words in err and "Traceback" not in err, (args, err)
    assert not (tmp_path / "v.avi").exists() and not list(tmp_path.glob("*.tmp*"))


def test_a_header_declaring_more_frames_than_the_file_holds_is_refused(tmp_path, monkeypatch, capsys):
    import struct
    import time

    writer = cv2.VideoWriter(str(tmp_path / "v.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for i in range(3):
        writer.write(np.full((48, 64, 3), 40 * i, np.uint8))
    writer.release()
    raw = bytearray((tmp_path / "v.avi").read_bytes())
    main = raw.index(b"avih") + 8  # MainAVIHeader.dwTotalFrames at +16
    raw[main + 16:main + 20] = struct.pack("<I", 999_999)
    stream = raw.index(b"strh") + 8  # AVIStreamHeader.dwLength at +32
    raw[stream + 32:stream + 36] = struct.pack("<I", 999_999)
    (tmp_path / "lie.avi").write_bytes(bytes(raw))
    assert cv2.VideoCapture(str(tmp_path / "lie.avi")).get(cv2.CAP_PROP_FRAME_COUNT) == 999_999  # OpenCV believes it
    t0 = time.perf_counter()
    code, out, err = run_cli(monkeypatch, capsys, "infer", str(tmp_path / "lie.avi"), "--sbs", "--model", "sgbm",
                             "--out", str(tmp_path / "o"))
    assert code == 1 and "more than the file can hold" in err and time.perf_counter() - t0 < 30, err
    assert not any((tmp_path / "o").rglob("*.png"))


def test_the_colour_video_never_replaces_an_input_and_stays_under_out(tmp_path, monkeypatch, capsys):
    write_videos(tmp_path)
    left, right = tmp_path / "l.mp4", tmp_path / "r.avi"  # an input named as --video must be
    left.write_bytes((tmp_path / "l.avi").read_bytes())  # (OpenCV reads the container, not the name)
    before = left.read_bytes()
    code, _, err = run_cli(monkeypatch, capsys, "infer", str(left), str(right), "--model", "sgbm", "--out", str(tmp_path / "o"),
                           "--video", str(left), "--force")
    assert code == 1 and "is one of the inputs" in err and left.read_bytes() == before
    dots = tmp_path / "...mp4"  # stem "..": its frames must not be written above --out
    dots.write_bytes((tmp_path / "l.avi").read_bytes())
    code, _, err = run_cli(monkeypatch, capsys, "infer", str(dots), str(right), "--model", "sgbm", "--out", str(tmp_path / "o2" / "x"))
    assert code == 0, err
    assert not list((tmp_path / "o2").glob("*.png")) and list((tmp_path / "o2" / "x" / "video").glob("*_disp.png"))


def test_a_video_holding_fewer_frames_than_declared_ends_cleanly_at_its_last(tmp_path, monkeypatch, capsys):
    import struct

    write_videos(tmp_path)
    raw = bytearray((tmp_path / "sbs.avi").read_bytes())
    for chunk, offset in ((b"avih", 16), (b"strh", 32)):  # total frames, stream length: 3 -> 10
        at = raw.index(chunk) + 8 + offset
        raw[at:at + 4] = struct.pack("<I", 10)
    (tmp_path / "short.avi").write_bytes(bytes(raw))
    code, out, err = run_cli(monkeypatch, capsys, "infer", str(tmp_path / "short.avi"), "--sbs", "--model", "sgbm",
                             "--out", str(tmp_path / "o"), "--video", str(tmp_path / "o.mp4"))
    assert code == 0 and "declares 10 frames and holds 3" in err, out + err
    assert sorted(p.name for p in (tmp_path / "o" / "short").iterdir()) == [f"{i:06d}_{k}.png" for i in range(3)
                                                                            for k in ("color", "disp")]
    frames = cv2.VideoCapture(str(tmp_path / "o.mp4"))
    assert frames.get(cv2.CAP_PROP_FRAME_COUNT) == 3 and "wrote" in out and "(3 frames" in out


def test_a_videos_first_frame_is_checked_and_every_frame_still_runs(tmp_path, monkeypatch, capsys):
    """Views swapped in a recording: the first frame warns with the fix (read by readers of its own,
    so the run's maps are every frame's, as without the check)."""
    from .test_doctor import plane

    left, right = plane(12, 128, 256)
    fourcc = cv2.VideoWriter_fourcc(*"MJPG")
    for name, view in (("l.avi", left), ("r.avi", right)):
        writer = cv2.VideoWriter(str(tmp_path / name), fourcc, 5, (256, 128))
        for _ in range(2):
            writer.write(np.ascontiguousarray(view[..., ::-1]))
        writer.release()
    runs = {}
    for k, (a, b, extra) in enumerate((("l", "r", []), ("r", "l", []), ("r", "l", ["--no-check"]))):
        code, out, err = run_cli(monkeypatch, capsys, "infer", str(tmp_path / f"{a}.avi"), str(tmp_path / f"{b}.avi"), "--model",
                                 "sgbm", "--sgbm-range", "32", "--format", "pfm", *extra, "--out", str(tmp_path / str(k)))
        warnings = [ln for ln in err.splitlines() if ln.startswith("warning")]
        assert code == 0, err
        runs[k] = (warnings, maps(tmp_path / str(k) / a))
    assert runs[0][0] == [] and runs[2][0] == []
    assert len(runs[1][0]) == 1 and "--swap" in runs[1][0][0], runs[1][0]
    assert len(runs[1][1]) == 2 and all(np.array_equal(x, y) for x, y in zip(runs[1][1], runs[2][1]))
