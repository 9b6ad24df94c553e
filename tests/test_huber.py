"""The Huber-risk head (the paper's loss ablation) against a float64 quadrature minimiser of the
Huber risk, finite differences, and its two limits (L1 risk, expectation)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stereorisk import build_model
from stereorisk.nn.risk import count_iterations, expectation, huber_risk, l1_risk
from tests.reference import minimise_huber
from tests.test_risk import _distributions, _to_volume

N = 48
D = np.arange(N, dtype=np.float64) * 4.0  # the small preset's coarse grid: 0..188 px, 4 px apart


@pytest.mark.parametrize("kernel", ["laplacian", "gaussian"])
@pytest.mark.parametrize("beta", [1.0, 4.0, 10.0])
def test_huber_head_matches_quadrature_minimiser(kernel: str, beta: float) -> None:
    rng = np.random.default_rng(int(beta) + (kernel == "gaussian") * 100)
    p = np.concatenate([_distributions(kind, 4, rng, N) for kind in ("random", "unimodal", "bimodal")])
    ref = minimise_huber(p, D, beta, 1.1, kernel)
    y = huber_risk(_to_volume(p), torch.from_numpy(D).float(), beta=beta, iters=24, kernel=kernel)
    err = np.abs(y.numpy().ravel() - ref)
    assert err.max() <= 0.01, f"max error {err.max():.4f} px"
    # the adaptive form (Algorithm 1's stopping rule at a small tolerance) agrees too
    y_ad = huber_risk(_to_volume(p), torch.from_numpy(D).float(), beta=beta, tol=1e-6, kernel=kernel)
    assert np.abs(y_ad.numpy().ravel() - ref).max() <= 0.01


def test_huber_limits_are_l1_risk_and_expectation() -> None:
    rng = np.random.default_rng(7)
    p = _to_volume(np.concatenate([_distributions(k, 20, rng, N) for k in ("unimodal", "bimodal")]))
    d = torch.from_numpy(D).float()
    l1 = l1_risk(p, d, iters=24)
    assert (huber_risk(p, d, beta=0.01, iters=24) - l1).abs().max() <= 0.02
    mean = expectation(p, d)
    assert (huber_risk(p, d, beta=1000.0, iters=24) - mean).abs().max() <= 0.01
    # in between, the Huber minimiser moves monotonically from the median towards the mean
    gaps = [float((huber_risk(p, d, beta=b, iters=24) - mean).abs().mean()) for b in (1.0, 4.0, 10.0, 40.0)]
    assert gaps == sorted(gaps, reverse=True)


@pytest.mark.parametrize("beta", [1.0, 10.0])
def test_huber_ift_gradient_matches_finite_differences_of_the_minimiser(beta: float) -> None:
    # Peaked distributions, where the IFT denominator is not clipped: the gradient is exact there.
    rng = np.random.default_rng(3)
    mu = np.array([[10.3], [23.6], [37.1]])  # hypothesis indices: sharp modes between two hypotheses
    z = -np.abs(np.arange(N)[None] - mu) / 0.6
    p = np.exp(z) / np.exp(z).sum(1, keepdims=True)
    prob = _to_volume(p).double().float().requires_grad_(True)
    y = huber_risk(prob, torch.from_numpy(D).float(), beta=beta, iters=30)
    y.sum().backward()
    grad = prob.grad.view(N, -1).T.numpy()  # [P, N]
    h = 1e-4
    for i in rng.choice(N, 6, replace=False):
        up, down = p.copy(), p.copy()
        up[:, i] += h
        down[:, i] -= h
        fd = (minimise_huber(up, D, beta, step=0.005) - minimise_huber(down, D, beta, step=0.005)) / (2 * h)
        assert np.allclose(grad[:, i], fd, rtol=0.05, atol=0.05), (i, grad[:, i], fd)


def test_iteration_counts_follow_the_stopping_rule() -> None:
    rng = np.random.default_rng(5)
    p = _to_volume(_distributions("unimodal", 50, rng, N))
    d = torch.from_numpy(D).float()
    means = []
    for tol in (0.3, 0.1, 0.01):
        with count_iterations() as counts:
            l1_risk(p, d, tol=tol)
        assert counts.pixels == 50 and 1 <= counts.max <= 40
        means.append(counts.mean)
    assert means[0] < means[1] < means[2]  # a tighter tolerance takes more halvings
    # against the count of a plain loop of Algorithm 1 (float64 G from the closed form)
    with count_iterations() as counts:
        l1_risk(p[..., :1], d, tol=0.1)
    q = p[0, :, 0, 0].double().numpy()
    lo, hi, n = D[0], D[-1], 0
    while True:
        n += 1
        mid = 0.5 * (lo + hi)
        t = mid - D
        g = float(np.sum(q * np.sign(t) * (1 - np.exp(-np.abs(t) / 1.1))))
        if abs(g) <= 0.1:
            break
        lo, hi = (lo, mid) if g > 0 else (mid, hi)
    assert counts.max == n


def test_network_trains_with_the_huber_head_and_exports_without_loops(tmp_path) -> None:
    onnx = pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    torch.manual_seed(0)
    model = build_model("tiny", head="huber", beta=4.0)
    left, right = torch.rand(1, 3, 64, 128) * 255, torch.rand(1, 3, 64, 128) * 255
    out = model(left, right)
    (out["refined"].mean() + out["coarse"].mean()).backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert any(float(g.abs().sum()) > 0 for g in grads)

    model.eval().configure_head(iters=11)
    path = tmp_path / "huber.onnx"
    torch.onnx.export(model, (left, right), str(path), input_names=["left", "right"], output_names=["disparity"],
                      opset_version=17, dynamo=False)
    ops = {n.op_type for n in onnx.load(str(path)).graph.node}
    assert not ops & {"Loop", "If", "Scan"}
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(None, {"left": left.numpy(), "right": right.numpy()})[0]
    with torch.no_grad():
        want = model(left, right).numpy()
    assert np.abs(got - want).max() <= 1e-3


def test_huber_head_refuses_the_exact_solver_and_bad_beta() -> None:
    with pytest.raises(ValueError, match="Huber"):
        build_model("tiny", head="huber", solver="exact")
    with pytest.raises(ValueError, match="beta"):
        build_model("tiny", head="huber", beta=0.0)
    with pytest.raises(ValueError, match="beta"):
        huber_risk(torch.ones(1, 4, 1, 1) / 4, torch.arange(4.0), beta=float("nan"))
