"""Size caps under a real memory limit: a subprocess with ``ulimit -v`` (RLIMIT_AS) gets a pair that
does not fit and a PNG that decodes to 256 MP; each is refused with one line saying what fits,
never a MemoryError or an allocation traceback. The estimate itself is checked against measured
peak memory."""

from __future__ import annotations

import resource
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from stereorisk.runtime import available_memory_bytes, pair_memory_bytes

from . import crafted, fixtures

EXE = Path(sys.executable).with_name("stereorisk")
CAP = 3 << 30  # address space for the capped runs: the CLI with onnxruntime loaded takes ~0.6 GB of it


def _capped(limit: int):
    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    return apply


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("limits")
    ckpt = fixtures.tiny_checkpoint(root / "tiny.pt")
    r = subprocess.run([str(EXE), "export", "--onnx", "--dynamic", "--checkpoint", str(ckpt), "--height", "64",
                        "--width", "96", "--out", str(root / "tiny")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return {"root": root, "pt": ckpt, "onnx": root / "tiny.onnx"}


def _smooth(h: int, w: int) -> np.ndarray:
    """A 12 MP-class image that compresses well (gradients), so the test writes it quickly."""
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([(x * 255 // w), (y * 255 // h), ((x + y) % 256)], -1).astype(np.uint8)


@pytest.mark.parametrize("model", ["onnx", "pt"])
def test_a_pair_that_does_not_fit_is_refused_with_what_fits(model: str, models: dict, tmp_path: Path) -> None:
    img = _smooth(3000, 4000)  # an ordinary 12 MP photo pair
    for side in ("l", "r"):
        assert cv2.imwrite(str(tmp_path / f"{side}.png"), img)
    out = tmp_path / "out"
    r = subprocess.run([str(EXE), "infer", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", str(models[model]),
                        "--out", str(out)], capture_output=True, text=True, preexec_fn=_capped(CAP), timeout=600)
    assert r.returncode == 1, r.stderr
    assert "a 4000x3000 pair needs about" in r.stderr and "fits" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and "MemoryError" not in r.stderr and len(r.stderr.strip().splitlines()) <= 2
    assert not out.exists() or not any(out.iterdir())


def test_a_png_that_decodes_to_256_mp_is_refused_from_its_header(models: dict, tmp_path: Path) -> None:
    png = crafted.png_gray_zeros(tmp_path / "big.png", 16000, 16000)
    assert png.stat().st_size < 1 << 20
    r = subprocess.run([str(EXE), "infer", str(png), str(png), "--model", str(models["onnx"]), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, preexec_fn=_capped(CAP), timeout=300)
    assert r.returncode == 1 and "16000x16000 image" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_the_memory_check_reads_the_headers_before_decoding(models: dict, tmp_path: Path) -> None:
    # header-only files: decoding them would fail, so the memory refusal shows the check came first
    for side in ("l", "r"):
        crafted.png_header_only(tmp_path / f"{side}.png", 8000, 8000)  # 64 MP: under the pixel cap
    r = subprocess.run([str(EXE), "infer", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", str(models["onnx"]),
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, preexec_fn=_capped(CAP), timeout=300)
    assert r.returncode == 1 and "a 8000x8000 pair needs about" in r.stderr and "Traceback" not in r.stderr, r.stderr
    crafted.png_header_only(tmp_path / "r.png", 8000, 7999)
    r = subprocess.run([str(EXE), "infer", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", str(models["onnx"]),
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and "differ in size" in r.stderr, r.stderr


def test_eval_checks_a_pairs_memory_from_its_headers_before_decoding(models: dict, tmp_path: Path) -> None:
    """A folder dataset whose second pair declares 8000x8000 px (header-only PNGs: decoding them
    would fail) is refused by the model's memory check, under a capped address space."""
    root = tmp_path / "data"
    rng = np.random.default_rng(0)
    crafted.write_pair(root, "a.png", rng, 64, 96)
    (root / "disp").mkdir()
    fixtures.write_pfm(root / "disp" / "a.pfm", np.full((64, 96), 3.0, np.float32))
    for side in ("left", "right"):
        crafted.png_header_only(root / side / "b.png", 8000, 8000)
    fixtures.write_pfm(root / "disp" / "b.pfm", np.ones((4, 4), np.float32))
    r = subprocess.run([str(EXE), "eval", "folder", str(root), "--model", str(models["onnx"])], capture_output=True,
                       text=True, preexec_fn=_capped(CAP), timeout=300)
    assert r.returncode == 1 and "a 8000x8000 pair needs about" in r.stderr and "Traceback" not in r.stderr, r.stderr


@pytest.mark.parametrize("kind", ["tiff", "tiff-far-ifd", "tiff-big-endian", "jpeg-late-frame"])
def test_every_format_is_capped_by_its_declared_size(kind: str, tmp_path: Path) -> None:
    from stereorisk.io import ImageReadError, declared_image_size, image_size

    path = tmp_path / ("x.jpg" if kind.startswith("jpeg") else "x.tif")
    if kind == "jpeg-late-frame":
        crafted.jpeg_late_frame(path, 12000, 12000)
        assert image_size(path.read_bytes()[:1 << 16]) is None  # the frame header is past the first 64 KiB
    else:
        crafted.tiff_header_only(path, 12000, 12000, ifd_offset=200_000 if kind == "tiff-far-ifd" else 8,
                                 big_endian=kind == "tiff-big-endian")
    with pytest.raises(ImageReadError, match="12000x12000 image .144 MP. is larger"):
        declared_image_size(path)
    r = subprocess.run([str(EXE), "doctor", str(path), str(path)], capture_output=True, text=True,
                       preexec_fn=_capped(CAP), timeout=300)
    assert r.returncode == 1 and "144 MP" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_real_files_declare_the_size_they_decode_to(tmp_path: Path) -> None:
    from stereorisk.io import declared_image_size

    img = _smooth(37, 53)
    for ext, params in ((".png", []), (".jpg", [cv2.IMWRITE_JPEG_QUALITY, 90]), (".bmp", []), (".ppm", []),
                        (".tif", []), (".webp", [cv2.IMWRITE_WEBP_QUALITY, 80]), (".webp", [cv2.IMWRITE_WEBP_QUALITY, 101])):
        path = tmp_path / f"x{ext}"
        assert cv2.imwrite(str(path), img, params)
        decoded = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)  # OpenCV as the reference
        assert declared_image_size(path) == (decoded.shape[1], decoded.shape[0]), ext
    (tmp_path / "x.gif").write_bytes(b"GIF89a" + b"\x00" * 64)
    with pytest.raises(ValueError, match="not a PNG, JPEG"):
        declared_image_size(tmp_path / "x.gif")


def test_the_address_space_limit_counts_as_available_memory() -> None:
    code = "from stereorisk.runtime import available_memory_bytes as a; print(a())"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, preexec_fn=_capped(CAP))
    free = int(r.stdout)
    assert 0 < free < CAP
    assert available_memory_bytes() is None or available_memory_bytes() > 0


@pytest.mark.parametrize("model", ["onnx", "pt"])
def test_estimate_covers_measured_peak_memory(model: str, models: dict) -> None:
    """The estimate is an upper bound (within 8x) of the peak RSS growth of one 256x512 pair."""
    # VmHWM, not ru_maxrss: the latter is inherited across fork/exec from this (large) pytest process.
    code = ("import sys, numpy as np\n"
            "from stereorisk.runtime.predict import Predictor\n"
            "hwm = lambda: int(open('/proc/self/status').read().split('VmHWM:')[1].split()[0]) * 1024\n"
            "p = Predictor.from_path(sys.argv[1], threads=1)\n"
            "a = np.zeros((256, 512, 3), np.uint8)\n"
            "base = hwm()\n"
            "p(a, a)\n"
            "print(hwm() - base)\n")
    r = subprocess.run([sys.executable, "-c", code, str(models[model])], capture_output=True, text=True)
    measured = int(r.stdout.strip().splitlines()[-1])
    from stereorisk.config import PRESETS

    estimate = pair_memory_bytes(PRESETS["tiny"].to_dict(), 256, 512, "onnxruntime" if model == "onnx" else "torch")
    assert measured <= estimate <= 8 * max(measured, 1 << 20), (measured, estimate)


def test_npy_maps_are_bounded_by_their_header_before_reading(tmp_path: Path) -> None:
    import numpy.lib.format as npy_format

    from stereorisk.io import ImageReadError, read_npy_disparity

    good = np.random.default_rng(0).uniform(0, 90, (37, 53))
    np.save(tmp_path / "good.npy", good)
    np.testing.assert_array_equal(read_npy_disparity(tmp_path / "good.npy"), good.astype(np.float32))
    with open(tmp_path / "lie.npy", "wb") as f:  # a header declaring 324 MB, and no data
        npy_format.write_array_header_1_0(f, {"descr": "<f4", "fortran_order": False, "shape": (9000, 9000)})
    with open(tmp_path / "sparse.npy", "wb") as f:  # 14 GiB on paper, nothing on disk
        npy_format.write_array_header_1_0(f, {"descr": "<f4", "fortran_order": False, "shape": (60000, 60000)})
        f.truncate(14 << 30)
    np.save(tmp_path / "objects.npy", np.array([[{"a": 1}]], dtype=object), allow_pickle=True)
    np.save(tmp_path / "cube.npy", np.zeros((2, 3, 4), np.float32))
    for name, message in (("lie", "more than the file holds"), ("sparse", "larger than any disparity map"),
                          ("objects", "expected a 2-D disparity map"), ("cube", "expected a 2-D disparity map")):
        with pytest.raises(ImageReadError, match=message):
            read_npy_disparity(tmp_path / f"{name}.npy")


def test_declared_counts_are_bounded_as_options(tmp_path: Path) -> None:
    for args, message in ((["synthetic", "--count", "1000000000", "--out", str(tmp_path / "s")], "less than or equal to 100000"),
                          (["train", "--recipe", "synthetic", "--workers", "999", "--out", str(tmp_path / "t")], "CPU cores")):
        r = subprocess.run([str(EXE), *args], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "s").exists() and not (tmp_path / "t").exists()


def test_an_export_size_that_cannot_fit_is_refused_before_tracing(tmp_path: Path) -> None:
    from stereorisk.runtime import available_memory_bytes, pair_memory_bytes
    from stereorisk.nn.checkpoint import load_checkpoint

    ckpt = Path(__file__).resolve().parents[1] / "stereorisk" / "models" / "default.pt"
    need = pair_memory_bytes(load_checkpoint(ckpt)["config"], 8192, 8192, "torch")
    assert need > available_memory_bytes()  # the premise: the estimate says it cannot fit here
    r = subprocess.run([str(EXE), "export", "--onnx", "--checkpoint", str(ckpt), "--height", "8192", "--width", "8192",
                        "--out", str(tmp_path / "big")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and "runs the network at that size" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not list(tmp_path.iterdir())


def test_a_checkpoint_of_meta_tensors_is_one_line(tmp_path: Path) -> None:
    import torch

    from stereorisk.nn.checkpoint import load_checkpoint

    state = load_checkpoint(fixtures.tiny_checkpoint(tmp_path / "tiny.pt"))
    state["model"] = {k: torch.empty_like(v, device="meta") for k, v in state["model"].items()}
    torch.save(state, tmp_path / "meta.pt")
    img = _smooth(64, 96)
    cv2.imwrite(str(tmp_path / "l.png"), img)
    r = subprocess.run([str(EXE), "infer", str(tmp_path / "l.png"), str(tmp_path / "l.png"), "--model", str(tmp_path / "meta.pt"),
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and "without data (meta)" in r.stderr and "Traceback" not in r.stderr, r.stderr
