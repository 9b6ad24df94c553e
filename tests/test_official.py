"""ACVNet / GwcNet official checkpoints: layout, loading, head swap, export and the CLI.

No official file is needed: checkpoints are written in the official layout (``module.`` keys under
``model``) from each architecture's own parameter list with random weights. The references are the
official definitions (parameter counts, hand-copied key names and shapes) and a float64 numpy
evaluation of the final soft-argmin from the network's last cost volume.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from stereorisk.nn.checkpoint import CheckpointError
from stereorisk.config import ARCHS
from stereorisk.nn.official import OFFICIAL_PARAMETERS, build_arch, load_network, load_official, read_state_dict
from stereorisk.runtime.predict import Predictor

from . import fixtures, reference
from .test_bad_inputs import run_cli
from .tolerances import FLOAT64_P999, SOFT_ARGMIN_MAX, assert_gate, check

# Hand-copied from the official definitions (name -> shape): one entry per kind of container.
OFFICIAL_KEYS = {
    "gwcnet-g": {"feature_extraction.firstconv.0.0.weight": [32, 3, 3, 3], "feature_extraction.firstconv.4.1.running_var": [32],
                 "feature_extraction.layer2.0.downsample.0.weight": [64, 32, 1, 1], "feature_extraction.layer4.2.conv2.0.weight": [128, 128, 3, 3],
                 "dres0.0.0.weight": [32, 40, 3, 3, 3], "dres1.2.1.bias": [32], "dres4.conv5.0.weight": [128, 64, 3, 3, 3],
                 "dres2.redir2.0.weight": [64, 64, 1, 1, 1], "classif3.2.weight": [1, 32, 3, 3, 3]},
    "gwcnet-gc": {"feature_extraction.lastconv.0.0.weight": [128, 320, 3, 3], "feature_extraction.lastconv.2.weight": [12, 128, 1, 1],
                  "dres0.0.0.weight": [32, 64, 3, 3, 3], "classif0.0.1.num_batches_tracked": []},
    "acvnet": {"concatconv.2.weight": [32, 128, 1, 1], "patch.weight": [40, 1, 1, 3, 3], "patch_l2.weight": [16, 1, 1, 3, 3],
               "dres1_att_.0.0.weight": [32, 40, 3, 3, 3], "dres2_att_.attention_block.qkv_3d.weight": [384, 128],
               "dres3.attention_block.final1x1.bias": [128], "classif_att_.2.weight": [1, 32, 3, 3, 3],
               "dres0.0.0.weight": [32, 64, 3, 3, 3], "classif2.2.weight": [1, 32, 3, 3, 3]},
}
LAST = {"acvnet": "classif2", "gwcnet-g": "classif3", "gwcnet-gc": "classif3"}


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("official")
    return {arch: fixtures.official_checkpoint(arch, root / f"{arch}.ckpt", seed=k) for k, arch in enumerate(ARCHS)}


def pair(h: int, w: int, shift: int = 5, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    left = fixtures.rgb(np.random.default_rng(seed), h, w)
    return left, np.ascontiguousarray(np.roll(left, -shift, axis=1))


@pytest.mark.parametrize("arch", ARCHS)
def test_parameters_and_keys_are_the_official_ones(arch):
    model = build_arch(arch)
    assert sum(p.numel() for p in model.parameters()) == {"acvnet": 7_173_488, "gwcnet-g": 6_518_560,
                                                          "gwcnet-gc": 6_909_728}[arch] == OFFICIAL_PARAMETERS[arch]
    shapes = {k: list(v.shape) for k, v in model.state_dict().items()}
    for key, shape in OFFICIAL_KEYS[arch].items():
        assert shapes[key] == shape, key


@pytest.mark.parametrize("arch", ARCHS)
def test_official_layout_loads_weights_only_and_is_detected(ckpts, arch):
    raw = torch.load(ckpts[arch], weights_only=True)  # what the official code writes, read safely
    assert all(k.startswith("module.") for k in raw["model"])
    model, info = load_network(ckpts[arch])  # detected from the keys, prefixes stripped
    assert info["arch"] == arch and info["epoch"] == 15 and model.cfg.head == "expectation"
    for key, value in model.state_dict().items():
        assert torch.equal(value, raw["model"]["module." + key]), key


def test_bad_keys_name_the_first_bad_key(tmp_path):
    def drop(state):
        del state["module.dres0.0.0.weight"]

    def add(state):
        state["module.extra_head.weight"] = torch.zeros(3)

    def reshape(state):
        state["module.classif3.2.weight"] = torch.zeros(1, 32, 1, 1, 1)

    for edit, words in ((drop, "missing key 'dres0.0.0.weight'"), (add, "unexpected key 'extra_head.weight'"),
                        (reshape, "key 'classif3.2.weight' has shape [1, 32, 1, 1, 1], the network's is [1, 32, 3, 3, 3]")):
        path = fixtures.official_checkpoint("gwcnet-g", tmp_path / f"{edit.__name__}.ckpt", edit=edit)
        with pytest.raises(CheckpointError, match=None) as err:
            load_official(path, "gwcnet-g")
        assert words in str(err.value) and "\n" not in str(err.value)
    # the wrong network named explicitly: the first key it lacks
    path = fixtures.official_checkpoint("gwcnet-g", tmp_path / "g.ckpt")
    with pytest.raises(CheckpointError, match="not an official gwcnet-gc checkpoint: missing key 'feature_extraction.lastconv"):
        load_official(path, "gwcnet-gc")


def test_untrusted_files_are_refused(tmp_path):
    class Payload:
        def __reduce__(self):
            return (print, ("code ran",))

    evil = tmp_path / "evil.ckpt"
    evil.write_bytes(pickle.dumps({"model": Payload()}))
    with pytest.raises(CheckpointError, match="not a loadable checkpoint"):
        read_state_dict(evil)
    torch.save({"model": {"module.a": torch.zeros(1)}, "epoch": 1}, tmp_path / "other.ckpt")
    with pytest.raises(CheckpointError, match="keys match none of acvnet, gwcnet-g, gwcnet-gc"):
        load_network(tmp_path / "other.ckpt")
    nan = fixtures.official_checkpoint("gwcnet-g", tmp_path / "nan.ckpt",
                                       edit=lambda s: s["module.dres1.0.0.weight"].fill_(float("nan")))
    with pytest.raises(CheckpointError, match="dres1.0.0.weight' holds NaN"):
        load_network(nan)


def _upsample4(x: np.ndarray) -> np.ndarray:
    """Trilinear x4 upsampling of ``[D,H,W]`` (``align_corners=False``), one axis at a time, float64."""
    for axis in range(3):
        n = x.shape[axis]
        src = np.maximum((np.arange(4 * n) + 0.5) / 4 - 0.5, 0.0)
        i0 = np.floor(src).astype(int)
        i1 = np.minimum(i0 + 1, n - 1)
        w = (src - i0).reshape([-1 if a == axis else 1 for a in range(3)])
        x = np.take(x, i0, axis=axis) * (1 - w) + np.take(x, i1, axis=axis) * w
    return x


@pytest.mark.parametrize("arch", ARCHS)
def test_heads_match_float64_references(ckpts, arch):
    """Expectation: the official soft-argmin of the last cost in float64; risk: the float64
    minimiser of the continuous L1 risk of those probabilities (tests/reference.py)."""
    model, _ = load_network(ckpts[arch])
    costs = []
    getattr(model, LAST[arch]).register_forward_hook(lambda mod, inp, out: costs.append(out.detach().double().numpy()))
    left, right = (torch.from_numpy(a.transpose(2, 0, 1)[None].astype(np.float32)) for a in pair(64, 96))
    with torch.no_grad():
        expect = model(left, right)[0].numpy()
        model.configure_head(head="risk", iters=11)
        risk = model(left, right)[0].numpy()
    logits = _upsample4(costs[0][0, 0])  # [192, H, W]
    p = np.exp(logits - logits.max(0))
    p /= p.sum(0)
    ref = (p * np.arange(192.0)[:, None, None]).sum(0)
    check(np.abs(expect - ref).max(), SOFT_ARGMIN_MAX, f"{arch} soft-argmin vs float64")
    flat = p.reshape(192, -1).T
    rows = np.random.default_rng(0).choice(flat.shape[0], 300, replace=False)
    ref_risk = reference.minimise(flat[rows], np.arange(192.0), sigma=1.1)
    assert np.abs(risk.reshape(-1)[rows] - ref_risk).max() < 0.05
    assert np.abs(risk - expect).mean() > 0.05  # the swap changes the output


@pytest.fixture(scope="module")
def acv_export(ckpts, tmp_path_factory):
    """The ACVNet fixture exported to ONNX (risk output, symbolic sizes) and verified at 96x160."""
    from stereorisk.export import ExportOptions, export_checkpoint

    return export_checkpoint(f"acvnet:{ckpts['acvnet']}", ExportOptions(
        formats=("onnx",), out=tmp_path_factory.mktemp("acv") / "acv", height=96, width=160, dynamic=True, risk=True))


def test_export_passes_the_gate_and_runs_in_the_runtime(ckpts, acv_export):
    result = acv_export
    assert result.passed, [c for cs in result.checks.values() for c in cs]
    onnx_file = result.files[0]
    exported = Predictor.from_path(onnx_file, risk=True)
    assert exported.info["arch"] == "acvnet" and exported.info["head"] == "expectation"
    eager = Predictor.from_path(f"acvnet:{ckpts['acvnet']}", risk=True)
    left, right = pair(70, 150)  # another size than the export's: padded to 96x160
    (d1, r1), (d2, r2) = exported.predict(left, right), eager.predict(left, right)
    # the export gate, at a size it was not checked at
    assert_gate(d1, d2, "acvnet onnx vs eager (padded 70x150)")
    assert_gate(r1, r2, "acvnet onnx risk vs eager (padded 70x150)")


def test_each_fp32_runtime_is_near_float64(ckpts, acv_export):
    """The gate compares two fp32 kernels; it means something only where each is close to the
    exact answer. Both PyTorch eager and onnxruntime within half the gate (0.025 px p99.9) of a
    float64 evaluation of the same network, on the gate's own inputs (issue 33: the unconditioned
    fixture had onnxruntime 0.099 px and eager 0.017 px from float64 on an AVX2 EPYC; 0.008 and
    0.013 px conditioned)."""
    import copy

    from stereorisk.export.exporters import example_inputs
    from stereorisk.export.pipeline import ExportOptions, configure
    from stereorisk.runtime import open_exported

    model = configure(load_network(ckpts["acvnet"], "acvnet")[0], ExportOptions(height=96, width=160, risk=True))
    left, right = example_inputs(96, 160, seed=1)  # verify()'s first pair
    with torch.no_grad():
        d32 = model(left, right)[0].numpy()
        d64 = copy.deepcopy(model).double()(left.double(), right.double())[0].numpy()
    ort = np.asarray(open_exported(acv_export.files[0]).run_all(left.numpy(), right.numpy())["disparity"])
    for name, d in (("eager", d32), ("onnxruntime", ort)):
        check(np.percentile(np.abs(d.astype(np.float64) - d64), 99.9), FLOAT64_P999, f"acvnet {name} vs float64 (p99.9 px)")


def test_cli_infer_eval_submit_export(ckpts, tmp_path, monkeypatch, capsys):
    import cv2

    left, right = pair(64, 128)
    fixtures.write_rgb(tmp_path / "l.png", left)
    fixtures.write_rgb(tmp_path / "r.png", right)
    spec = f"gwcnet-gc:{ckpts['gwcnet-gc']}"
    code, out, err = run_cli(monkeypatch, capsys, "infer", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", spec,
                             "--head", "risk", "--sigma", "0.8", "--format", "png16,risk", "--out", str(tmp_path / "o"), "--device", "cpu")
    assert code == 0, err
    disp = cv2.imread(str(tmp_path / "o" / "l_disp.png"), cv2.IMREAD_UNCHANGED)
    ours = Predictor.from_path(spec, head="risk", sigma=0.8)(left, right)
    assert disp.dtype == np.uint16 and np.abs(disp / 256.0 - ours).max() <= 1 / 256 + 1e-6
    code, out, err = run_cli(monkeypatch, capsys, "eval", "synthetic", "--model", str(ckpts["gwcnet-g"]), "--limit", "1",
                             "--size", "64x128", "--device", "cpu")
    assert code == 0 and "EPE" in out, err
    fixtures.kitti_test_tree(tmp_path / "k15", "kitti15", 2)
    code, out, err = run_cli(monkeypatch, capsys, "submit", "kitti15", str(tmp_path / "k15"), "--model", spec, "--limit", "1",
                             "--out", str(tmp_path / "s.zip"), "--device", "cpu")
    assert code == 0 and (tmp_path / "s.zip").is_file(), err
    code, out, err = run_cli(monkeypatch, capsys, "export", "--torchscript", "--checkpoint", f"gwcnet-g:{ckpts['gwcnet-g']}",
                             "--head", "risk", "--height", "64", "--width", "128", "--out", str(tmp_path / "g"), "--strict")
    assert code == 0, err
    from stereorisk.runtime import open_exported

    meta = open_exported(tmp_path / "g.ts", trusted=True).meta
    assert meta["arch"] == "gwcnet-g" and meta["head"] == "risk"
    # a wrong network named: one line, exit 1, nothing written
    code, out, err = run_cli(monkeypatch, capsys, "infer", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model",
                             f"acvnet:{ckpts['gwcnet-g']}", "--out", str(tmp_path / "bad"))
    assert code == 1 and "missing key 'concatconv.0.0.weight'" in err and "Traceback" not in err
    assert not any((tmp_path / "bad").glob("*.png"))


def test_models_lists_the_official_counts(monkeypatch, capsys):
    monkeypatch.setenv("COLUMNS", "200")
    code, out, _ = run_cli(monkeypatch, capsys, "models")
    assert code == 0
    for arch, n in OFFICIAL_PARAMETERS.items():
        assert any(arch in line and f"{n:,}" in line for line in out.splitlines()), arch


def test_benchmark_times_the_full_resolution_head():
    from stereorisk.export.benchmark import head_timing

    rows = head_timing("acvnet", (64, 128), 1)
    assert [r["stage"] for r in rows] == ["full"] and rows[0]["shape"] == "1x192x64x128"
    assert all(rows[0][k] > 0 for k in ("expectation_ms", "bisect11_ms", "exact_ms"))
