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
    files = {"ckpt": ckpt, "left": root / "l.png", "right": root / "r.png"}
    left = fixtures.shifted_pair(files["left"], files["right"], rng, 40, 70, 3)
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
    _round_two(root, files)
    return files


def _round_two(root: Path, files: dict) -> None:
    """Files for the round-two cases (issue 16): size caps, hostile model contents, pairing, overwrites."""
    from . import crafted

    big = root / "big"
    big.mkdir()
    crafted.png_gray_zeros(big / "16k.png", 16000, 16000)  # a valid PNG under 1 MB that decodes to 256 MP
    crafted.png_header_only(big / "hdr.png", 40000, 30000)
    crafted.jpeg_header_only(big / "huge.jpg", 20000, 20000)
    crafted.ppm_header_only(big / "huge.ppm", 30000, 30000)
    crafted.bmp_header_only(big / "huge.bmp", 20000, 12000)
    crafted.sparse_file(big / "3gb.png", 3 << 30)
    models = root / "models"
    models.mkdir()
    src, meta = files["root"] / "tiny.onnx", crafted.onnx_metadata(files["root"] / "tiny.onnx")
    for name, change in {"no_iters": {"iters": None}, "version_word": {"format_version": "one"},
                         "iters_1e9": {"iters": "1000000000"}, "maxdisp_nan": {"max_disp": "nan"},
                         "outputs_foo": {"outputs": "disparity,foo"}, "config_list": {"config": "[1, 2]"},
                         "dtype_f64": {"input_dtype": "float64"}, "static_33": {"dynamic": "false", "height": "33", "width": "96"},
                         "head_magic": {"head": "magic"}}.items():
        crafted.onnx_with_metadata(src, models / f"{name}.onnx", **change)
    for kind in ("nan", "half", "if", "uint8", "rename", "external"):
        crafted.onnx_graph(models / f"graph_{kind}.onnx", kind, meta)
    ck = files["ckpt"]
    for name, cfg, top in (("window_neg", {"window": -3}, {}), ("maxdisp_nan", {"max_disp": float("nan")}, {}),
                           ("hyp_40000", {"coarse_hypotheses": 40000}, {}), ("iters_1e9", {"iters": 10**9}, {}),
                           ("recipe_list", None, {"recipe": [1, 2]}), ("version_str", None, {"format_version": "1"})):
        crafted.checkpoint_with(ck, models / f"ckpt_{name}.pt", cfg, **top)
    import torch

    from stereorisk import build_model
    from stereorisk.nn.checkpoint import save_checkpoint, save_weights

    torch.manual_seed(0)
    small = build_model("small")
    save_checkpoint(models / "small.pt", {"model": small.state_dict(), "config": small.cfg.to_dict(), "step": 0,
                                          "recipe": {"name": "test", "preset": "small"}})
    save_weights(ck, models / "weights_only.pt")
    # pairing: a.png and a.jpg in one folder; a left folder holding an earlier run's output
    rng = np.random.default_rng(5)
    for side in ("L", "R"):
        img = fixtures.rgb(rng, 40, 70)
        fixtures.write_rgb(root / "dup" / side / "a.png", img)
        cv2.imwrite(str(root / "dup" / side / "a.jpg"), img)
        fixtures.write_rgb(root / "inplace" / side / "a.png", img)
        fixtures.write_rgb(root / "inplace" / side / "a_disp.png", img)
    run = root / "run"  # a training run folder with its resumable state
    run.mkdir()
    crafted.checkpoint_with(ck, run / "last.pt")
    (root / "exists.zip").write_bytes(b"not ours")
    (root / "synth" / "left").mkdir(parents=True)
    fixtures.write_rgb(root / "synth" / "left" / "synthetic_0_000000.png", fixtures.rgb(rng, 40, 70))
    (root / "dirout" / "l_disp.npy").mkdir(parents=True)  # a folder where an output file goes
    unreadable = root / "unreadable.png"
    if os.geteuid() == 0:  # root reads any file: a path whose read fails with EIO instead
        unreadable.symlink_to("/proc/self/mem")
    else:
        fixtures.write_rgb(unreadable, fixtures.rgb(rng, 40, 70))
        os.chmod(unreadable, 0)
    files.update(big=big, models=models, run=run, unreadable=unreadable, run_state=(run / "last.pt").read_bytes())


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
        ("nonsense submit benchmark", ["submit", "kitti99", str(r), "--model", M], 2, "choose kitti15, kitti12, middlebury or eth3d"),
        ("KITTI tree with image_3 missing", ["submit", "kitti15", str(r / "k15_no3"), "--model", M, "--out", str(r / "a.zip")], 1, "incomplete"),
        ("KITTI tree with a pair missing", ["submit", "kitti15", str(r / "k15_hole"), "--model", M, "--out", str(r / "b.zip")], 1, "image_2/000150_10.png"),
        ("half-complete KITTI training folder", ["eval", "kitti15", str(r / "k15_half"), "--model", M], 1, "000001_10.png"),
        ("output in a read-only folder", ["infer", L, R, "--model", M, "--out", str(w["ro"] / "sub")], 1, "cannot create the folder"),
        ("zip into a missing folder", ["submit", "kitti15", str(r / "k15_hole"), "--model", M, "--limit", "2", "--out", str(r / "nowhere/x.zip")], 1, "does not exist"),
        ("a corrupt checkpoint to export", ["export", "--onnx", "--checkpoint", str(r / "trunc.png")], 1, "not a loadable stereorisk checkpoint"),
        ("--resume of a missing checkpoint", ["train", "--resume", str(r / "gone.pt")], 1, "no such checkpoint"),
        ("unknown --set field", ["train", "--set", "colour=1", "--out", O], 1, "--set"),
        *round_two(w, infer, O),
    ]


def round_two(w: dict, infer, O: str) -> list[tuple[str, list[str], int, str]]:
    """Issue 16's classes: sizes, wrong results, pairing, overwrites, model contents, options, messages."""
    r, L, R, M, big, md = w["root"], str(w["left"]), str(w["right"]), str(w["ckpt"]), w["big"], w["models"]
    onnx_run = lambda model: ["infer", L, R, "--model", str(md / model), "--out", O]  # noqa: E731
    ckpt_run = lambda model: ["infer", L, R, "--model", str(md / model), "--out", O]  # noqa: E731
    tr = ["train", "--recipe", "synthetic", "--preset", "tiny", "--steps", "2", "--crop", "64x128", "--batch-size", "1",
          "--workers", "0"]
    return [
        # 2. sizes: refused from the header or the file size, before anything is decoded
        ("a valid 0.9 MB PNG that decodes to 16000x16000", infer(big / "16k.png", big / "16k.png"), 1, "16000x16000 image"),
        ("a PNG header declaring 40000x30000", infer(big / "hdr.png", big / "hdr.png"), 1, "40000x30000 image"),
        ("a JPEG header declaring 20000x20000", infer(big / "huge.jpg", big / "huge.jpg"), 1, "20000x20000 image"),
        ("a PPM header declaring 30000x30000", infer(big / "huge.ppm", big / "huge.ppm"), 1, "30000x30000 image"),
        ("a BMP header declaring 20000x12000", infer(big / "huge.bmp", big / "huge.bmp"), 1, "20000x12000 image"),
        ("a 3 GB file named .png", infer(big / "3gb.png", big / "3gb.png"), 1, "too large for an image file"),
        ("eval synthetic --size 60000x60000", ["eval", "synthetic", "--size", "60000x60000", "--model", M], 1, "MP is more than"),
        ("synthetic --size 60000x60000", ["synthetic", "--size", "60000x60000", "--out", O], 1, "MP is more than"),
        ("synthetic --size 0x128", ["synthetic", "--size", "0x128", "--out", O], 1, "at least 16 px"),
        # 3. wrong results never exit 0
        ("a model whose output is all NaN", onnx_run("graph_nan.onnx"), 1, "non-finite disparities"),
        ("a model whose output is half the size", onnx_run("graph_half.onnx"), 1, "expected 1x64x96"),
        ("--init of another preset's checkpoint", [*tr, "--init", str(md / "small.pt"), "--out", O], 1, "not the recipe's preset"),
        ("train --lr inf", [*tr, "--lr", "inf", "--out", O], 1, "lr must be a number"),
        ("train --lr nan", [*tr, "--lr", "nan", "--out", O], 1, "lr must be a number"),
        ("train --set clip=nan", [*tr, "--set", "clip=nan", "--out", O], 1, "clip must be a number"),
        # 4. pairing
        ("a.png and a.jpg would write one a_disp.png", ["infer", str(r / "dup/L"), str(r / "dup/R"), "--model", M, "--out", O], 1, "would write the same outputs"),
        ("globs of different structure", ["infer", str(r / "dup/*/*.png"), str(r / "dup/R/*.png"), "--model", M, "--out", O], 1, "different numbers of wildcard"),
        # 5. never overwrite what is not ours
        ("--force into the input folder (an input named like an output)",
         ["infer", str(r / "inplace/L"), str(r / "inplace/R"), "--model", M, "--out", str(r / "inplace/L"), "--force"], 1, "is one of the input images"),
        ("a new run into a folder holding a run", [*tr, "--out", str(w["run"])], 1, "already holds a run"),
        ("export --weights --out RUN/last", ["export", "--weights", "--checkpoint", M, "--out", str(w["run"] / "last")], 1, "exists already"),
        ("export onto the checkpoint it reads", ["export", "--weights", "--checkpoint", str(w["run"] / "last.pt"), "--out", str(w["run"] / "last"), "--force"], 1, "overwrite the checkpoint it reads"),
        ("submit onto an existing zip", ["submit", "kitti15", str(r / "k15_hole"), "--model", M, "--limit", "1", "--out", str(r / "exists.zip")], 1, "exists already"),
        ("synthetic onto existing files", ["synthetic", "--out", str(r / "synth"), "--count", "1", "--size", "64x128"], 1, "exists"),
        # 6. untrusted model contents: every field typed and bounded, the graph checked, before running
        ("contract without iters", onnx_run("no_iters.onnx"), 1, "'iters'"),
        ("contract format_version not a number", onnx_run("version_word.onnx"), 1, "contract version one"),
        ("contract iters 1e9", onnx_run("iters_1e9.onnx"), 1, "'iters'"),
        ("contract max_disp NaN", onnx_run("maxdisp_nan.onnx"), 1, "'max_disp'"),
        ("contract with an unknown output", onnx_run("outputs_foo.onnx"), 1, "'outputs'"),
        ("contract config that is a list", onnx_run("config_list.onnx"), 1, "'config'"),
        ("contract input dtype float64", onnx_run("dtype_f64.onnx"), 1, "'input_dtype'"),
        ("contract static height 33", onnx_run("static_33.onnx"), 1, "'height'"),
        ("contract head of an unknown name", onnx_run("head_magic.onnx"), 1, "'head'"),
        ("an ONNX graph with an If node", onnx_run("graph_if.onnx"), 1, "control-flow operators (If)"),
        ("graph input uint8 under a float32 contract", onnx_run("graph_uint8.onnx"), 1, "graph input 'left' is uint8"),
        ("graph output named otherwise", onnx_run("graph_rename.onnx"), 1, "graph outputs are ['depth']"),
        ("graph reading external data", onnx_run("graph_external.onnx"), 1, "external files"),
        ("checkpoint with window -3", ckpt_run("ckpt_window_neg.pt"), 1, "config field window is -3"),
        ("checkpoint with max_disp NaN", ckpt_run("ckpt_maxdisp_nan.pt"), 1, "config field max_disp is nan"),
        ("checkpoint with 40000 hypotheses", ckpt_run("ckpt_hyp_40000.pt"), 1, "config field coarse_hypotheses is 40000"),
        ("checkpoint with iters 1e9", ckpt_run("ckpt_iters_1e9.pt"), 1, "config field iters is 1000000000"),
        ("checkpoint whose recipe is a list", ckpt_run("ckpt_recipe_list.pt"), 1, "'recipe' is a list"),
        ("checkpoint whose format_version is a string", ckpt_run("ckpt_version_str.pt"), 1, "format_version is '1'"),
        # 7. bounded options
        ("eval --iters 1e9", ["eval", "synthetic", "--iters", "1000000000", "--model", M], 2, "--iters"),
        ("infer --threads 100000", infer(L, R, "--threads", "100000"), 2, "CPU cores"),
        ("infer --threads 0", infer(L, R, "--threads", "0"), 2, "--threads"),
        ("eval --gt-max inf", ["eval", "synthetic", "--gt-max", "inf", "--model", M], 2, "--gt-max"),
        ("eval --gt-max nan", ["eval", "synthetic", "--gt-max", "nan", "--model", M], 2, "--gt-max"),
        ("infer --color-max nan", infer(L, R, "--color-max", "nan"), 2, "--color-max"),
        ("export --opset 99", ["export", "--onnx", "--checkpoint", M, "--opset", "99"], 2, "--opset"),
        ("export --opset 22 with the legacy exporter", ["export", "--onnx", "--checkpoint", M, "--opset", "22", "--out", O], 1, "legacy exporter writes opsets 16-20"),
        # 8. messages
        ("benchmark --checkpoint of a non-checkpoint", ["benchmark", "--presets", "tiny", "--checkpoint", str(r / "other.pt")], 1, "not a stereorisk checkpoint"),
        ("train --resume of a weights-only checkpoint", ["train", "--resume", str(md / "weights_only.pt")], 1, "holds weights only"),
        ("an unreadable input image", infer(w["unreadable"], w["unreadable"]), 1, "cannot read it"),
        # 9. leftovers: the final rename fails (a folder is in the way)
        ("a folder where an output file goes", infer(L, R, "--format", "npy", "--force", "--out", str(r / "dirout")), 1, "l_disp.npy"),
    ]


def test_bad_input_matrix(world: dict, monkeypatch, capsys) -> None:
    if os.geteuid() == 0:  # root ignores file permissions: simulate the read-only folder instead
        real = os.access
        monkeypatch.setattr(os, "access", lambda p, m, **k: False if str(p).startswith(str(world["ro"])) else real(p, m, **k))
        monkeypatch.setattr(Path, "mkdir", _readonly_mkdir(Path.mkdir, world["ro"]))
    table = cases(world)
    assert len(table) >= 28 + 40  # issue 16 grew the matrix by 40 cases or more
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
    assert (world["run"] / "last.pt").read_bytes() == world["run_state"]  # the run's resumable state is untouched
    assert (world["root"] / "exists.zip").read_bytes() == b"not ours"
    assert sorted(p.name for p in (world["root"] / "inplace/L").iterdir()) == ["a.png", "a_disp.png"]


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
        def __init__(self, final, **kw):
            self.cm = real(final, **kw)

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
    # A child inherits its parent thread's signal mask too: a SIGINT blocked there would stay pending.
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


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
    t0 = time.time()
    _wait_for(lambda: any("step 2/400" in ln for ln in lines) or p.poll() is not None, timeout=300)
    seen = f"SIGINT sent after {time.time() - t0:.1f} s, {len(lines)} lines read, running: {p.poll() is None}"
    p.send_signal(signal.SIGINT)
    p.wait(timeout=120)
    for t in readers:
        t.join(timeout=10)
    out, err = "".join(lines), "".join(errs)
    assert p.returncode == 130 and "Traceback" not in err, (seen, err, lines[-3:])
    assert "resume with" in out
    ckpt = torch.load(run / "last.pt", weights_only=True)
    assert 0 < ckpt["step"] < 400
    assert not [f for f in run.iterdir() if ".tmp" in f.name]


def test_names_with_control_characters_print_escaped(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    evil = "a\x1b]0;pwned\x07\x1b[2J\nerror: forged \u202e"
    img = fixtures.rgb(rng, 40, 70)
    for side in ("L", "R"):
        (tmp_path / side).mkdir()
        fixtures.write_rgb(tmp_path / side / f"{evil}.png", img)
    (tmp_path / "R" / f"{evil}.png").write_bytes(b"not a png")  # the right view fails to read: an error naming it
    for args in (["infer", str(tmp_path / "L"), str(tmp_path / "R"), "--model", "sgbm", "--out", str(tmp_path / "o")],
                 ["doctor", str(tmp_path / "L" / f"{evil}.png"), str(tmp_path / "R" / f"{evil}.png")],
                 ["infer", str(tmp_path / f"{evil}.png"), str(tmp_path / "r.png")]):
        r = subprocess.run([str(EXE), *args], capture_output=True, text=True)
        both = r.stdout + r.stderr
        assert r.returncode in (1, 2) and "\x1b" not in both and "\x07" not in both and "\u202e" not in both, both
        assert not any(line.startswith("error: forged") for line in both.splitlines()), both
        assert "\\x1b" in both, both  # the name is still shown, escaped


def test_a_written_name_with_newlines_cannot_forge_output_lines(tmp_path: Path) -> None:
    """Issue 53, class 10: a successful run prints the files it wrote; a name holding newlines
    ('a', 'error: nothing', 'wrote FAKE') prints as one escaped line, never as lines of its own."""
    rng = np.random.default_rng(2)
    name = "a\nerror: nothing\nwrote FAKE"
    fixtures.shifted_pair(tmp_path / f"{name}_l.png", tmp_path / f"{name}_r.png", rng, 48, 64, 2)
    r = subprocess.run([str(EXE), "infer", f"{name}_l.png", f"{name}_r.png", "--model", "sgbm", "--out", "o", "--format",
                        "png16"], capture_output=True, text=True, cwd=tmp_path)  # relative: short lines
    lines = (r.stdout + r.stderr).splitlines()
    assert r.returncode == 0, lines
    assert not any(line.startswith(("error: nothing", "wrote FAKE")) for line in lines), lines
    assert any(line.startswith("wrote ") and "\\nerror: nothing\\nwrote FAKE_l_disp.png" in line for line in lines), lines
    assert (tmp_path / "o" / f"{name}_l_disp.png").exists()  # the file itself keeps its name


def test_a_dangling_symlink_at_an_output_is_named_as_such(tmp_path: Path) -> None:
    from stereorisk.io import atomic_path

    rng = np.random.default_rng(1)
    fixtures.shifted_pair(tmp_path / "l.png", tmp_path / "r.png", rng, 40, 70, 2)
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "l_disp.png").symlink_to(tmp_path / "nowhere.png")
    r = subprocess.run([str(EXE), "infer", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", "sgbm",
                        "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 1 and "exist already" in r.stderr and "another run" not in r.stderr, r.stderr
    with pytest.raises(FileExistsError, match="dangling symbolic link"):
        with atomic_path(tmp_path / "o" / "l_disp.png", exclusive=True) as tmp:
            tmp.write_bytes(b"x")
    assert not (tmp_path / "nowhere.png").exists() and not list((tmp_path / "o").glob(".*tmp*"))


def test_refusals_that_need_no_model_come_before_it_loads(tmp_path: Path, monkeypatch) -> None:
    import stereorisk.runtime.predict as predict

    loaded = []
    monkeypatch.setattr(predict.Predictor, "from_path", classmethod(lambda cls, *a, **k: loaded.append(a) or 1 / 0))
    rng = np.random.default_rng(2)
    fixtures.write_rgb(tmp_path / "l.png", fixtures.rgb(rng, 40, 70))
    fixtures.write_rgb(tmp_path / "r.png", fixtures.rgb(rng, 40, 72))
    fixtures.write_rgb(tmp_path / "r2.png", fixtures.rgb(rng, 40, 70))
    (tmp_path / "calib.txt").write_text("cam0=[500 0 35; 0 500 20; 0 0 1]\ncam1=[500 0 35; 0 500 20; 0 0 1]\n"
                                       "doffs=0\nbaseline=100\nwidth=640\nheight=480\n")
    from typer.testing import CliRunner

    from stereorisk.cli.app import app

    for right, extra, message in (("r.png", [], "differ in size"),
                                  ("r2.png", ["--calib", str(tmp_path / "calib.txt"), "--format", "depth"], "is for 640x480")):
        r = CliRunner().invoke(app, ["infer", str(tmp_path / "l.png"), str(tmp_path / right), "--out", str(tmp_path / "o"), *extra])
        assert r.exit_code == 1 and message in str(r.exception), r.exception
    assert not loaded


def test_a_run_that_fails_before_writing_leaves_no_folder(world, tmp_path, monkeypatch, capsys) -> None:
    """Issue 53, class 12: ``infer L R --model missing.onnx --out e5`` left an empty ``e5/``; the
    folders a failed run created are removed again, never one that existed before."""
    for out in (tmp_path / "e5", tmp_path / "a" / "b" / "c"):
        rc, _, err = run_cli(monkeypatch, capsys, "infer", str(world["left"]), str(world["right"]), "--model",
                             str(tmp_path / "missing.onnx"), "--out", str(out))
        assert rc == 1 and "Traceback" not in err, err
        assert not out.exists() and not (tmp_path / "a").exists(), sorted(tmp_path.rglob("*"))
    kept = tmp_path / "mine"
    kept.mkdir()
    rc, _, _ = run_cli(monkeypatch, capsys, "infer", str(world["left"]), str(world["right"]), "--model",
                       str(tmp_path / "missing.onnx"), "--out", str(kept / "x"))
    assert rc == 1 and kept.is_dir() and not (kept / "x").exists()
