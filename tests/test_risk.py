"""The risk layer against float64 brute-force minimisation of the risk and finite differences."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import stereorisk.nn.risk as risk_mod
from stereorisk import expectation, l1_risk
from tests.reference import g_of, minimise

N = 192
D = np.arange(N, dtype=np.float64)  # the coarse grid: 0..191 px


def _distributions(kind: str, n_pix: int, rng: np.random.Generator, n: int = N) -> np.ndarray:
    """``[P, n]`` probability rows of a given family."""
    x = np.arange(n)[None]
    if kind == "random":  # softmax of random logits: flat-ish, the hardest case for the bracket
        z = rng.normal(0, 2.0, (n_pix, n))
    elif kind == "unimodal":
        mu = rng.uniform(0.03 * n, 0.97 * n, (n_pix, 1))
        z = -np.abs(x - mu) / rng.uniform(0.5, 4, (n_pix, 1))
    elif kind == "bimodal":
        mu1 = rng.uniform(0.03 * n, 0.45 * n, (n_pix, 1))
        mu2 = rng.uniform(0.55 * n, 0.97 * n, (n_pix, 1))
        w = rng.uniform(0.55, 0.8, (n_pix, 1))
        pdf = w * np.exp(-((x - mu1) ** 2) / 8) + (1 - w) * np.exp(-((x - mu2) ** 2) / 8)
        z = np.log(pdf + 1e-30)
    else:
        raise ValueError(kind)
    z = z - z.max(1, keepdims=True)
    p = np.exp(z)
    return p / p.sum(1, keepdims=True)


def _to_volume(p: np.ndarray) -> torch.Tensor:
    """``[P,N]`` -> ``[1,N,1,P]`` float32."""
    return torch.from_numpy(p.T.copy()).float().view(1, p.shape[1], 1, p.shape[0])


@pytest.mark.parametrize("kind", ["random", "unimodal", "bimodal"])
@pytest.mark.parametrize("kernel", ["laplacian", "gaussian"])
def test_fixed_iterations_match_brute_force(kind: str, kernel: str) -> None:
    rng = np.random.default_rng({"random": 0, "unimodal": 1, "bimodal": 2}[kind])
    p = _distributions(kind, 300, rng)
    y = l1_risk(_to_volume(p), torch.from_numpy(D).float(), iters=11, kernel=kernel)
    ref = minimise(p, D, 1.1, kernel)
    err = np.abs(y.numpy().ravel() - ref)
    assert err.max() <= 0.05, f"max error {err.max():.4f} px"


def test_bimodal_l1_takes_dominant_mode_expectation_does_not() -> None:
    x = np.arange(N)
    pdf = 0.65 * np.exp(-((x - 40) ** 2) / 8) + 0.35 * np.exp(-((x - 150) ** 2) / 8)
    p = (pdf / pdf.sum())[None]
    y = l1_risk(_to_volume(p), torch.from_numpy(D).float(), iters=11).item()
    e = expectation(_to_volume(p), torch.from_numpy(D).float()).item()
    # The median sits inside the dominant mode (std 2 px; at its 0.5/0.65 quantile, ~41.5 px).
    assert abs(y - 40) < 3 and abs(y - minimise(p, D)[0]) < 0.05
    expected_mean = float((p[0] * x).sum())  # hand-computable: ~0.65*40 + 0.35*150
    assert abs(e - expected_mean) < 1e-3 and 70 < e < 90  # between the modes, far from both


def test_adaptive_meets_tolerance_and_agrees_with_fixed() -> None:
    rng = np.random.default_rng(3)
    p = _distributions("unimodal", 200, rng)
    vol, d = _to_volume(p), torch.from_numpy(D).float()
    y_ad = l1_risk(vol, d, tol=0.1).numpy().ravel().astype(np.float64)
    y_fx = l1_risk(vol, d, iters=11).numpy().ravel()
    assert np.abs(g_of(y_ad, p, D)).max() <= 0.1 + 1e-4  # the stopping rule of Algorithm 1
    # |G| <= tol pins y to within tol / G' of the root (G' = sum_j p_j exp(-|y-d_j|/sigma) / sigma),
    # and 11 fixed steps to within 0.047 px: the two forms agree to the sum of both bounds.
    y_star = minimise(p, D)
    gprime = np.minimum(*(np.sum(p * np.exp(-np.abs(v[:, None] - D) / 1.1), 1) / 1.1 for v in (y_ad, y_star)))
    assert (np.abs(y_ad - y_fx) <= 1.2 * 0.1 / gprime + 0.05).all()
    assert np.median(np.abs(y_ad - y_fx)) < 0.3
    y_tight = l1_risk(vol, d, tol=1e-4).numpy().ravel()
    assert np.abs(y_tight - minimise(p, D)).max() < 0.01


def test_per_pixel_hypotheses_equal_shared() -> None:
    rng = np.random.default_rng(4)
    p = _distributions("bimodal", 64, rng, n=16)
    hyp = np.sort(rng.uniform(0, 30, 16))
    vol = _to_volume(p)
    shared = l1_risk(vol, torch.from_numpy(hyp).float(), iters=15)
    per_pixel = l1_risk(vol, torch.from_numpy(hyp).float().view(1, 16, 1, 1).expand_as(vol).contiguous(), iters=15)
    torch.testing.assert_close(shared, per_pixel, rtol=0, atol=0)
    assert np.abs(shared.numpy().ravel() - minimise(p, hyp)).max() < 30 / 2**16 + 1e-4


def test_per_pixel_non_uniform_hypotheses_match_brute_force() -> None:
    rng = np.random.default_rng(5)
    p = _distributions("random", 50, rng, n=16)
    hyp = np.sort(rng.uniform(0, 20, (50, 16)), axis=1)  # a different grid for every pixel
    d = torch.from_numpy(hyp.T.copy()).float().view(1, 16, 1, 50)
    y = l1_risk(_to_volume(p), d, iters=20).numpy().ravel()
    assert np.abs(y - minimise(p, hyp)).max() < 1e-3


@pytest.mark.parametrize("kernel", ["laplacian", "gaussian"])
def test_ift_gradient_matches_finite_differences(kernel: str) -> None:
    rng = np.random.default_rng(6)
    n = 24
    hyp = np.arange(n, dtype=np.float64) * 1.0
    p = _distributions("unimodal", 6, rng, n=n) * 0.7 + _distributions("random", 6, rng, n=n) * 0.3
    vol = _to_volume(p).requires_grad_(True)
    y = l1_risk(vol, torch.from_numpy(hyp).float(), iters=30, kernel=kernel)
    y.sum().backward()
    grad = vol.grad.view(n, -1).T.numpy().astype(np.float64)  # [P, N]

    h = 1e-4  # golden section on F resolves y to ~1e-7 px (sqrt of float64 eps), so h >> 1e-7
    fd = np.zeros_like(p)
    for i in range(n):  # perturb one unnormalised probability at a time: dy/dp_i exactly
        e = np.zeros(n)
        e[i] = h
        fd[:, i] = (minimise(p + e, hyp, 1.1, kernel) - minimise(p - e, hyp, 1.1, kernel)) / (2 * h)

    # Only where the paper's clip of the denominator is inactive is the IFT gradient exact.
    w = np.exp(-np.abs(minimise(p, hyp, 1.1, kernel)[:, None] - hyp) / 1.1) if kernel == "laplacian" else None
    if w is not None:
        assert ((p * w).sum(1) > 0.1).all()
    rel = np.abs(grad - fd).max() / np.abs(fd).max()
    assert rel <= 1e-2, f"relative error {rel:.2e}"


def test_ift_gradient_wrt_hypotheses() -> None:
    rng = np.random.default_rng(7)
    n = 12
    p = _distributions("unimodal", 4, rng, n=n)
    hyp = np.sort(rng.uniform(0, 12, (4, n)), axis=1)
    d = torch.from_numpy(hyp.T.copy()).float().view(1, n, 1, 4).requires_grad_(True)
    l1_risk(_to_volume(p), d, iters=30).sum().backward()
    grad = d.grad.view(n, 4).T.numpy()
    h = 1e-4  # golden section on F resolves y to ~1e-7 px (sqrt of float64 eps), so h >> 1e-7
    fd = np.zeros_like(hyp)
    for i in range(n):
        e = np.zeros(n)
        e[i] = h
        fd[:, i] = (minimise(p, hyp + e) - minimise(p, hyp - e)) / (2 * h)
    assert np.abs(grad - fd).max() / np.abs(fd).max() <= 1e-2


def test_clip_limits_gradient_of_flat_distribution() -> None:
    p = np.full((1, N), 1.0 / N)  # denominator sum p_j exp(-|y-d_j|/sigma) ~ 0.011 < 0.1
    vol = _to_volume(p).requires_grad_(True)
    y = l1_risk(vol, torch.from_numpy(D).float(), iters=11)
    y.sum().backward()
    c = np.sign(D - y.item()) * (1 - np.exp(-np.abs(y.item() - D) / 1.1))
    expected = 1.1 * c / 0.1  # the formula with the denominator clipped to 0.1, by hand
    np.testing.assert_allclose(vol.grad.view(-1).numpy(), expected, rtol=1e-4, atol=1e-6)


def test_no_gradient_through_bisection_steps() -> None:
    """The backward graph is one IFT node fed straight by the input: the steps are not recorded."""
    vol = torch.softmax(torch.randn(1, 16, 2, 2), 1).requires_grad_(True)
    y = l1_risk(vol, torch.arange(16.0), iters=11)
    assert type(y.grad_fn).__name__ == "_L1RiskBackward"
    parents = [f for f, _ in y.grad_fn.next_functions if f is not None]
    assert [type(f).__name__ for f in parents] == ["AccumulateGrad"]
    assert parents[0].variable is vol


def _count_steps(monkeypatch) -> list[int]:
    calls = [0]
    orig = risk_mod._g

    def counting(*a, **k):
        calls[0] += 1
        return orig(*a, **k)

    monkeypatch.setattr(risk_mod, "_g", counting)
    return calls


def test_adaptive_cap_holds_for_fp16_and_nan(monkeypatch) -> None:
    rng = np.random.default_rng(9)
    p = torch.from_numpy(_distributions("random", 32, rng).T.copy()).view(1, N, 4, 8)
    p16 = p.half()
    p16[0, :, 0, 0] = float("nan")  # a whole NaN pixel
    p16[0, 5, 1, 1] = float("inf")  # and a single Inf entry
    calls = _count_steps(monkeypatch)
    y = l1_risk(p16, torch.arange(N, dtype=torch.float16), tol=0.0)  # tol 0: never met
    assert calls[0] == risk_mod.MAX_ADAPTIVE_ITERS
    assert y.dtype == torch.float32 and torch.isfinite(y).all()
    # A pixel without finite mass is treated as uniform: the median of 0..191 is 95.5.
    assert abs(y[0, 0, 0].item() - 95.5) < 1e-3


def test_nan_pixels_give_finite_values_and_gradients() -> None:
    rng = np.random.default_rng(10)
    logits = torch.from_numpy(rng.normal(size=(1, 16, 2, 2))).float().requires_grad_(True)
    prob = torch.softmax(logits, 1)
    prob = torch.where(torch.arange(4).view(1, 1, 2, 2) == 0, torch.full_like(prob, float("nan")), prob)
    y = l1_risk(prob, torch.arange(16.0), iters=11)
    y.sum().backward()
    assert torch.isfinite(y).all() and torch.isfinite(logits.grad).all()


def test_runs_in_fp32_under_autocast() -> None:
    rng = np.random.default_rng(11)
    p = _to_volume(_distributions("unimodal", 40, rng))
    d = torch.from_numpy(D).float()
    ref = l1_risk(p, d, iters=11)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = l1_risk(p, d, iters=11)
        e = expectation(p, d)
    assert y.dtype == torch.float32 and e.dtype == torch.float32
    torch.testing.assert_close(y, ref, rtol=0, atol=0)


def test_expectation_is_the_mean() -> None:
    p = torch.tensor([0.2, 0.5, 0.3]).view(1, 3, 1, 1)
    assert expectation(p, torch.tensor([1.0, 4.0, 10.0])).item() == pytest.approx(0.2 + 2.0 + 3.0)


def test_bad_arguments() -> None:
    p = torch.full((1, 4, 1, 1), 0.25)
    with pytest.raises(ValueError, match="kernel"):
        l1_risk(p, torch.arange(4.0), kernel="cauchy")
    with pytest.raises(ValueError, match="iters"):
        l1_risk(p, torch.arange(4.0), iters=0)
    with pytest.raises(ValueError, match="hypotheses"):
        l1_risk(p, torch.arange(5.0))


# --- the closed-form solver ---------------------------------------------------------------------

def _family(kind: str, rng: np.random.Generator, n: int = N, pix: int = 300) -> np.ndarray:
    if kind == "peaked":  # nearly one-hot, at and between grid points, also at the range ends
        p = _distributions("unimodal", pix, rng, n=n) ** 8
        p[:3] = 0.0
        p[0, 0], p[1, -1], p[2, n // 2] = 1.0, 1.0, 1.0
        return p / p.sum(1, keepdims=True)
    return _distributions(kind, pix, rng, n=n)


@pytest.mark.parametrize("sigma", [1.1, 0.5])
@pytest.mark.parametrize("kind", ["random", "unimodal", "bimodal", "peaked"])
def test_exact_solver_matches_brute_force_and_30_step_bisection(kind: str, sigma: float) -> None:
    # 192 hypotheses over 192 px: the factors exp(range / sigma) of the float64 form reach e^384 here
    rng = np.random.default_rng({"random": 10, "unimodal": 11, "bimodal": 12, "peaked": 13}[kind])
    p = _family(kind, rng)
    vol = _to_volume(p)
    y = l1_risk(vol, torch.from_numpy(D).float(), sigma=sigma, solver="exact")
    assert y.dtype == torch.float32 and y.shape == (1, 1, 300)
    ref = minimise(p, D, sigma)
    assert np.abs(y.numpy().ravel() - ref).max() <= 0.01
    y30 = l1_risk(vol, torch.from_numpy(D).float(), sigma=sigma, iters=30)
    assert (y - y30).abs().max() <= 0.01


@pytest.mark.parametrize("n", [48, 50, 7, 2])
def test_uniform_grid_solvers_match_brute_force_at_other_sizes(n: int) -> None:
    # 48 = the small preset; 50 and 7 do not split into equal blocks (padded), 2 is the minimum
    rng = np.random.default_rng(n)
    d = np.arange(n) * (192.0 / n)
    p = np.concatenate([_family("random", rng, n, 100), _family("peaked", rng, n, 100)])
    ref = minimise(p, d, 1.1)
    vol, dv = _to_volume(p), torch.from_numpy(d).float()
    for kw in ({"solver": "exact"}, {"iters": 30, "uniform": True}):
        y = l1_risk(vol, dv, **kw).numpy().ravel()
        assert np.abs(y - ref).max() <= 0.01, kw
    # the prefix-sum bisection takes the same steps as the direct one: same result at 11 steps
    fast = l1_risk(vol, dv, iters=11, uniform=True)
    direct = l1_risk(vol, dv, iters=11)
    assert (fast - direct).abs().max() <= 1e-3


@pytest.mark.parametrize("sigma", [1.1, 0.5])
def test_exact_solver_with_per_pixel_uniform_hypotheses(sigma: float) -> None:
    # the refined stage: each pixel has its own uniform grid (offset and spacing), 16 hypotheses,
    # spacings up to 12.8 px (a 192 px range)
    rng = np.random.default_rng(14)
    n, pix = 16, 400
    start = rng.uniform(0, 150, (pix, 1))
    step = rng.uniform(0.1, 12.8, (pix, 1))
    d = start + step * np.arange(n)[None]
    p = np.concatenate([_distributions("random", pix // 2, rng, n=n), _family("peaked", rng, n, pix // 2)])
    dv = torch.from_numpy(d.T.copy()).float().view(1, n, 1, pix)
    ref = minimise(p, d, sigma)
    for kw in ({"solver": "exact"}, {"iters": 30, "uniform": True}):
        y = l1_risk(_to_volume(p), dv, sigma=sigma, **kw)
        assert np.abs(y.numpy().ravel() - ref).max() <= 0.01, kw


def test_solvers_run_no_float64_op() -> None:
    """Every op the uniform-grid solvers dispatch, recorded below PyTorch's dispatcher: none makes or
    reads a float64 tensor (TensorRT and other runtimes have no float64)."""
    from torch.utils._python_dispatch import TorchDispatchMode
    from torch.utils._pytree import tree_leaves

    seen: set[torch.dtype] = set()

    class Dtypes(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            seen.update(t.dtype for t in tree_leaves((args, kwargs, out)) if isinstance(t, torch.Tensor))
            return out

    rng = np.random.default_rng(16)
    shared = (_to_volume(_family("random", rng, 48, 64)), torch.arange(48.0) * 4.0)
    per_pixel = (_to_volume(_family("random", rng, 16, 64)),
                 torch.from_numpy(rng.uniform(0, 100, (1, 1, 1, 64))).float() + torch.arange(16.0).view(1, 16, 1, 1))
    with Dtypes():
        for prob, disp in (shared, per_pixel):
            l1_risk(prob, disp, solver="exact")
            l1_risk(prob, disp, iters=11, uniform=True)
    assert torch.float32 in seen and torch.float64 not in seen, seen


def test_exact_solver_shares_the_ift_gradient() -> None:
    rng = np.random.default_rng(15)
    p = torch.from_numpy(_distributions("unimodal", 50, rng, n=48)).float()
    logits = torch.log(p.T.reshape(1, 48, 1, 50)).requires_grad_(True)
    d = torch.arange(48.0) * 4.0
    grads = []
    for solver in ("exact", "bisect"):
        logits.grad = None
        y = l1_risk(torch.softmax(logits, 1), d, solver=solver, iters=30 if solver == "bisect" else None)
        y.sum().backward()
        grads.append(logits.grad.clone())
    torch.testing.assert_close(grads[0], grads[1], atol=1e-3, rtol=1e-3)
    with pytest.raises(ValueError, match="Laplacian"):
        l1_risk(torch.softmax(logits, 1), d, solver="exact", kernel="gaussian")
    with pytest.raises(ValueError, match="unknown solver"):
        l1_risk(torch.softmax(logits, 1), d, solver="magic")


@pytest.mark.parametrize("kernel", ["laplacian", "gaussian"])
def test_risk_value_is_the_integral_of_the_absolute_error(kernel: str) -> None:
    """F(y) = integral |y - x| p(x) dx by dense numerical quadrature of the interpolated density
    (not the closed form), at the minimiser and at arbitrary points; min F over y is at l1_risk's y."""
    rng = np.random.default_rng(11)
    n, n_pix, sigma = 24, 40, 1.1
    p = _distributions("bimodal", n_pix // 2, rng, n=n)
    p = np.concatenate([p, _distributions("random", n_pix // 2, rng, n=n)])
    d = np.sort(rng.uniform(0, 60, (n_pix, n)), axis=1)  # per-pixel, non-uniform hypotheses
    prob = torch.from_numpy(p.T.copy()).float().view(1, n, 1, n_pix)
    disp = torch.from_numpy(d.T.copy()).float().view(1, n, 1, n_pix)
    y_star = l1_risk(prob, disp, sigma=sigma, iters=30, kernel=kernel)
    x = np.linspace(-40.0, 100.0, 280_001)
    dx = x[1] - x[0]
    for y in (y_star, torch.from_numpy(rng.uniform(0, 60, (1, 1, n_pix))).float()):
        got = risk_mod.risk_value(y, prob, disp, sigma=sigma, kernel=kernel).numpy().ravel()
        yv = y.numpy().ravel().astype(np.float64)
        for j in range(0, n_pix, 7):
            t = x[None] - d[j][:, None]
            k = (np.exp(-np.abs(t) / sigma) / (2 * sigma) if kernel == "laplacian"
                 else np.exp(-0.5 * (t / sigma) ** 2) / (sigma * np.sqrt(2 * np.pi)))
            density = (p[j][:, None] * k).sum(0)
            expected = float((np.abs(yv[j] - x) * density).sum() * dx)
            assert got[j] == pytest.approx(expected, abs=2e-4, rel=1e-4)
    at_min = risk_mod.risk_value(y_star, prob, disp, sigma=sigma, kernel=kernel)
    for shift in (-0.3, 0.3):
        assert (risk_mod.risk_value(y_star + shift, prob, disp, sigma=sigma, kernel=kernel) >= at_min - 1e-5).all()
    assert (at_min >= sigma * (1.0 if kernel == "laplacian" else np.sqrt(2 / np.pi)) - 1e-4).all()  # kernel's own spread
