"""The bad-input matrix: the real command line (``stereorisk.cli.app.main``, as the console script
runs it) against bad inputs across all commands. For each: the documented exit code (2 usage, 1
runtime), a one-line message naming the problem, no traceback, and no partial output left behind.
A few inputs that look odd but are valid (gray, RGBA, 16-bit images; non-ASCII and space paths)
must work."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
import torch

from stereorisk.cli import app as cli

from . import fixtures

EXE = Path(sys.executable).with_name("stereorisk")


def run_cli(monkeypatch, capsys, *args: str) -> tuple[int, str, str]:
    monkeypatch.setattr(sys, "argv", ["stereorisk", *args])
    with pytest.raises(SystemExit) as stop:
        cli.main()
    out = capsys.readouterr()
    return int(stop.value.code or 0), out.out, out.err


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("bad")
    ckpt = fixtures.tiny_checkpoint(root / "tiny.pt")
    rng = np.random.default_rng(0)
    left = fixtures.rgb(rng, 40, 70)
    files = {"ckpt": ckpt, "left": root / "l.png", "right": root / "r.png"}
    fixtures.write_rgb(files["left"], left)
    fixtures.write_rgb(files["right"], np.roll(left, -3, axis=1))
    fixtures.write_rgb(root / "wide.png", fixtures.rgb(rng, 40, 72))
    fixtures.write_rgb(root / "tiny.png", fixtures.rgb(rng, 10, 10))
    (root / "empty.png").write_bytes(b"")
    (root / "text.png").write_text("this is not an image\n")
    (root / "trunc.png").write_bytes(files["left"].read_bytes()[:60])
    (root / "a folder").mkdir()
    gray, rgba, u16 = (root / n for n in ("gray.png", "rgba.png", "u16.png"))
    cv2.imwrite(str(gray), cv2.cvtColor(left, cv2.COLOR_RGB2GRAY))
    cv2.imwrite(str(rgba), cv2.cvtColor(left, cv2.COLOR_RGB2BGRA))
    cv2.imwrite(str(u16), cv2.cvtColor(left, cv2.COLOR_RGB2BGR).astype(np.uint16) * 257)
    odd = root / "dir with space ü"
    odd.mkdir()
    fixtures.write_rgb(odd / "bild ü.png", left)
    torch.save({"weights": [1, 2, 3]}, root / "other.pt")
    onnx_path = root / "tiny.onnx"
    assert subprocess.run([str(EXE), "export", "--onnx", "--dynamic", "--checkpoint", str(ckpt), "--height", "64",
                           "--width", "96", "--out", str(root / "tiny")], capture_output=True).returncode == 0
    (root / "trunc.onnx").write_bytes(onnx_path.read_bytes()[:5000])
    proto = onnx.load(str(onnx_path))
    for p in proto.metadata_props:
        if p.key == "format_version":
            p.value = "7"
    onnx.save(proto, str(root / "future.onnx"))
    fixtures.kitti_test_tree(root / "k15_no3", "kitti15", 3)
    import shutil

    shutil.rmtree(root / "k15_no3/testing/image_3")
    fixtures.kitti_test_tree(root / "k15_hole", "kitti15", 200, skip=("image_2/000150_10.png",))
    fixtures.kitti15(root / "k15_half")
    (root / "k15_half/training/disp_occ_0/000001_10.png").unlink()
    ro = root / "readonly"
    ro.mkdir()
    os.chmod(ro, 0o555)
    files.update(root=root, onnx=onnx_path, odd=odd, gray=gray, rgba=rgba, u16=u16, ro=ro)
    return files


def cases(w: dict) -> list[tuple[str, list[str], int, str]]:
    r, L, R, M, O = w["root"], str(w["left"]), str(w["right"]), str(w["ckpt"]), str(w["root"] / "out")
    infer = lambda a, b, *x: ["infer", str(a), str(b), "--model", M, "--out", O, *x]  # noqa: E731
    return [
        ("missing file", infer(r / "nope.png", R), 1, "no such file"),
        ("a folder where a file is expected", infer(r / "a folder", R), 1, "is a folder but"),
        ("empty .png", infer(r / "empty.png", r / "empty.png"), 1, "not a readable image"),
        ("truncated .png", infer(r / "trunc.png", r / "trunc.png"), 1, "not a readable image"),
        ("text file named .png", infer(r / "text.png", r / "text.png"), 1, "not a readable image"),
        ("left and right of different sizes", infer(L, r / "wide.png"), 1, "differ in size"),
        ("images smaller than the minimum", infer(r / "tiny.png", r / "tiny.png"), 1, "smaller than the minimum"),
        ("truncated .onnx", ["infer", L, R, "--model", str(r / "trunc.onnx"), "--out", O], 1, "not a readable exported model"),
        ("a .pt that is a pickle of something else", ["infer", L, R, "--model", str(r / "other.pt"), "--out", O], 1, "not a stereorisk checkpoint"),
        ("a model with an unknown contract", ["infer", L, R, "--model", str(r / "future.onnx"), "--out", O], 1, "contract version 7"),
        ("a model file of an unknown type", ["infer", L, R, "--model", str(r / "text.png"), "--out", O], 1, "unsupported model file type"),
        ("--device cuda without CUDA (onnx)", ["infer", L, R, "--model", str(w["onnx"]), "--device", "cuda", "--out", O], 1, "--device cuda"),
        ("--device cuda without CUDA (checkpoint)", infer(L, R, "--device", "cuda"), 1, "--device cuda"),
        ("--device nonsense", infer(L, R, "--device", "tpu"), 2, "--device"),
        ("--iters 0", ["export", "--onnx", "--checkpoint", M, "--iters", "0"], 2, "--iters"),
        ("negative --steps", ["train", "--steps", "-5", "--out", O], 2, "--steps"),
        ("nonsense --format", infer(L, R, "--format", "jpeg"), 2, "--format"),
        ("nonsense --exporter", ["export", "--onnx", "--checkpoint", M, "--exporter", "magic"], 2, "--exporter"),
        ("nonsense eval dataset", ["eval", "middle-earth", "--model", M], 2, "choose one of"),
        ("nonsense submit benchmark", ["submit", "kitti99", str(r), "--model", M], 2, "kitti15 or kitti12"),
        ("KITTI tree with image_3 missing", ["submit", "kitti15", str(r / "k15_no3"), "--model", M, "--out", str(r / "a.zip")], 1, "incomplete"),
        ("KITTI tree with a pair missing", ["submit", "kitti15", str(r / "k15_hole"), "--model", M, "--out", str(r / "b.zip")], 1, "image_2/000150_10.png"),
        ("half-complete KITTI training folder", ["eval", "kitti15", str(r / "k15_half"), "--model", M], 1, "000001_10.png"),
        ("output in a read-only folder", ["infer", L, R, "--model", M, "--out", str(w["ro"] / "sub")], 1, "cannot create the folder"),
        ("zip into a missing folder", ["submit", "kitti15", str(r / "k15_hole"), "--model", M, "--limit", "2", "--out", str(r / "nowhere/x.zip")], 1, "does not exist"),
        ("a corrupt checkpoint to export", ["export", "--onnx", "--checkpoint", str(r / "trunc.png")], 1, "not a loadable stereorisk checkpoint"),
        ("--resume of a missing checkpoint", ["train", "--resume", str(r / "gone.pt")], 1, "no such checkpoint"),
        ("unknown --set field", ["train", "--set", "colour=1", "--out", O], 1, "--set"),
    ]


def test_bad_input_matrix(world: dict, monkeypatch, capsys) -> None:
    if os.geteuid() == 0:  # root ignores file permissions: simulate the read-only folder instead
        real = os.access
        monkeypatch.setattr(os, "access", lambda p, m, **k: False if str(p).startswith(str(world["ro"])) else real(p, m, **k))
        monkeypatch.setattr(Path, "mkdir", _readonly_mkdir(Path.mkdir, world["ro"]))
    table = cases(world)
    assert len(table) >= 25
    for name, args, code, message in table:
        if torch.cuda.is_available() and "cuda" in name:
            continue
        got, out, err = run_cli(monkeypatch, capsys, *args)
        text = (out + err).strip()
        assert got == code, f"{name}: exit {got}, expected {code}\n{text}"
        assert message in text, f"{name}: {message!r} not in {text!r}"
        assert "Traceback" not in text, name
        if code == 1:  # one error line, the last thing printed (an info line such as the provider may precede it)
            lines = err.strip().splitlines()
            assert [ln for ln in lines if "error:" in ln] == lines[-1:], f"{name}: not one line: {err!r}"
    leftovers = [p for p in world["root"].rglob("*") if p.name.startswith(".") and ".tmp" in p.name]
    assert not leftovers, leftovers
    out = world["root"] / "out"
    assert not out.exists() or not any(out.iterdir()), list(out.iterdir())
    assert not (world["root"] / "a.zip").exists() and not (world["root"] / "b.zip").exists()


def _readonly_mkdir(real, ro: Path):
    def mkdir(self, *a, **k):
        if str(self).startswith(str(ro)):
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return real(self, *a, **k)
    return mkdir


def test_debug_variable_shows_the_traceback(world: dict) -> None:
    env = {**os.environ, "STEREORISK_DEBUG": "1"}
    p = subprocess.run([str(EXE), "infer", str(world["root"] / "nope.png"), str(world["right"]), "--model",
                        str(world["ckpt"])], capture_output=True, text=True, env=env)
    assert p.returncode == 1 and "Traceback" in p.stderr


@pytest.mark.parametrize("kind", ["gray", "rgba", "u16", "odd"])
def test_odd_but_valid_inputs_work(kind: str, world: dict, monkeypatch, capsys, tmp_path: Path) -> None:
    left = world["odd"] / "bild ü.png" if kind == "odd" else world[kind]
    out = tmp_path / ("out dir ü" if kind == "odd" else "out")
    code, stdout, err = run_cli(monkeypatch, capsys, "infer", str(left), str(left), "--model", str(world["ckpt"]),
                                "--out", str(out), "--format", "npy")
    assert code == 0, err
    d = np.load(out / f"{left.stem}_disp.npy")
    assert d.shape == (40, 70) and np.isfinite(d).all()


def test_disk_full_leaves_no_partial_files(world: dict, monkeypatch, capsys, tmp_path: Path) -> None:
    import stereorisk.io as sio

    real = sio.atomic_path
    calls = {"n": 0}

    class Full:
        def __init__(self, final):
            self.cm = real(final)

        def __enter__(self):
            calls["n"] += 1
            tmp = self.cm.__enter__()
            if calls["n"] == 2:  # the second file of the run: the first one is complete and kept
                tmp.write_bytes(b"partial")
                self.cm.__exit__(OSError, OSError(errno.ENOSPC, "No space left on device"), None)
                raise OSError(errno.ENOSPC, "No space left on device")
            return tmp

        def __exit__(self, *exc):
            return self.cm.__exit__(*exc)

    monkeypatch.setattr(sio, "atomic_path", Full)
    out = tmp_path / "out"
    code, _, err = run_cli(monkeypatch, capsys, "infer", str(world["left"]), str(world["right"]), "--model",
                           str(world["ckpt"]), "--out", str(out), "--format", "npy,pfm")
    assert code == 1 and "No space left on device" in err and err.strip().splitlines()[-1].startswith("error:")
    assert sorted(p.name for p in out.iterdir()) == ["l_disp.npy"]  # complete file kept, nothing partial


def _sigint_default() -> None:
    # A test runner started in the background (nohup, CI shells) passes SIGINT on as ignored, and
    # Python then installs no KeyboardInterrupt handler: restore the default in the child.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _wait_for(pred, timeout: float = 120.0) -> None:
    t0 = time.time()
    while not pred():
        if time.time() - t0 > timeout:
            raise TimeoutError
        time.sleep(0.05)


def test_sigint_during_submit_leaves_no_zip(world: dict, tmp_path: Path) -> None:
    target = tmp_path / "k15.zip"
    p = subprocess.Popen([str(EXE), "submit", "kitti15", str(world["root"] / "k15_hole"), "--model", str(world["ckpt"]),
                          "--out", str(target), "--limit", "150"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=_sigint_default)
    _wait_for(lambda: any(tmp_path.glob(".k15.zip.*")) or p.poll() is not None)
    assert p.poll() is None, "submit finished before it could be interrupted"
    time.sleep(0.5)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130 and "interrupted" in err and "Traceback" not in err
    assert not target.exists() and not list(tmp_path.iterdir())


def test_sigint_during_train_writes_a_resumable_checkpoint(tmp_path: Path) -> None:
    run = tmp_path / "run"
    args = [str(EXE), "train", "--recipe", "synthetic", "--preset", "tiny", "--steps", "400", "--crop", "64x128",
            "--batch-size", "2", "--workers", "0", "--out", str(run), "--set", "ckpt_every=1000", "--set", "val_every=1000",
            "--set", "log_every=1"]
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_sigint_default)
    lines: list[str] = []
    errs: list[str] = []
    readers = [threading.Thread(target=lambda f=f, acc=acc: acc.extend(iter(f.readline, "")), daemon=True)
               for f, acc in ((p.stdout, lines), (p.stderr, errs))]
    for t in readers:
        t.start()
    # Interrupt once steps are being taken (a fixed delay fails on a loaded machine: no step yet).
    _wait_for(lambda: any("step 2/400" in ln for ln in lines) or p.poll() is not None, timeout=300)
    p.send_signal(signal.SIGINT)
    p.wait(timeout=120)
    for t in readers:
        t.join(timeout=10)
    out, err = "".join(lines), "".join(errs)
    assert p.returncode == 130 and "Traceback" not in err, err
    assert "resume with" in out
    ckpt = torch.load(run / "last.pt", weights_only=True)
    assert 0 < ckpt["step"] < 400
    assert not [f for f in run.iterdir() if ".tmp" in f.name]
