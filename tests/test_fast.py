"""The ``fast`` network (issue 56, point 1): its outputs, its FLOP budget counted on the exported
ONNX graph (by a counter checked on a hand-made graph, and against torch's own counter), and an
export with risk and interval that passes the export gate and runs in the runtime."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from onnx import TensorProto, helper

from stereorisk.export.flops import onnx_flops
from stereorisk.nn.fast import build_fast

BUDGET_GFLOP = 25.0  # at 384x1248, the budget


def test_the_counter_counts_a_hand_made_graph() -> None:
    """Conv 3->8, 3x3, on 1x3x10x12 (pads 1): 2 * 8*10*12 outputs * 3*3*3 = 51,840 FLOPs; MatMul
    [4,5] x [5,6]: 2 * 24 * 5 = 240."""
    w = helper.make_tensor("w", TensorProto.FLOAT, [8, 3, 3, 3], np.zeros(216, np.float32))
    b = helper.make_tensor("b", TensorProto.FLOAT, [5, 6], np.zeros(30, np.float32))
    nodes = [helper.make_node("Conv", ["x", "w"], ["y"], name="/features/conv/Conv", pads=[1, 1, 1, 1]),
             helper.make_node("MatMul", ["a", "b"], ["c"], name="/head/MatMul")]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 10, 12]),
                                           helper.make_tensor_value_info("a", TensorProto.FLOAT, [4, 5])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, None),
                               helper.make_tensor_value_info("c", TensorProto.FLOAT, None)], [w, b])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    assert onnx_flops(model) == {"features": 51_840.0, "head": 240.0}


def test_outputs_in_training_and_eval() -> None:
    from stereorisk.nn.fast import FastStereo
    from stereorisk.nn.model import StereoRisk
    from stereorisk.nn.networks import build_model

    assert isinstance(build_model("fast"), FastStereo) and type(build_model("tiny")) is StereoRisk  # one builder for every preset
    torch.manual_seed(0)
    net = build_fast(iters=11)
    left, right = (torch.randint(0, 256, (2, 3, 64, 128)).float() for _ in range(2))
    out = net.train()(left, right)
    assert set(out) == {"refined", "log_probability"} and out["refined"].shape == (2, 64, 128)
    assert out["log_probability"].shape == (2, 192, 16, 32)  # the 1-px hypotheses at 1/4 resolution
    torch.testing.assert_close(out["log_probability"].exp().sum(1), torch.ones(2, 16, 32))
    net.eval()
    net.return_risk, net.interval = True, 0.9
    with torch.no_grad():
        disp, risk, lower, upper = net(left, right)
    assert all(t.shape == (2, 64, 128) for t in (disp, risk, lower, upper))
    assert torch.isfinite(disp).all() and (disp >= 0).all() and (disp <= 192).all()
    assert (lower <= disp + 1e-3).all() and (disp <= upper + 1e-3).all() and (risk >= 0).all()


def test_convex_upsampling_against_a_loop_over_pixels() -> None:
    """Each output pixel (4i+r, 4j+c) is sum_k w[k, 4r+c, i, j] * x[i+di_k, j+dj_k] over the 3x3
    neighbourhood (edge-replicated), computed here pixel by pixel; the weights sum to 1, so the
    result lies within each neighbourhood's range."""
    from stereorisk.nn.fast import ConvexUpsample

    torch.manual_seed(3)
    up = ConvexUpsample(6, factor=4)
    guide, x = torch.randn(2, 6, 3, 5), torch.rand(2, 3, 5) * 50
    w = up(guide)
    assert w.shape == (2, 9, 16, 3, 5) and torch.allclose(w.sum(1), torch.ones(2, 16, 3, 5))
    got = up.combine(x, w)
    want = torch.zeros(2, 12, 20)
    for b in range(2):
        for i in range(3):
            for j in range(5):
                for r in range(4):
                    for c in range(4):
                        for k in range(9):
                            ii, jj = min(max(i + k // 3 - 1, 0), 2), min(max(j + k % 3 - 1, 0), 4)
                            want[b, 4 * i + r, 4 * j + c] += w[b, k, 4 * r + c, i, j] * x[b, ii, jj]
    torch.testing.assert_close(got, want, atol=1e-4, rtol=0)


def test_the_hypotheses_are_interpolated_linearly_along_the_disparity_axis() -> None:
    """The network's 4-px hypotheses reach the 1-px grid by a fixed 1x1 convolution (one matrix per
    pixel, for the runtimes' sake): the same as torch's trilinear interpolation along that axis
    alone (half-pixel centres, ends clamped), then a softmax; the constant is not in checkpoints."""
    import torch.nn.functional as F

    from stereorisk.nn.networks import build_model

    net = build_model("fast").eval()
    logits = torch.randn(2, 48, 5, 7) * 3
    want = F.softmax(F.interpolate(logits.unsqueeze(1), scale_factor=(4.0, 1.0, 1.0), mode="trilinear",
                                   align_corners=False)[:, 0], dim=1)
    torch.testing.assert_close(net.probabilities(logits), want, atol=1e-6, rtol=1e-5)
    assert "to_pixels" not in net.state_dict()


@pytest.mark.parametrize("width", [4, 8])
def test_the_cost_filter_is_the_same_at_every_disparity(width: int) -> None:
    """The second design's filter (``fast-filter``) shares its weights along the disparity axis: a
    volume shifted by k hypotheses gives the filtered cost shifted by k (checked away from the ends
    of the axis, where the 3-tap convolution sees its zero padding), which a per-hypothesis 2-D
    network cannot promise; and each block's depthwise kernel is one per channel. Its correlation
    runs fused with the stem (one 1x1 convolution per plane): equal to GwcNet's group-wise
    correlation (``gwc_volume``) followed by the stem, as written; at the default 4 groups and
    channels and at the wider ``cost_width`` 8. In eval mode the filter runs disparity-major with its
    batch norms folded and a banded 1x1 convolution along the disparity axis (``_planes_major``, what
    exports run): ``f(left, right)`` takes that path, the reference below the layers as trained."""
    from stereorisk.nn.fast import CostFilter
    from stereorisk.nn.gwcnet import gwc_volume

    torch.manual_seed(4)
    f = CostFilter(2, hypotheses=24, features=16, groups=width, channels=width).eval()
    for m in f.modules():  # non-trivial statistics, so that eval-mode batch norms do something
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5), m.running_var.uniform_(0.5, 2.0)

    def from_volume(v: torch.Tensor) -> torch.Tensor:  # [1, width, 24, 6, 7] -> [1, 24, 6, 7]
        return f.filtered(f.stem(v.reshape(1, width, 24, 42)), 6, 7)

    v = torch.randn(1, width, 24, 6, 7)
    k, edge = 5, 2 * 2  # 2 blocks of 3 taps: 2 hypotheses of padding reach in from each end
    with torch.no_grad():
        a = from_volume(v)
        b = from_volume(torch.roll(v, k, dims=2))
        left, right = torch.randn(2, 16, 6, 30), torch.randn(2, 16, 6, 30)
        written = f.filtered(f.stem(gwc_volume(left, right, 24, width).reshape(2, width, 24, 180)), 6, 30)
        fused = f(left, right)
    assert a.shape == (1, 24, 6, 7)
    torch.testing.assert_close(b[:, k + edge:24 - edge], a[:, edge:24 - k - edge], atol=1e-5, rtol=0)
    assert all(blk.spatial.shape == (width, 1, 3, 3) for blk in f.blocks)
    assert fused.shape == (2, 24, 6, 30)
    torch.testing.assert_close(fused, written, atol=1e-5, rtol=1e-5)


def test_a_first_design_config_still_builds_the_first_design() -> None:
    """Checkpoints of the first fast run store no ``cost_filter``: they rebuild without the filter,
    with the same tensors; the field is the fast network's only."""
    from stereorisk.config import ArchConfig
    from stereorisk.errors import StereoRiskError
    from stereorisk.nn.networks import build_model, network_from_config

    stored = {k: v for k, v in build_fast().cfg.to_dict().items() if k != "cost_filter"}
    old = network_from_config(stored)
    assert old.cost_filter is None and set(old.state_dict()) == set(build_fast().state_dict())
    new = build_model("fast-filter")
    assert {k.split(".")[0] for k in set(new.state_dict()) - set(old.state_dict())} == {"cost_filter"}
    with pytest.raises(StereoRiskError, match="cost_filter"):
        ArchConfig(arch="gwcnet-g", cost_filter=2)
    # the filter's width: 4 where a checkpoint has no field (every one before it), 8 builds wider
    stored = {k: v for k, v in new.cfg.to_dict().items() if k != "cost_width"}
    assert network_from_config(stored).cost_filter.stem[0].weight.shape == (4, 4, 1, 1)
    wide = build_model("fast-filter", cost_width=8)
    assert wide.cost_filter.stem[0].weight.shape == (8, 8, 1, 1) and wide.cfg.cost_width == 8
    for bad in ({"cost_width": 6}, {"cost_width": True}, {"cost_filter": 0, "cost_width": 8}):
        with pytest.raises(StereoRiskError, match="cost_width"):
            ArchConfig(arch="fast", **bad)


@pytest.mark.parametrize("preset", ["fast", "fast-filter"])
def test_flop_budget_on_the_exported_graph(tmp_path: Path, preset: str) -> None:
    from stereorisk.export.benchmark import model_flops
    from stereorisk.export.pipeline import ExportOptions, export_model
    from stereorisk.nn.networks import build_model

    net = build_model(preset, iters=11).eval()
    opts = ExportOptions(formats=("onnx",), out=tmp_path / "fast", height=384, width=1248, dynamic=False, verify=False)
    stages = onnx_flops(export_model(net, opts, base=tmp_path / "fast").files[0])
    total = sum(stages.values()) / 1e9
    assert {"features", "context", "aggregation", "upsample"} <= set(stages)
    assert ("cost_filter" in stages) == (preset == "fast-filter")
    assert total <= BUDGET_GFLOP, stages
    assert total == pytest.approx(model_flops(net, 384, 1248) / 1e9, rel=0.02)  # two counters, one graph


@pytest.mark.parametrize("preset", ["fast", "fast-filter"])
def test_an_export_with_risk_and_interval_passes_the_gate_and_runs(tmp_path: Path, monkeypatch, preset: str) -> None:
    """Either design may ship (training/README, "The second design"): both export with risk and
    interval through the gate (onnxruntime and OpenVINO against PyTorch) and run in the runtime."""
    from stereorisk.export.pipeline import ExportOptions, export_model
    from stereorisk.nn.networks import build_model
    from stereorisk.runtime.predict import Predictor

    torch.manual_seed(1)
    net = build_model(preset, iters=11).eval()
    opts = ExportOptions(formats=("onnx",), out=tmp_path / "fast", height=64, width=128, dynamic=True, risk=True,
                         interval=0.9)
    result = export_model(net, opts, base=tmp_path / "fast")
    assert result.passed, result.checks
    predictor = Predictor.from_path(result.files[0], risk=True, interval="auto")
    assert predictor.info["arch"] == "fast"
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (70, 130, 3), dtype=np.uint8)
    maps = predictor.predict_maps(left, np.roll(left, -3, axis=1))
    assert maps["disparity"].shape == (70, 130) and np.isfinite(maps["risk"]).all()
    if preset == "fast":  # the name's plumbing is the same for either file
        _the_shipped_name_opens_it(result.files[0], left, tmp_path, monkeypatch, maps["disparity"])


def _the_shipped_name_opens_it(onnx: Path, left: np.ndarray, tmp_path: Path, monkeypatch, want: np.ndarray) -> None:
    """Issue 56, point 2: `--model fast` opens the package's fast.onnx (here a folder standing in
    for stereorisk/models), in the CLI as from Python; a missing one is a one-line error naming it."""
    import hashlib

    import cv2
    from typer.testing import CliRunner

    from stereorisk.cli.app import app
    from stereorisk.errors import StereoRiskError
    from stereorisk.runtime.predict import Predictor

    models = tmp_path / "models"
    monkeypatch.setattr("stereorisk.runtime.predict.MODELS_DIR", models)
    with pytest.raises(StereoRiskError, match=r"no fast model is installed .*fast\.onnx is missing"):
        Predictor.from_path("fast")
    models.mkdir()
    (models / "fast.onnx").write_bytes(onnx.read_bytes())
    assert Predictor.from_path("fast").info.model == str(models / "fast.onnx")
    # an `infer --ray` job carries the file to its actors, as it does any model file
    from stereorisk.infer.processing import InferSettings
    from stereorisk.infer.ray.job import ClusterJob
    from stereorisk.runtime.options import PredictorOptions

    job = ClusterJob("fast", PredictorOptions(), InferSettings(("pfm",)), str(tmp_path / "ray"))
    assert job.model == str(models / "fast.onnx")
    assert job.identity([])["model_sha256"] == hashlib.sha256(onnx.read_bytes()).hexdigest()
    for side, img in (("l", left), ("r", np.roll(left, -3, axis=1))):
        cv2.imwrite(str(tmp_path / f"{side}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    r = CliRunner().invoke(app, ["infer", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", "fast",
                                 "--format", "pfm", "--out", str(tmp_path / "out")])
    assert r.exit_code == 0, (r.output, r.exception)
    got = cv2.imread(str(tmp_path / "out" / "l_disp.pfm"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(got, want, atol=1e-4)


def test_the_fast_recipe_trains_resumes_and_its_checkpoint_runs(tmp_path: Path) -> None:
    """Issue 56, point 2's recipe (``fast-model``: preset ``fast``), shrunk to a few steps: the
    one-stage loss (no coarse term), a bit-exact resume, and a checkpoint the runtime opens as the
    ``fast`` network whose disparity equals the network's own."""
    from stereorisk.config import ArchConfig, get_config
    from stereorisk.nn.checkpoint import load_checkpoint, model_from_checkpoint
    from stereorisk.nn.fast import FastStereo
    from stereorisk.runtime.predict import Predictor
    from stereorisk.train.loop import get_recipe, train

    assert get_config("fast") == ArchConfig(arch="fast", head="risk")
    small = dict(crop=(64, 128), batch_size=2, workers=0, photo_share=0.0, synthetic_max_disp=32.0, val_samples=2,
                 val_every=100, ckpt_every=2, expectation_warmup=1, steps=4, log_every=1)
    recipe = get_recipe("fast-model", **small)
    assert recipe.preset == "fast" and recipe.zero_shot_aug and get_recipe("fast-model").photo_share == 0.6
    straight = load_checkpoint(train(recipe, tmp_path / "a"))
    first = train(recipe, tmp_path / "b", stop_after=2)
    resumed = load_checkpoint(train(recipe, tmp_path / "b", resume=first))
    assert straight["step"] == resumed["step"] == 4 and straight["config"]["arch"] == "fast"
    for k, v in straight["model"].items():
        assert torch.equal(v, resumed["model"][k]), k
    model, _ = model_from_checkpoint(tmp_path / "a" / "last.pt")
    assert isinstance(model, FastStereo) and model.cfg.head == "risk"
    model.configure_head(iters=11)  # the runtime runs a checkpoint with the export's fixed steps
    rng = np.random.default_rng(2)
    left = rng.integers(0, 256, (64, 128, 3), dtype=np.uint8)
    right = np.roll(left, -4, axis=1)
    predictor = Predictor.from_path(tmp_path / "a" / "last.pt")
    assert predictor.info.arch == "fast"
    with torch.no_grad():
        want = model.eval()(torch.from_numpy(left).permute(2, 0, 1)[None].float(),
                            torch.from_numpy(right).permute(2, 0, 1)[None].float())
    got = predictor(left, right)
    np.testing.assert_allclose(got, want[0].numpy(), atol=1e-4)
