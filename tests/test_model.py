"""The network: shapes, units, gradients, determinism and the paper preset's parameter count."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from stereorisk import PRESETS, build_model, get_config, model_from_config
from stereorisk.config import ModelConfig
from stereorisk.nn.model import window_min_max
from stereorisk.nn.volume import concat_volume


def _pair(h: int, w: int, b: int = 1, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, h, w, generator=g) * 255, torch.rand(b, 3, h, w, generator=g) * 255


# --- parameter count derived from the appendix tables, layer by layer --------------------------

def _conv(cin: int, cout: int, k: int, dims: int, bn: bool = True, bias: bool = False) -> int:
    return k**dims * cin * cout + (2 * cout if bn else 0) + (cout if bias else 0)


def _block(cin: int, cout: int, stride: int = 1) -> int:
    skip = _conv(cin, cout, 1, 2) if cin != cout or stride != 1 else 0  # 1x1 projection + BN
    return _conv(cin, cout, 3, 2) + _conv(cout, cout, 3, 2) + skip


def _features(c: ModelConfig) -> int:
    s, (c1, c2, c3, c4), (b1, b2, b3, b4) = c.stem_channels, c.stage_channels, c.stage_blocks
    n = _conv(3, s, 3, 2) + 2 * _conv(s, s, 3, 2)  # Stem-1..3
    for cin, cout, blocks, stride in ((s, c1, b1, 1), (c1, c2, b2, 2), (c2, c3, b3, 1), (c3, c4, b4, 1)):
        n += _block(cin, cout, stride) + (blocks - 1) * _block(cout, cout)  # Stage-1..4
    n += len(c.spp_pools) * _conv(c4, c.spp_channels, 3, 2)  # Branch-1..4
    concat = c2 + c4 + len(c.spp_pools) * c.spp_channels
    n += _conv(concat, c.fusion_channels, 3, 2) + _conv(c.fusion_channels, c.coarse_features, 1, 2, bn=False)
    if c.coarse_features != c1:
        n += c.coarse_features * c1
    return n + _conv(c1, c.fine_features, 3, 2, bn=False, bias=True)  # Fusion-2


def _hourglass(C: int) -> int:
    att = lambda ch, hid: _conv(ch, hid, 3, 3) + _conv(hid, ch, 3, 3, bn=False, bias=True)  # noqa: E731
    return (
        _conv(C, 2 * C, 3, 3) + _conv(2 * C, 2 * C, 3, 3)  # Conv-1, Conv-2
        + _conv(2 * C, 4 * C, 3, 3) + _conv(4 * C, 4 * C, 3, 3)  # Conv-3, Conv-4
        + att(4 * C, C) + _conv(4 * C, 2 * C, 3, 3) + att(2 * C, C)  # Atte-4, Conv-5, Atte-5
        + _conv(2 * C, C, 3, 3) + att(C, C)  # Conv-6, Atte-6
    )


def _aggregation(cin: int, C: int, hourglasses: int) -> int:
    reduce = _conv(cin, C, 3, 3) + _conv(C, C, 3, 3)
    classify = _conv(C, C, 3, 3) + _conv(C, 1, 3, 3, bn=False)
    return reduce + hourglasses * _hourglass(C) + classify


def _expected_params(c: ModelConfig) -> dict[str, int]:
    return {
        "features": _features(c),
        "coarse": _aggregation(2 * c.coarse_features, c.coarse_channels, c.coarse_hourglasses),
        "fine": _aggregation(2 * c.fine_features, c.fine_channels, c.fine_hourglasses),
    }


@pytest.mark.parametrize("preset", list(PRESETS))
def test_parameter_count_matches_the_tables(preset: str) -> None:
    model = build_model(preset)
    got = {name: sum(p.numel() for p in getattr(model, name).parameters()) for name in ("features", "coarse", "fine")}
    assert got == _expected_params(get_config(preset))
    assert sum(got.values()) == sum(p.numel() for p in model.parameters())


def test_paper_parameter_count() -> None:
    total = sum(p.numel() for p in build_model("paper").parameters())
    print(f"paper preset: {total:,} parameters (paper reports 11.96 M)")
    # features 3,475,248 + coarse aggregation 4,594,752 + refined aggregation 1,149,984.
    assert total == 9_219_984


@pytest.mark.parametrize("preset", list(PRESETS))
def test_shapes_and_range(preset: str) -> None:
    model = build_model(preset)
    left, right = _pair(64, 128, b=2)
    out = model(left, right)
    assert set(out) == {"coarse", "refined"}
    for v in out.values():
        assert v.shape == (2, 64, 128) and v.dtype == torch.float32 and torch.isfinite(v).all()
    model.eval()
    with torch.no_grad():
        y = model(left.to(torch.uint8), right.to(torch.uint8))  # uint8 input works too
    assert y.shape == (2, 64, 128)
    assert float(y.min()) >= -get_config(preset).min_range and float(y.max()) <= get_config(preset).max_disp + 1


class _PeakAt(nn.Module):
    """Stands in for an aggregation module: logits peaked at hypothesis ``index`` everywhere."""

    def __init__(self, n: int, index: int) -> None:
        super().__init__()
        self.n, self.index = n, index

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        b, _, n, h, w = volume.shape
        logits = torch.full((b, n, h, w), -50.0)
        logits[:, self.index] = 50.0
        return logits


@pytest.mark.parametrize("head", ["risk", "expectation"])
def test_output_units_are_full_resolution_pixels(head: str) -> None:
    """Coarse hypothesis j is j * max_disp / N full-res px; the refined stage keeps its top hypothesis."""
    model = build_model("tiny", head=head, iters=20).train()
    cfg = model.cfg
    j = 5
    model.coarse = _PeakAt(cfg.coarse_hypotheses, j)
    model.fine = _PeakAt(cfg.fine_hypotheses, cfg.fine_hypotheses - 1)
    out = model(*_pair(64, 96))
    coarse_px = j * cfg.max_disp / cfg.coarse_hypotheses  # 5 * 64 / 16 = 20 px
    torch.testing.assert_close(out["coarse"], torch.full_like(out["coarse"], coarse_px), atol=1e-3, rtol=0)
    # Constant coarse map -> the window range collapses and is widened to min_range around it:
    # the top refined hypothesis is coarse + min_range / 2.
    expected = coarse_px + cfg.min_range / 2
    torch.testing.assert_close(out["refined"], torch.full_like(out["refined"], expected), atol=1e-3, rtol=0)


@pytest.mark.parametrize("head", ["risk", "expectation"])
@pytest.mark.parametrize("preset", ["tiny", "small"])
def test_backward_gives_finite_gradients_everywhere(preset: str, head: str) -> None:
    torch.manual_seed(0)
    model = build_model(preset, head=head)
    out = model(*_pair(64, 128, b=2))
    target = torch.rand(2, 64, 128) * 40
    loss = 0.1 * nn.functional.smooth_l1_loss(out["coarse"], target) + nn.functional.smooth_l1_loss(out["refined"], target)
    loss.backward()
    for group in ("features", "coarse", "fine"):
        grads = [p.grad for p in getattr(model, group).parameters()]
        assert all(g is not None and torch.isfinite(g).all() for g in grads), group
        assert sum(float(g.abs().sum()) for g in grads) > 0, f"no gradient reaches {group}"


def test_eval_is_deterministic() -> None:
    torch.manual_seed(0)
    model = build_model("tiny").eval()
    left, right = _pair(64, 128)
    with torch.no_grad():
        a, b = model(left, right), model(left, right)
    assert torch.equal(a, b)


def test_paper_preset_on_a_small_crop() -> None:
    """128x256: the 1/4 map (32x64) is smaller than the 64x64 SPP pool, which must not fail."""
    model = build_model("paper", iters=11).eval()
    with torch.no_grad():
        y = model(*_pair(128, 256))
    assert y.shape == (1, 128, 256) and torch.isfinite(y).all()


def test_inputs_not_multiple_of_32_are_rejected() -> None:
    model = build_model("tiny").eval()
    with pytest.raises(ValueError, match="multiple of 32"):
        model(*_pair(60, 128))
    with pytest.raises(ValueError, match="differ"):
        model(torch.zeros(1, 3, 64, 64), torch.zeros(1, 3, 64, 96))


def test_config_round_trip_and_validation() -> None:
    cfg = get_config("small", head="expectation", iters=11)
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    assert isinstance(model_from_config(cfg.to_dict()), nn.Module)
    with pytest.raises(ValueError, match="head"):
        get_config("small", head="median")
    with pytest.raises(ValueError, match="preset"):
        build_model("huge")
    with pytest.raises(ValueError, match="unknown ModelConfig keys"):
        ModelConfig.from_dict({"max_disp": 192, "layers": 3})


def test_concat_volume_matches_a_shift_loop() -> None:
    """Integer hypotheses reproduce PSMNet's loop volume; fractional ones interpolate linearly."""
    g = torch.Generator().manual_seed(1)
    left, right = torch.randn(2, 3, 5, 9, generator=g), torch.randn(2, 3, 5, 9, generator=g)
    vol = concat_volume(left, right, torch.tensor([0.0, 1.0, 3.0]).view(1, 3, 1, 1))
    ref = torch.zeros(2, 6, 3, 5, 9)
    for k, d in enumerate((0, 1, 3)):
        ref[:, :3, k, :, d:] = left[:, :, :, d:]
        ref[:, 3:, k, :, d:] = right[:, :, :, : 9 - d]
    torch.testing.assert_close(vol, ref)
    half = concat_volume(left, right, torch.full((2, 1, 5, 9), 1.5))
    x = 4
    torch.testing.assert_close(half[:, 3:, 0, :, x], 0.5 * (right[..., x - 1] + right[..., x - 2]))


def test_window_min_max_matches_brute_force() -> None:
    rng = np.random.default_rng(2)
    d = rng.uniform(0, 50, (1, 17, 23)).astype(np.float32)
    lo, hi = window_min_max(torch.from_numpy(d), 12)
    pad = np.pad(d[0], ((5, 6), (5, 6)), mode="edge")
    for y in range(17):
        for x in range(23):
            win = pad[y : y + 12, x : x + 12]
            assert lo[0, y, x] == win.min() and hi[0, y, x] == win.max()


def test_refined_hypotheses_span_the_window() -> None:
    model = build_model("tiny")
    coarse = torch.zeros(1, 16, 16)
    coarse[0, 8, 8] = 10.0
    hyp = model.refined_hypotheses(coarse)
    assert hyp.shape == (1, model.cfg.fine_hypotheses, 16, 16)
    assert torch.all(hyp[:, 1:] >= hyp[:, :-1])  # sorted
    assert hyp[0, 0, 8, 8] == 0.0 and hyp[0, -1, 8, 8] == 10.0  # min..max of the 12x12 window
    assert hyp[0, -1, 0, 0] - hyp[0, 0, 0, 0] == pytest.approx(model.cfg.min_range)  # widened


def test_window_range_is_the_window_of_the_opened_and_closed_map() -> None:
    """Against scipy's grey opening / closing (replicated borders) and a brute-force window."""
    from scipy import ndimage

    from stereorisk.nn.model import window_range

    rng = np.random.default_rng(3)
    d = rng.uniform(0, 50, (1, 19, 25)).astype(np.float32)
    torch.testing.assert_close(window_range(torch.from_numpy(d), 12), window_min_max(torch.from_numpy(d), 12))  # 1: off
    for k in (3, 5):
        lo, hi = window_range(torch.from_numpy(d), 12, k)
        opened, closed = (np.pad(f(d[0], size=k, mode="nearest"), ((5, 6), (5, 6)), mode="edge")
                          for f in (ndimage.grey_opening, ndimage.grey_closing))
        for y in range(19):
            for x in range(25):
                assert hi[0, y, x] == opened[y : y + 12, x : x + 12].max()
                assert lo[0, y, x] == closed[y : y + 12, x : x + 12].min()


def test_range_opening_drops_a_lone_near_spot_and_keeps_a_near_object() -> None:
    model = build_model("tiny", range_opening=3)
    coarse = torch.zeros(1, 24, 24)
    coarse[0, 5, 5] = 100.0  # one outlier pixel: gone, the range around it stays at min_range
    coarse[0, 14:18, 14:18] = 60.0  # a 4x4 near surface: kept
    hyp = model.refined_hypotheses(coarse)
    assert hyp[0, -1, 5, 5] == pytest.approx(model.cfg.min_range / 2) and hyp[0, 0, 5, 5] == pytest.approx(-model.cfg.min_range / 2)
    assert hyp[0, -1, 16, 16] == 60.0 and hyp[0, 0, 16, 16] == 0.0
    assert build_model("tiny").refined_hypotheses(coarse)[0, -1, 5, 5] == 100.0  # without: stretched to the outlier
    for bad in (2, 0, 17):
        with pytest.raises(ValueError, match="range_opening"):
            build_model("tiny", range_opening=bad)


def test_risk_edge_adds_its_px_times_the_mass_on_the_last_hypothesis() -> None:
    """``risk_edge``: the risk output gains risk_edge px x the mass on the last hypothesis, checked
    against a brute-force integral of |y - x| under the Laplacian-smoothed density; the disparity
    and every pixel without mass there are unchanged."""
    model = build_model("tiny", risk_edge=16.0)
    model.eval()
    model.return_risk = True
    disp = torch.arange(8, dtype=torch.float32)  # hypotheses 0..7 px
    prob = torch.zeros(1, 8, 1, 3)
    prob[0, 3, 0, 0] = 1.0  # one mode inside the range
    prob[0, 7, 0, 1] = 1.0  # all mass on the last hypothesis
    prob[0, 3, 0, 2] = prob[0, 7, 0, 2] = 0.5  # half there
    y = torch.tensor([[[3.0, 7.0, 5.0]]])
    out_y, risk = model.head_outputs(y, prob, disp)
    x = np.linspace(-40.0, 50.0, 180001)
    sigma = model.cfg.sigma
    for j in range(3):
        density = sum(float(p) * np.exp(-np.abs(x - float(d)) / sigma) / (2 * sigma) for p, d in zip(prob[0, :, 0, j], disp))
        reference = np.trapezoid(np.abs(float(y[0, 0, j]) - x) * density, x) + 16.0 * float(prob[0, 7, 0, j])
        assert float(risk[0, 0, j]) == pytest.approx(reference, abs=1e-3)
    assert torch.equal(out_y, y)
    plain = build_model("tiny")
    plain.eval()
    plain.return_risk = True
    assert float(plain.head_outputs(y, prob, disp)[1][0, 0, 0]) == pytest.approx(float(risk[0, 0, 0]))
    for bad in (-1.0, float("nan"), 2000.0):
        with pytest.raises(ValueError, match="risk_edge"):
            build_model("tiny", risk_edge=bad)


def test_risk_edge_moves_the_risk_up_only_and_never_the_disparity() -> None:
    """In the cascade's forward pass the switch changes nothing but the risk, raised by at most risk_edge px."""
    torch.manual_seed(0)
    model = build_model("tiny")
    model.eval()
    model.return_risk = True
    left, right = torch.rand(1, 3, 64, 128) * 255, torch.rand(1, 3, 64, 128) * 255
    with torch.no_grad():
        d0, r0 = model(left, right)
        model.configure_head(risk_edge=16.0)
        d1, r1 = model(left, right)
    assert torch.equal(d0, d1)
    lift = r1 - r0
    assert float(lift.min()) >= -1e-5 and float(lift.max()) <= 16.0 + 1e-4 and float(lift.max()) > 0
