"""`stereorisk benchmark` on the tiny preset: every variant measured, the JSON and Markdown agree,
FLOP counting scales with the image area, and the head timings cover the three solvers."""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

from typer.testing import CliRunner

from stereorisk import build_model
from stereorisk.export.benchmark import model_flops
from stereorisk.cli.app import app


def test_flops_scale_with_pixels_and_match_a_hand_count_of_one_conv() -> None:
    model = build_model("tiny").eval()
    assert model_flops(model, 256, 512) == 4 * model_flops(model, 128, 256)
    # the first stem conv alone: 2 * (3*3*3) * 8 MACs per output pixel, on 2 images of 128x256
    stem = model.features.stem[0].conv
    assert stem.in_channels == 3 and stem.out_channels == 8 and stem.stride == (1, 1)
    assert model_flops(model, 128, 256) > 2 * 2 * 27 * 8 * 128 * 256


def test_benchmark_command_writes_json_and_markdown(tmp_path: Path, monkeypatch) -> None:
    js, md = tmp_path / "b.json", tmp_path / "b.md"
    user_cache = tmp_path / "user-cache"  # the user's OpenVINO cache: the benchmark keeps its own
    monkeypatch.setenv("STEREORISK_OPENVINO_CACHE", str(user_cache))
    r = CliRunner().invoke(app, ["benchmark", "--presets", "tiny", "--sizes", "small", "--repeats", "1",
                                 "--device", "cpu", "--json", str(js), "--markdown", str(md)])
    assert r.exit_code == 0, (r.output, r.exception)
    data = json.loads(js.read_text())
    variants = {row["variant"] for row in data["rows"]}
    assert {"eager", "torchscript", "onnxruntime cpu", "onnxruntime cpu int8"} <= variants  # INT8 rows by default
    # issue 56, point 4: every row's first frame (a fresh session / runner and one frame); OpenVINO's
    # second fresh runner reads the compiled model its first one wrote, in the benchmark's own cache
    assert all(math.isfinite(row["first_ms"]) and row["first_ms"] > 0 for row in data["rows"])
    ov = [row for row in data["rows"] if row["variant"].startswith("openvino")]
    assert ov and all(row["note"] == "compiled model read from the disk cache" and row["cached_first_ms"] > 0 for row in ov)
    assert all(math.isnan(row["cached_first_ms"]) for row in data["rows"] if row not in ov)
    assert not user_cache.exists() and os.environ["STEREORISK_OPENVINO_CACHE"] == str(user_cache)
    fp32 = next(row for row in ov if row["variant"] == "openvino cpu fp32")
    assert (f"| tiny | small 256x640 | openvino cpu fp32 | {fp32['median_ms']:.0f} | {1000 / fp32['median_ms']:.2f} | "
            f"{fp32['first_ms']:.0f} | {fp32['cached_first_ms']:.0f} |") in md.read_text()
    flags = data["machine"]["cpu_flags"]  # which CPU paths exist, as /proc/cpuinfo says
    with open("/proc/cpuinfo") as f:
        listed = next((set(ln.split(":", 1)[1].split()) for ln in f if ln.startswith("flags")), set())
    assert set(flags) == {f for f in ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_bf16", "amx_int8")
                          if f in listed}
    # two machines both named "AMD EPYC" can be different generations: the report tells them apart
    first = re.split(r"\n\s*\n", open("/proc/cpuinfo").read())[0]
    fields = {k: re.search(rf"^{k}\s*:\s*(.+)$", first, re.M) for k in ("vendor_id", "cpu family", "model", "stepping")}
    if all(fields.values()):
        vendor, family, model_, stepping = (m.group(1).strip() for m in fields.values())
        assert data["machine"]["cpu_id"] == f"{vendor} family {family} model {model_} stepping {stepping}"
        assert data["machine"]["cpu_id"] in md.read_text()
    assert all(row["median_ms"] > 0 and row["size"] == "small 256x640" for row in data["rows"])
    # the heads alone on both stages' real shapes (tiny: 16 coarse hypotheses at 1/4, 4 refined at 1/2)
    shapes = {h["stage"]: h["shape"] for h in data["heads"]}
    assert shapes == {"coarse": "1x16x64x160", "refined": "1x4x128x320"}
    assert all(min(h["expectation_ms"], h["bisect11_ms"], h["exact_ms"]) > 0 for h in data["heads"])
    (swap,) = data["swaps"]
    assert swap["size"] == "small 256x640" and min(swap[f"{k}_ms"] for k in ("expectation", "bisect11", "exact")) > 0
    assert data["matmul_gflops"] > 0 and data["flops"]["tiny"]["small"] > 0
    text = md.read_text()
    assert "| tiny | small 256x640 | onnxruntime cpu |" in text
    ratio = swap["bisect11_ms"] / swap["expectation_ms"]
    assert f"| tiny | small 256x640 | {swap['expectation_ms']:.0f} | {swap['bisect11_ms']:.0f} | {ratio:.3f}x |" in text
    assert f"| tiny | small 256x640 | {swap['expectation_ms']:.0f} |" in r.output and "\\n" not in r.output  # lines, not escapes
    bad = CliRunner().invoke(app, ["benchmark", "--presets", "huge"])
    assert bad.exit_code == 2


def test_heads_only_skips_exports_and_runtimes(tmp_path: Path) -> None:
    js = tmp_path / "h.json"
    r = CliRunner().invoke(app, ["benchmark", "--presets", "tiny", "--sizes", "small", "--repeats", "1",
                                 "--heads-only", "--json", str(js)])
    assert r.exit_code == 0, (r.output, r.exception)
    data = json.loads(js.read_text())
    assert data["rows"] == [] and len(data["heads"]) == 2 and len(data["swaps"]) == 1
    assert "TorchScript export" not in r.output


def test_every_runtime_computes_what_the_shipped_exports_compute(tmp_path: Path) -> None:
    # A disparity-only graph hid the interval's cost (the fast network's two quantiles were 60 % of
    # its onnxruntime frame): each runtime must run, and fetch, the risk and the interval too
    # (256 px a side: OpenVINO needs that for the pyramid pooling, as infer says).
    import numpy as np
    import torch

    from stereorisk.export.benchmark import SHIPPED_OUTPUTS, _runtimes

    model = build_model("tiny").eval()
    model.return_risk, model.interval = SHIPPED_OUTPUTS["risk"], SHIPPED_OUTPUTS["interval"]
    openers, ts = _runtimes(model, "tiny", tmp_path, 256, 256, int8=False, cuda=False, fp16=False, progress=lambda _m: None)
    g = torch.Generator().manual_seed(0)
    left, right = (torch.randint(0, 256, (1, 3, 256, 256), generator=g).float() for _ in range(2))
    with torch.no_grad():
        ref = [t.numpy() for t in model(left, right)]
    assert len(ref) == 4 and SHIPPED_OUTPUTS == {"risk": True, "interval": 0.9}
    for name, open_ in openers.items():
        outs = open_()[0]({"left": left.numpy(), "right": right.numpy()})
        outs = list(outs.values()) if isinstance(outs, dict) else outs  # OpenVINO's runner: by name, in order
        assert len(outs) == 4, name  # disparity, risk, lower, upper
        for got, want in zip(outs, ref):
            assert got.shape == want.shape and np.isfinite(got).all(), name
            if "bf16" not in name:  # bf16 is gated by `export --check-bf16`, not to 0.01 px
                assert np.allclose(got, want, atol=1e-2), name
    assert len(ts(left, right)) == 4
