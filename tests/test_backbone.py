"""The frozen ImageNet backbone (issue 51, points 1-2): EfficientNet-Lite0 is what it claims to be
(its weights load strictly, it computes what the definition they were saved from computes, it
recognises scikit-image's photographs), it never trains inside a stereo network, a grafted network
starts as the one it came from, and it exports through the gate."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
import torch
from typer.testing import CliRunner

from stereorisk.cli.app import app
from stereorisk.config import ModelConfig
from stereorisk.nn.efficientnet import IMAGENET_MEAN, IMAGENET_STD, lite0_state_dict, lite0_weights_file, pretrained_lite0
from stereorisk.nn.checkpoint import save_checkpoint
from stereorisk.nn.model import with_features
from stereorisk.nn.networks import build_model
from stereorisk.runtime import cpu_supports_bf16

CATS = set(range(281, 286))  # ImageNet's domestic cats: tabby, tiger cat, Persian, Siamese, Egyptian cat
CUPS = {504, 967, 968}  # coffee mug, espresso, cup


def _imagenet_input(image: np.ndarray) -> torch.Tensor:
    """The usual ImageNet evaluation transform: short side to 256, central 224 crop, mean/std."""
    h, w = image.shape[:2]
    s = 256 / min(h, w)
    r = cv2.resize(image, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
    y, x = (r.shape[0] - 224) // 2, (r.shape[1] - 224) // 2
    crop = r[y:y + 224, x:x + 224].astype(np.float32) / 255.0
    x = (crop - np.array(IMAGENET_MEAN, np.float32)) / np.array(IMAGENET_STD, np.float32)
    return torch.from_numpy(x).permute(2, 0, 1)[None]


@pytest.fixture(scope="module")
def lite0():
    return pretrained_lite0()


def test_lite0_recognises_a_cat_and_an_espresso(lite0) -> None:
    skimage = pytest.importorskip("skimage.data")
    for image, wanted in ((skimage.chelsea(), CATS), (skimage.coffee(), CUPS)):
        with torch.no_grad():
            top5 = set(lite0(_imagenet_input(image)).topk(5).indices[0].tolist())
        assert top5 & wanted, (top5, wanted)


def test_lite0_loads_every_key_and_computes_as_the_definition_it_was_saved_from(lite0) -> None:
    """Strict: the file's keys are exactly the network's. Reference: efficientnet_lite_pytorch (the
    definition the weights were saved from, TensorFlow's static "same" padding) gives the same logits."""
    state = lite0_state_dict()
    assert set(state) == set(lite0.state_dict())
    ref_pkg = pytest.importorskip("efficientnet_lite_pytorch")
    ref = ref_pkg.EfficientNet.from_pretrained("efficientnet-lite0", weights_path=str(lite0_weights_file())).eval()
    x = torch.randn(2, 3, 224, 224, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        mine, theirs = lite0(x), ref(x)
    assert torch.allclose(mine, theirs, atol=1e-4, rtol=1e-4), float((mine - theirs).abs().max())


def test_a_bad_weights_file_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "lite0.pth"
    bad.write_bytes(b"not a state dict")
    with pytest.raises(ValueError, match="not a loadable EfficientNet-Lite0 state dict"):
        pretrained_lite0(bad)


def test_a_config_without_features_is_resnet_and_unknown_features_are_refused() -> None:
    stored = build_model("tiny").cfg.to_dict()
    del stored["features"], stored["adaptor_channels"]  # a checkpoint written before the fields existed
    assert ModelConfig.from_dict(stored).features == "resnet"
    with pytest.raises(ValueError, match="features"):
        ModelConfig(features="vgg")


def _pair(seed: int, h: int = 64, w: int = 128) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    left = torch.rand(2, 3, h, w, generator=g) * 255
    return left, torch.roll(left, -3, dims=3)


def test_grafted_network_starts_as_its_source_and_its_backbone_never_trains() -> None:
    from stereorisk.train.loop import optimisation, get_recipe
    from stereorisk.train.loss import stereo_loss

    torch.manual_seed(0)
    src = build_model("tiny").eval()
    net = with_features(src, "lite0+resnet").eval()
    left, right = _pair(1)
    with torch.no_grad():
        assert torch.equal(src(left, right), net(left, right))  # the adaptor's outputs start at zero
    # the backbone holds ImageNet's weights (the classifier's own, first stages)
    imagenet = lite0_state_dict()
    assert all(torch.equal(v, imagenet[k]) for k, v in net.features.backbone.state_dict().items())

    frozen = {k: v.clone() for k, v in net.features.backbone.state_dict().items()}  # weights and BN statistics
    adaptor = {k: v.clone() for k, v in net.features.adaptor.state_dict().items()}
    net.train()
    recipe = get_recipe("synthetic", preset="tiny", steps=10)
    opt, _, _, _ = optimisation(net, recipe, torch.device("cpu"))
    gt = torch.full((2, 64, 128), 3.0)
    for _ in range(2):
        opt.zero_grad()
        out = net(left, right)
        stereo_loss(out, gt, torch.ones_like(gt, dtype=torch.bool), recipe)[0].backward()
        opt.step()
    assert all(torch.equal(v, frozen[k]) for k, v in net.features.backbone.state_dict().items())
    assert all(not m.training for m in net.features.backbone.modules())
    assert any(not torch.equal(v, adaptor[k]) for k, v in net.features.adaptor.state_dict().items())


def test_grafting_lite0_alone_keeps_the_aggregation_and_drops_the_resnet() -> None:
    src = build_model("tiny")
    net = with_features(src, "lite0")
    keys = set(net.state_dict())
    assert not any(k.startswith("features.stem") or k.startswith("features.stage") for k in keys)
    for k, v in src.state_dict().items():
        if k.startswith(("coarse.", "fine.")):
            assert torch.equal(v, net.state_dict()[k]), k


@pytest.fixture(scope="module")
def lite0_ckpt(tmp_path_factory) -> Path:
    """A tiny lite0+resnet network trained 12 steps from a new run (ImageNet backbone loaded by the
    loop, the adaptor's outputs moved off zero by training), then its adaptor's outputs scaled to He
    size so that the frozen backbone, not only the ResNet, drives the cost volumes the gate checks."""
    from stereorisk.train.loop import get_recipe, train

    recipe = get_recipe("synthetic", preset="tiny", steps=12, crop=(64, 128), batch_size=2, workers=0,
                        synthetic_max_disp=32.0, val_samples=1, val_every=100, ckpt_every=100, lr=2e-3,
                        final_lr=2e-7, seed=1, features="lite0+resnet")
    path = train(recipe, tmp_path_factory.mktemp("lite0"))
    state = torch.load(path, weights_only=True)["model"]
    imagenet = lite0_state_dict()
    assert all(torch.equal(state[f"features.backbone.{k}"], v) for k, v in imagenet.items()
               if f"features.backbone.{k}" in state)
    assert float(state["features.adaptor.out4.weight"].abs().max()) > 0
    ckpt = torch.load(path, weights_only=True)
    for k in ("features.adaptor.out4.weight", "features.adaptor.out2.weight"):
        w = ckpt["model"][k]
        ckpt["model"][k] = w * (2.0 / w[0].numel()) ** 0.5 / float(w.std())
    save_checkpoint(path, {k: v for k, v in ckpt.items() if k not in ("format", "format_version")})
    return path


def test_a_lite0_network_exports_with_its_backbone_and_passes_the_gate(lite0_ckpt: Path, tmp_path: Path) -> None:
    """ONNX (onnxruntime and OpenVINO fp32; bf16 where the CPU has it) and torch.export, through --strict."""
    r = CliRunner().invoke(app, ["export", "--onnx", "--pt2", "--dynamic", "--strict", "--risk", "--checkpoint", str(lite0_ckpt),
                                 "--out", str(tmp_path / "m"), "--height", "256", "--width", "256", "--iters", "11",
                                 *(["--check-bf16"] if cpu_supports_bf16() else [])])
    assert r.exit_code == 0, (r.output, r.exception)
    # --strict fails the command when a check fails; the table's rows show OpenVINO ran the gate too,
    # and the .pt2 (whose loader allows only the operators stereorisk exports call: ReLU6 is one now)
    verdicts = re.findall(r"│\s*(yes|NO)\s*│\s*$", r.output, flags=re.M)
    assert verdicts and set(verdicts) == {"yes"}, r.output
    assert r.output.count("(openvino)") == 2 and "m.pt2" in r.output, r.output
    graph = onnx.load(str(tmp_path / "m.onnx")).graph
    assert sum(n.op_type == "Conv" and any(a.name == "group" and a.i > 1 for a in n.attribute) for n in graph.node) == 5
