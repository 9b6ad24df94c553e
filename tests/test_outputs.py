"""What a run writes: a file another process creates meanwhile is never replaced, a failed final
rename and SIGTERM leave no temporary file, and paths are printed as they are (rich markup and
non-UTF-8 names included)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from stereorisk.io import atomic_path

from . import fixtures

EXE = Path(sys.executable).with_name("stereorisk")


def _pair(folder: Path, name: str = "l.png") -> tuple[Path, Path]:
    img = fixtures.rgb(np.random.default_rng(0), 40, 70)
    fixtures.write_rgb(folder / name, img)
    fixtures.write_rgb(folder / f"r_{name}", np.roll(img, -3, axis=1))
    return folder / name, folder / f"r_{name}"


def test_exclusive_write_never_replaces_a_file_created_meanwhile(tmp_path: Path) -> None:
    final = tmp_path / "x.npy"
    with pytest.raises(FileExistsError):
        with atomic_path(final, exclusive=True) as tmp:
            tmp.write_bytes(b"ours")
            final.write_bytes(b"theirs")  # another process got there first
    assert final.read_bytes() == b"theirs"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.npy"]
    with atomic_path(tmp_path / "y.npy", exclusive=True) as tmp:
        tmp.write_bytes(b"ours")
    assert (tmp_path / "y.npy").read_bytes() == b"ours" and sorted(p.name for p in tmp_path.iterdir()) == ["x.npy", "y.npy"]


def test_a_second_run_into_the_same_folder_is_detected(ckpt: Path, tmp_path: Path, monkeypatch, capsys) -> None:
    """Both runs pass the 'exists' check; the one that writes second fails and replaces nothing."""
    import stereorisk.infer.request as sinfer
    from stereorisk.cli import app as cli

    left, right = _pair(tmp_path / "in")
    out = tmp_path / "out"
    real = sinfer.check_targets

    def then_another_run_writes(pairs, targets, force):
        real(pairs, targets, force)
        out.mkdir(exist_ok=True)
        (out / "l_disp.npy").write_bytes(b"the other run's")

    monkeypatch.setattr(sinfer, "check_targets", then_another_run_writes)
    monkeypatch.setattr(sys, "argv", ["stereorisk", "infer", str(left), str(right), "--model", str(ckpt), "--out", str(out),
                                      "--format", "npy"])
    with pytest.raises(SystemExit) as stop:
        cli.main()
    err = capsys.readouterr().err
    assert stop.value.code == 1 and "another run writes into" in err, err
    assert (out / "l_disp.npy").read_bytes() == b"the other run's"
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_sigterm_during_infer_leaves_only_complete_files(ckpt: Path, tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    for i in range(300):
        img = fixtures.rgb(rng, 64, 96)
        fixtures.write_rgb(tmp_path / "L" / f"{i:04d}.png", img)
        fixtures.write_rgb(tmp_path / "R" / f"{i:04d}.png", img)
    out = tmp_path / "out"
    p = subprocess.Popen([str(EXE), "infer", str(tmp_path / "L"), str(tmp_path / "R"), "--model", str(ckpt), "--out", str(out),
                          "--format", "npy,pfm"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while (not out.exists() or len(list(out.iterdir())) < 6) and p.poll() is None and time.time() - t0 < 300:
        time.sleep(0.05)
    assert p.poll() is None, "infer finished before it could be terminated"
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 143 and "terminated" in err and "Traceback" not in err, err
    files = list(out.iterdir())
    assert files and not [f for f in files if f.name.startswith(".")]
    for f in files:  # every file left is complete
        if f.suffix == ".npy":
            assert np.load(f).shape == (64, 96)


def test_paths_with_markup_and_emoji_codes_print_as_they_are(ckpt: Path, tmp_path: Path) -> None:
    folder = tmp_path / "a[/]b [red]c :smile:"
    left, right = _pair(folder)
    r = subprocess.run([str(EXE), "infer", str(left), str(right), "--model", str(ckpt), "--out", str(folder / "o"),
                        "--format", "npy"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    squeeze = lambda t: "".join(t.split())  # noqa: E731  (rich may wrap a long path at a space)
    assert squeeze(f"wrote {folder / 'o' / 'l_disp.npy'}") in squeeze(r.stdout), r.stdout
    r = subprocess.run([str(EXE), "infer", str(folder / "missing [bold].png"), str(right), "--model", str(ckpt)],
                       capture_output=True, text=True)
    assert r.returncode == 1 and "missing [bold].png" in r.stderr and "Traceback" not in r.stderr, r.stderr


@pytest.mark.skipif(sys.platform != "linux", reason="needs a file system that takes arbitrary bytes as names")
def test_a_non_utf8_file_name_prints_under_a_strict_utf8_stdout(ckpt: Path, tmp_path: Path) -> None:
    raw = os.fsencode(str(tmp_path)) + b"/bild_\xff.png"
    img = fixtures.rgb(np.random.default_rng(2), 40, 70)
    import cv2

    ok, buf = cv2.imencode(".png", img)
    with open(raw, "wb") as f:
        f.write(buf.tobytes())
    env = {**os.environ, "PYTHONIOENCODING": "utf-8:strict"}
    name = os.fsdecode(raw)
    r = subprocess.run([str(EXE), "infer", name, name, "--model", str(ckpt), "--out", str(tmp_path / "o"), "--format", "npy"],
                       capture_output=True, env=env)
    assert r.returncode == 0, r.stderr.decode(errors="replace")
    assert os.listdir(os.fsencode(str(tmp_path / "o"))) == [b"bild_\xff_disp.npy"]
    assert b"bild_\\udcff_disp.npy" in r.stdout
