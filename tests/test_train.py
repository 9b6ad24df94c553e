"""Training on CPU with the tiny preset: loss goes down, resume is bit-exact, DDP ranks agree."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from stereorisk.nn.checkpoint import CheckpointError, load_checkpoint, model_from_checkpoint
from stereorisk.train.loop import Recipe, get_recipe, stereo_loss, train

from .tolerances import GRAD_ATOL, GRAD_RTOL

TINY = dict(preset="tiny", crop=(64, 128), batch_size=2, workers=0, synthetic_max_disp=32.0,
            colour_aug=True, occlusion_aug=False, val_samples=2, log_every=5, lr=2e-3, final_lr=2e-7)


def _skip_unless_bf16_trains() -> None:
    """bf16 training is refused where this CPU's bf16 backward fails the probe on deep volumes too
    (train.precision; a depth-2 fault alone is guarded)."""
    from stereorisk.train.precision import bf16_deep_fault

    if (fault := bf16_deep_fault()) is not None:
        pytest.skip(f"bf16 training refused here: {fault}")


def _recipe(**kw) -> Recipe:
    return get_recipe("synthetic", **{**TINY, **kw})


def _fixed_batch_loss(model, n: int = 4) -> float:
    from stereorisk.data import SyntheticStereo
    from stereorisk.train.loop import to_tensors, training_mask

    ds = SyntheticStereo(n, seed=999, height=64, width=128, max_disp=32.0)
    batch = [to_tensors(ds[i]) for i in range(n)]
    left = torch.stack([b["left"] for b in batch])
    right = torch.stack([b["right"] for b in batch])
    gt = torch.stack([b["disp"] for b in batch])
    valid = torch.stack([b["valid"] for b in batch])
    model.train()
    with torch.no_grad():
        out = model(left, right)
    return stereo_loss(out, gt, training_mask(gt, valid, model.cfg.max_disp), _recipe())[0].item()


def test_thirty_steps_reduce_the_loss(tmp_path: Path) -> None:
    recipe = _recipe(steps=30, val_every=30, ckpt_every=30)
    torch.manual_seed(recipe.seed)
    from stereorisk import build_model

    before = _fixed_batch_loss(build_model("tiny"))
    last = train(recipe, tmp_path)
    after = _fixed_batch_loss(model_from_checkpoint(last)[0])
    assert after < 0.8 * before, (before, after)


def test_resume_is_bit_exact(tmp_path: Path) -> None:
    recipe = _recipe(steps=20, val_every=100, ckpt_every=5)
    straight = load_checkpoint(train(recipe, tmp_path / "a"))
    first = train(recipe, tmp_path / "b", stop_after=10)
    assert load_checkpoint(first)["step"] == 10
    resumed = load_checkpoint(train(recipe, tmp_path / "b", resume=first))
    assert resumed["step"] == straight["step"] == 20
    for k, v in straight["model"].items():
        assert torch.equal(v, resumed["model"][k]), k
    assert straight["optimizer"]["state"][0]["exp_avg"].equal(resumed["optimizer"]["state"][0]["exp_avg"])
    assert sorted(p.name for p in (tmp_path / "a").glob("ckpt_*.pt")) == [f"ckpt_{s:07d}.pt" for s in (5, 10, 15, 20)]


def test_resume_keeps_the_recorded_precision_on_a_cpu_that_would_choose_another(tmp_path: Path, monkeypatch) -> None:
    import stereorisk.train.loop as training
    import stereorisk.train.precision as precision
    from stereorisk.errors import StereoRiskError

    fault = precision.bf16_deep_fault()  # this CPU's, measured before the monkeypatches below
    monkeypatch.setattr(precision, "cpu_supports_bf16", lambda: False)  # begun on an AVX2-only CPU
    first = train(_recipe(steps=4, val_every=100, ckpt_every=100), tmp_path, stop_after=2)
    assert load_checkpoint(first)["precision"] == "fp32"
    monkeypatch.setattr(precision, "cpu_supports_bf16", lambda: True)  # continued where auto means bf16
    monkeypatch.setattr(precision, "bf16_deep_fault", lambda: None)
    seen = []
    real = training.optimisation
    monkeypatch.setattr(training, "optimisation", lambda m, r, d: seen.append(real(m, r, d)[2]) or real(m, r, d))
    resumed = load_checkpoint(train(None, tmp_path, resume=first, stop_after=3))
    assert seen == [None] and resumed["precision"] == "fp32" and resumed["recipe"]["amp"] == "off"
    monkeypatch.setattr(precision, "bf16_deep_fault", lambda: fault)
    if fault is not None:  # a deliberate switch to bf16 is refused where bf16 gradients are wrong
        with pytest.raises(StereoRiskError, match="amp=off"):
            train(None, tmp_path, resume=tmp_path / "last.pt", amp="bf16")
        return
    switched = load_checkpoint(train(None, tmp_path, resume=tmp_path / "last.pt", amp="bf16"))
    assert seen[-1] == torch.bfloat16 and switched["precision"] == "bf16" and switched["step"] == 4


def test_cli_resume_takes_only_amp_from_set(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from stereorisk.cli.app import app

    ckpt = train(_recipe(steps=2, val_every=100, ckpt_every=100), tmp_path, stop_after=1)
    r = CliRunner().invoke(app, ["train", "--resume", str(ckpt), "--set", "lr=1"])
    assert r.exit_code == 1 and "only --set amp=" in str(r.exception)
    r = CliRunner().invoke(app, ["train", "--resume", str(ckpt), "--set", "amp=fast"])
    assert r.exit_code == 1 and "amp must be" in str(r.exception)
    r = CliRunner().invoke(app, ["train", "--resume", str(ckpt), "--set", "amp=off"])
    assert r.exit_code == 0, r.output
    assert load_checkpoint(ckpt)["step"] == 2 and load_checkpoint(ckpt)["recipe"]["amp"] == "off"


def test_checkpoint_is_weights_only_loadable(tmp_path: Path) -> None:
    last = train(_recipe(steps=2, val_every=2, ckpt_every=2), tmp_path)
    ckpt = torch.load(last, weights_only=True)  # the safe loader, directly
    assert ckpt["format"] == "stereorisk-checkpoint" and ckpt["step"] == 2
    assert ckpt["config"]["coarse_hypotheses"] == 16 and ckpt["recipe"]["preset"] == "tiny"
    assert set(ckpt) >= {"model", "optimizer", "scheduler", "rng", "metrics"}
    assert not list(tmp_path.glob("*.tmp*"))  # atomic writes leave no temporary files


def test_learning_rate_schedule_ends_at_final_lr(tmp_path: Path) -> None:
    recipe = _recipe(steps=12, val_every=100, ckpt_every=100)
    ckpt = load_checkpoint(train(recipe, tmp_path))
    last_lr = ckpt["scheduler"]["_last_lr"][0]
    assert 0 < last_lr < 0.02 * recipe.lr  # annealed linearly to ~final_lr, never negative


def test_not_a_checkpoint_is_one_line_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a zip")
    with pytest.raises(CheckpointError, match="not a loadable stereorisk checkpoint"):
        load_checkpoint(bad)
    torch.save({"hello": 1}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a stereorisk checkpoint"):
        load_checkpoint(tmp_path / "other.pt")


def test_recipes_are_data_and_overridable() -> None:
    sf = get_recipe("sceneflow")
    assert (sf.steps, sf.lr, sf.final_lr, sf.weight_decay, sf.crop) == (200_000, 2e-4, 2e-8, 1e-5, (320, 736))
    kt = get_recipe("kitti15", data="/x")
    assert (kt.steps, kt.lr, kt.final_lr) == (2_500, 5e-5, 5e-9)
    assert get_recipe("synthetic", steps=7).steps == 7
    with pytest.raises(ValueError, match="unknown recipe field"):
        get_recipe("synthetic", stepz=7)
    with pytest.raises(ValueError, match="multiple of 32"):
        get_recipe("synthetic", crop=(100, 128))


def test_cli_train_and_resume(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from stereorisk.cli.app import app

    args = ["train", "--recipe", "synthetic", "--preset", "tiny", "--steps", "4", "--crop", "64x128",
            "--batch-size", "1", "--workers", "0", "--set", "synthetic_max_disp=32", "--set", "val_samples=1",
            "--set", "ckpt_every=2", "--out", str(tmp_path / "run")]
    r = CliRunner().invoke(app, args + ["--stop-after", "2"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, ["train", "--resume", str(tmp_path / "run/last.pt")])
    assert r.exit_code == 0, r.output
    assert load_checkpoint(tmp_path / "run/last.pt")["step"] == 4
    assert any((tmp_path / "run/tb").iterdir())  # TensorBoard event files


def test_two_process_gloo_torchrun(tmp_path: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517",
           "-m", "stereorisk.cli.app", "train", "--recipe", "synthetic", "--preset", "tiny", "--steps", "3",
           "--crop", "64x128", "--batch-size", "2", "--workers", "0", "--set", "synthetic_max_disp=32",
           "--set", "val_samples=1", "--out", str(tmp_path / "ddp")]  # global batch 2: one sample per rank
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    ckpt = load_checkpoint(tmp_path / "ddp/last.pt")
    sums = ckpt["metrics"]["rank_checksums"]
    assert len(sums) == 2 and sums[0] == sums[1]
    assert ckpt["step"] == 3


def test_loss_weights_coarse_and_refined() -> None:
    gt = torch.tensor([[[1.0, 5.0]]])
    mask = torch.ones_like(gt, dtype=torch.bool)
    out = {"coarse": torch.tensor([[[1.5, 5.0]]]), "refined": torch.tensor([[[1.0, 8.0]]])}
    loss, terms = stereo_loss(out, gt, mask, _recipe())
    # smooth L1 (beta 1): coarse mean(0.5*0.25, 0) = 0.0625; refined mean(0, 3-0.5) = 1.25
    assert terms["loss_coarse"] == pytest.approx(0.0625) and terms["loss_refined"] == pytest.approx(1.25)
    assert loss.item() == pytest.approx(0.1 * 0.0625 + 1.25)
    np.testing.assert_allclose(stereo_loss(out, gt, ~mask, _recipe())[0].item(), 0.0)


def test_expectation_warmup_switches_head(tmp_path: Path) -> None:
    recipe = _recipe(steps=4, expectation_warmup=2, val_every=100, ckpt_every=2)
    train(recipe, tmp_path)
    assert load_checkpoint(tmp_path / "ckpt_0000002.pt")["config"]["head"] == "expectation"
    assert load_checkpoint(tmp_path / "last.pt")["config"]["head"] == "risk"


def test_autocast_dtype_rules() -> None:
    from stereorisk.errors import StereoRiskError
    from stereorisk.train.loop import autocast_dtype, cpu_supports_bf16
    from stereorisk.train.precision import bf16_deep_fault

    cpu = torch.device("cpu")
    sound = bf16_deep_fault() is None
    assert autocast_dtype("off", cpu) is None
    assert autocast_dtype("auto", cpu) is (torch.bfloat16 if cpu_supports_bf16() and sound else None)
    if sound:
        assert autocast_dtype("bf16", cpu) is torch.bfloat16
    else:
        with pytest.raises(StereoRiskError, match="amp=off"):
            autocast_dtype("bf16", cpu)
    with pytest.raises(ValueError, match="CUDA"):
        autocast_dtype("fp16", cpu)


def _conv3d_weight_grad_reference(x: torch.Tensor, upstream: torch.Tensor) -> torch.Tensor:
    """dL/dw of a 3x3x3, padding-1 Conv3d by brute force in float64: for each of the 27 kernel
    offsets, the sum over the volume of upstream gradient times the shifted input."""
    xp = torch.nn.functional.pad(x.double(), (1, 1, 1, 1, 1, 1))
    _, _, d, h, w = upstream.shape
    grad = torch.zeros(upstream.shape[1], x.shape[1], 3, 3, 3, dtype=torch.float64)
    for a in range(3):
        for b in range(3):
            for c in range(3):
                grad[:, :, a, b, c] = torch.einsum("nozyx,nizyx->oi", upstream.double(), xp[:, :, a:a + d, b:b + h, c:c + w])
    return grad


def test_the_bf16_probe_finds_what_a_sweep_of_conv3d_gradients_finds() -> None:
    """bf16_backward_fault() reports a fault exactly where the bf16 Conv3d weight gradient of some
    small depth-2 volume is wrong against a brute-force float64 sum (on the Zen 4 EPYC: 1e18 or NaN;
    elsewhere none), and bf16_deep_fault() exactly where one of depth 3 or 4 is, at this process's
    thread count."""
    from stereorisk.train.precision import bf16_backward_fault, bf16_deep_fault

    g = torch.Generator().manual_seed(7)
    wrong = []
    for cin, cout, d, h, w in [(c, o, d, h, w) for c in (1, 4, 16) for o in (8, 16, 32) for d in (1, 2, 3, 4)
                               for h, w in ((2, 8), (4, 8), (8, 16))]:
        x = torch.randn(1, cin, d, h, w, generator=g).bfloat16().float().requires_grad_(True)
        weight = (torch.randn(cout, cin, 3, 3, 3, generator=g) * 0.1).requires_grad_(True)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y = torch.nn.functional.conv3d(x, weight, padding=1)
        upstream = torch.randn(y.shape, generator=g).bfloat16()
        y.backward(upstream)
        ref = _conv3d_weight_grad_reference(x.detach(), upstream.float())
        err = float((weight.grad.double() - ref).abs().max() / ref.abs().max())
        if not err < 0.05:  # bf16's 8-bit mantissa: a right gradient is within ~0.5 %
            wrong.append((cin, cout, d, h, w, err))
    assert (bf16_backward_fault() is not None) == any(v[2] <= 2 for v in wrong), wrong[:5]
    assert (bf16_deep_fault() is not None) == any(v[2] > 2 for v in wrong), wrong[:5]


def test_auto_trains_in_fp32_and_says_why_where_the_bf16_backward_is_wrong(tmp_path: Path, monkeypatch) -> None:
    from typer.testing import CliRunner

    import stereorisk.train.precision as precision
    from stereorisk.cli.app import app

    monkeypatch.setattr(precision, "cpu_supports_bf16", lambda: True)
    monkeypatch.setattr(precision, "bf16_backward_fault", lambda: "this CPU's bf16 Conv3d weight gradient is wrong")
    monkeypatch.setattr(precision, "bf16_deep_fault", lambda: "this CPU's bf16 Conv3d weight gradient is wrong deep")
    args = ["train", "--recipe", "synthetic", "--preset", "tiny", "--steps", "1", "--crop", "64x128", "--batch-size", "1",
            "--workers", "0", "--set", "val_samples=1", "--set", "synthetic_max_disp=32", "--out"]
    r = CliRunner().invoke(app, args + [str(tmp_path / "a")])
    assert r.exit_code == 0, r.output
    assert "training in fp32, not bf16: this CPU's bf16 Conv3d weight gradient is wrong deep" in " ".join(r.output.split())
    assert load_checkpoint(tmp_path / "a/last.pt")["precision"] == "fp32"
    r = CliRunner().invoke(app, args + [str(tmp_path / "b"), "--set", "amp=bf16"])
    assert r.exit_code == 1 and "wrong deep; train in fp32 with `amp=off`" in str(r.exception)  # main() prints it
    assert not (tmp_path / "b").exists()  # refused before any folder is made
    # Depth 2 alone wrong (the Zen 4 EPYC's fault): bf16, those layers guarded, and it says so.
    monkeypatch.setattr(precision, "bf16_deep_fault", lambda: None)
    r = CliRunner().invoke(app, args + [str(tmp_path / "c")])
    assert r.exit_code == 0, r.output
    assert "training in bf16 with each Conv3d on a volume of depth 2 or less in fp32" in " ".join(r.output.split())
    assert load_checkpoint(tmp_path / "c/last.pt")["precision"] == "bf16"


def test_the_shallow_conv3d_guard_gives_float64_gradients_and_keeps_deep_layers_in_bf16(monkeypatch) -> None:
    """guard_shallow_conv3d: where the depth-2 fault is reported, a Conv3d on a depth-2 volume runs in
    fp32 under bf16 autocast (its weight gradient matches a brute-force float64 sum to fp32
    rounding, on every CPU, the faulty one included), one on a depth-4 volume stays bf16; where no
    fault is reported, nothing is guarded."""
    import stereorisk.train.precision as precision

    cpu = torch.device("cpu")
    monkeypatch.setattr(precision, "bf16_backward_fault", lambda: None)
    assert precision.guard_shallow_conv3d(torch.nn.Conv3d(4, 8, 3, padding=1), torch.bfloat16, cpu) == 0
    monkeypatch.setattr(precision, "bf16_backward_fault", lambda: "wrong")
    net = torch.nn.Sequential(torch.nn.Conv3d(4, 32, 3, padding=1, bias=False))
    assert precision.guard_shallow_conv3d(net, None, cpu) == 0  # fp32 training: nothing to guard
    assert precision.guard_shallow_conv3d(net, torch.bfloat16, cpu) == 1
    g = torch.Generator().manual_seed(3)
    for depth, dtype in ((2, torch.float32), (4, torch.bfloat16)):
        for _ in range(5):  # the fault changes from run to run
            x = torch.randn(1, 4, depth, 4, 8, generator=g)
            net.zero_grad()
            with torch.autocast("cpu", dtype=torch.bfloat16):
                y = net(x)
            assert y.dtype == dtype
            upstream = torch.randn(y.shape, generator=g)
            y.backward(upstream.to(y.dtype))
            ref = _conv3d_weight_grad_reference(x, upstream)
            err = float((net[0].weight.grad.double() - ref).abs().max() / ref.abs().max())
            assert err < (1e-5 if depth == 2 else 0.05) or (depth > 2 and precision.bf16_deep_fault()), err


def test_bf16_training_runs_convolutions_in_bf16_and_the_head_in_fp32(tmp_path: Path, monkeypatch) -> None:
    """amp=bf16 on CPU really autocasts (issue 14: it used to be a silent no-op), with the risk layer,
    softmax and sampling positions in fp32 as on CUDA, and (only) the Conv3d layers on depth-2
    volumes in fp32 where this CPU's bf16 gradient there is wrong."""
    _skip_unless_bf16_trains()
    import stereorisk.train.loop as train_mod
    from stereorisk.train.precision import bf16_backward_fault

    seen: dict[str, set] = {"conv3d": set(), "prob": set(), "head": set(), "grid": set()}
    real_build = train_mod.network_from_config

    def build(*a, **kw):
        model = real_build(*a, **kw)
        for m in model.modules():
            if isinstance(m, torch.nn.Conv3d):
                m.register_forward_hook(lambda mod, i, o: seen["conv3d"].add((i[0].shape[2] <= 2, o.dtype)) if mod.training else None)
        real_head = model.head

        def head(prob, disp):
            seen["prob"].add(prob.dtype)
            out = real_head(prob, disp)
            seen["head"].add(out.dtype)
            return out

        model.head = head
        return model

    real_grid = torch.nn.functional.grid_sample

    def grid_sample(inp, grid, *a, **kw):
        seen["grid"].add((inp.dtype, grid.dtype))
        return real_grid(inp, grid, *a, **kw)

    monkeypatch.setattr(train_mod, "network_from_config", build)
    monkeypatch.setattr(torch.nn.functional, "grid_sample", grid_sample)
    train(_recipe(steps=2, val_every=100, ckpt_every=100, amp="bf16"), tmp_path)
    shallow = torch.float32 if bf16_backward_fault() else torch.bfloat16
    assert {dt for low, dt in seen["conv3d"] if not low} == {torch.bfloat16}
    assert {dt for low, dt in seen["conv3d"] if low} <= {shallow}
    assert seen["prob"] == {torch.float32} and seen["head"] == {torch.float32}
    assert seen["grid"] == {(torch.float32, torch.float32)}


def test_bf16_and_fp32_training_agree_within_noise(tmp_path: Path) -> None:
    _skip_unless_bf16_trains()
    runs = {}
    for amp in ("off", "bf16"):
        torch.manual_seed(0)
        ckpt = load_checkpoint(train(_recipe(steps=12, val_every=100, ckpt_every=100, amp=amp), tmp_path / amp))
        runs[amp] = ckpt
    a, b = (model_from_checkpoint(tmp_path / k / "last.pt")[0] for k in ("off", "bf16"))
    diff = [not torch.equal(pa, pb) for pa, pb in zip(a.parameters(), b.parameters())]
    assert any(diff)  # bf16 changed the arithmetic
    la, lb = _fixed_batch_loss(a), _fixed_batch_loss(b)
    assert abs(la - lb) < 0.15 * la, (la, lb)


def test_non_finite_loss_stops_training_and_keeps_the_last_good_checkpoint(tmp_path: Path, monkeypatch) -> None:
    import stereorisk.train.loop as strain
    from stereorisk.train.loop import TrainingDiverged

    real, calls = strain.stereo_loss, {"n": 0}

    def nan_at_step_5(out, gt, mask, recipe):
        calls["n"] += 1
        loss, terms = real(out, gt, mask, recipe)
        if calls["n"] == 5:
            loss = loss * float("nan")
            terms = {**terms, "loss": float("nan")}
        return loss, terms

    monkeypatch.setattr(strain, "stereo_loss", nan_at_step_5)
    with pytest.raises(TrainingDiverged, match="non-finite.*step 4"):
        train(_recipe(steps=10, val_every=100, ckpt_every=2), tmp_path)
    state = load_checkpoint(tmp_path / "last.pt")
    assert state["step"] == 4 and all(torch.isfinite(v).all() for v in state["model"].values() if v.is_floating_point())


def test_weights_that_become_non_finite_are_never_saved(tmp_path: Path, monkeypatch) -> None:
    from stereorisk.train.loop import TrainingDiverged

    real, calls = torch.optim.AdamW.step, {"n": 0}

    def step_then_nan_at_3(self, *a, **k):  # an update that overflows, as a huge --lr does
        out = real(self, *a, **k)
        calls["n"] += 1
        if calls["n"] == 3:
            with torch.no_grad():
                self.param_groups[0]["params"][0].fill_(float("nan"))
        return out

    monkeypatch.setattr(torch.optim.AdamW, "step", step_then_nan_at_3)
    with pytest.raises(TrainingDiverged, match="weights became non-finite by step 3"):
        train(_recipe(steps=6, val_every=100, ckpt_every=1), tmp_path)
    assert load_checkpoint(tmp_path / "last.pt")["step"] == 2
    for ckpt in tmp_path.glob("*.pt"):
        state = load_checkpoint(ckpt)
        assert all(torch.isfinite(v).all() for v in state["model"].values() if v.is_floating_point()), ckpt


def test_a_non_finite_gradient_stops_training_before_any_weight_moves(tmp_path: Path, monkeypatch) -> None:
    """A NaN in one gradient (as the oneDNN bf16 Conv3d fault of train.precision writes) would make the
    clipped step NaN everywhere; the step is refused and the last good state is the one kept."""
    import stereorisk.train.loop as strain
    from stereorisk.train.loop import TrainingDiverged

    real, calls = torch.nn.utils.clip_grad_norm_, {"n": 0}

    def nan_gradient_at_step_3(params, *a, **k):
        params = list(params)
        calls["n"] += 1
        if calls["n"] == 3:
            params[0].grad.view(-1)[0] = float("nan")
        return real(params, *a, **k)

    monkeypatch.setattr(strain.torch.nn.utils, "clip_grad_norm_", nan_gradient_at_step_3)
    with pytest.raises(TrainingDiverged, match="gradient became non-finite.*stopped at step 2"):
        train(_recipe(steps=6, val_every=100, ckpt_every=1), tmp_path)
    state = load_checkpoint(tmp_path / "last.pt")
    assert state["step"] == 2 and all(torch.isfinite(v).all() for v in state["model"].values() if v.is_floating_point())


def test_init_of_another_architecture_is_refused(tmp_path: Path) -> None:
    from stereorisk import build_model
    from stereorisk.nn.checkpoint import save_checkpoint

    small = build_model("small")
    save_checkpoint(tmp_path / "small.pt", {"model": small.state_dict(), "config": small.cfg.to_dict(), "step": 0})
    with pytest.raises(ValueError, match="not the recipe's preset 'tiny'"):
        train(_recipe(steps=2, init=str(tmp_path / "small.pt")), tmp_path / "run")


def test_a_new_run_never_replaces_an_existing_runs_state(tmp_path: Path) -> None:
    last = train(_recipe(steps=2, val_every=100, ckpt_every=100), tmp_path)
    before = last.read_bytes()
    with pytest.raises(ValueError, match="already holds a run"):
        train(_recipe(steps=2, val_every=100, ckpt_every=100), tmp_path)
    assert last.read_bytes() == before
    train(_recipe(steps=2, val_every=100, ckpt_every=100, seed=5), tmp_path, force=True)
    assert load_checkpoint(last)["recipe"]["seed"] == 5


# --- global batch, accumulation, checkpointing, dry run, data selection (issue 21) -----------------

def _equal_count_batch(n: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random images, every pixel supervised (so each sample has the same number of loss terms)."""
    g = torch.Generator().manual_seed(seed)
    return {"left": torch.randint(0, 256, (n, 3, 64, 128), dtype=torch.uint8, generator=g),
            "right": torch.randint(0, 256, (n, 3, 64, 128), dtype=torch.uint8, generator=g),
            "disp": torch.rand(n, 64, 128, generator=g) * 28 + 1, "valid": torch.ones(n, 64, 128, dtype=torch.bool)}


def _grads_after_step(batches: list[dict], recipe: Recipe) -> dict[str, torch.Tensor]:
    from stereorisk.nn.networks import build_model
    from stereorisk.train.loop import _optimisation_step, _schedule

    torch.manual_seed(0)
    model = build_model("tiny", max_disp=32.0).train()
    for m in model.modules():  # running statistics: the step then cannot depend on how the batch is split
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    scaler = torch.amp.GradScaler("cuda", enabled=False)
    _optimisation_step(model, model, batches, recipe, torch.device("cpu"), None, opt, scaler, _schedule(opt, recipe))
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def test_gradient_accumulation_equals_one_step_over_the_whole_batch() -> None:
    """Two micro-batches of 2 give the gradient of one batch of 4 (the reference: no accumulation)."""
    batch = _equal_count_batch(4)
    halves = [{k: v[i : i + 2] for k, v in batch.items()} for i in (0, 2)]
    recipe = _recipe(batch_size=4, clip=1e6)
    whole = _grads_after_step([batch], recipe)
    accumulated = _grads_after_step(halves, _recipe(batch_size=4, grad_accum=2, clip=1e6))
    assert whole.keys() == accumulated.keys() and len(whole) > 10
    for name in whole:  # the same kernels, batch reductions in another order (tests/tolerances.py: GRAD_RTOL)
        torch.testing.assert_close(accumulated[name], whole[name], rtol=GRAD_RTOL, atol=1e-7, msg=name)
    one = _grads_after_step(halves[:1], recipe)  # and it is not just the first micro-batch's gradient
    assert any(not torch.allclose(one[n], whole[n], rtol=1e-2) for n in whole)


def test_global_batch_splits_into_devices_and_accumulation() -> None:
    r = get_recipe("sceneflow", data="x", batch_size=8, grad_accum=2)
    assert r.per_device_batch(1) == 4 and r.per_device_batch(4) == 1
    with pytest.raises(ValueError, match="does not split"):
        r.per_device_batch(3)
    assert get_recipe("sceneflow", data="x").batch_size == 8  # global batch 8, the lr's reference
    assert get_recipe("sceneflow", data="x").per_device_batch(4) == 2


def test_activation_checkpointing_changes_neither_gradients_nor_batch_norm_statistics() -> None:
    from stereorisk.nn.networks import build_model

    batch = _equal_count_batch(2, seed=3)
    runs = {}
    for on in (False, True):
        torch.manual_seed(0)
        model = build_model("tiny", max_disp=32.0).train()
        model.activation_checkpointing = on
        out = model(batch["left"], batch["right"])
        (out["refined"] - batch["disp"]).abs().mean().add(out["coarse"].mean()).backward()
        runs[on] = ({n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None},
                    {k: v.clone() for k, v in model.state_dict().items()})
    (g_off, s_off), (g_on, s_on) = runs[False], runs[True]
    assert g_off.keys() == g_on.keys()
    for n in g_off:  # recomputed activations: the same kernels on the same inputs, sums in another order
        torch.testing.assert_close(g_on[n], g_off[n], rtol=GRAD_RTOL, atol=GRAD_ATOL, msg=n)
    for k in s_off:  # running means / variances updated once, num_batches_tracked counted once
        torch.testing.assert_close(s_on[k], s_off[k], rtol=1e-5, atol=1e-7, msg=k)
    assert any(k.endswith("num_batches_tracked") and int(v) == 1 for k, v in s_on.items())


def test_val_samples_zero_trains_on_every_pair_and_kitti_mix_uses_both(tmp_path: Path) -> None:
    from stereorisk.train.loop import build_datasets
    from tests import fixtures

    fixtures.kitti12(tmp_path / "KITTI2012")
    fixtures.kitti15(tmp_path / "KITTI2015")
    train_all, val = build_datasets(get_recipe("kitti15", data=str(tmp_path / "KITTI2015"), val_samples=0), 192.0)
    assert len(train_all) == 2 and len(val) == 0
    train_some, val = build_datasets(get_recipe("kitti15", data=str(tmp_path / "KITTI2015")), 192.0)
    assert len(train_some) == 1 and len(val) == 1  # the default holds pairs out (at most a tenth, at least one)
    mix, val = build_datasets(get_recipe("kitti-mix", data=str(tmp_path), val_samples=0), 192.0)
    assert len(mix) == 4 and len(val) == 0
    assert len({s["left"].tobytes() for s in mix}) == 4  # KITTI 2012's two pairs and 2015's two
    mix, val = build_datasets(get_recipe("kitti-mix", data=str(tmp_path), val_samples=2), 192.0)
    assert len(mix) == 2 and len(val) == 2  # one held out of each benchmark
    # and it trains end to end on the mixed pairs of different sizes (cropped to one size)
    recipe = get_recipe("kitti-mix", data=str(tmp_path), preset="tiny", steps=2, batch_size=2, crop=(32, 64),
                        workers=0, val_samples=0, init=None, ckpt_every=1000)
    last = train(recipe, tmp_path / "run")
    assert load_checkpoint(last)["step"] == 2


def test_sceneflow_pass_reaches_the_training_set(tmp_path: Path) -> None:
    from stereorisk.train.loop import build_datasets
    from tests import fixtures

    fixtures.sceneflow(tmp_path)
    for name, passes in (("clean", {"cleanpass"}), ("final", {"finalpass"}), ("both", {"cleanpass", "finalpass"})):
        train_set, _ = build_datasets(get_recipe("sceneflow", data=str(tmp_path), sceneflow_pass=name), 192.0)
        assert {s["name"].split("_frames_")[1].split("_")[0] for s in train_set} == passes
    with pytest.raises(ValueError, match="sceneflow_pass"):
        get_recipe("sceneflow", data=str(tmp_path), sceneflow_pass="dirty")


def test_dry_run_memory_is_within_20_percent_of_a_real_step(tmp_path: Path) -> None:
    """--dry-run's peak against the resident peak of a real one-step ``stereorisk train`` process
    (os.wait4's ru_maxrss), at a size where the step holds most of the memory. fp32: bf16 autocast of
    the tiny preset at 256x512 crashes or stalls PyTorch 2.13's CPU Conv3d backward (docs/training.md)."""
    import re
    import shutil

    exe = shutil.which("stereorisk")
    if exe is None:
        pytest.skip("the stereorisk command is not installed")
    args = [exe, "train", "--recipe", "synthetic", "--preset", "tiny", "--crop", "256x512", "--batch-size", "2",
            "--set", "amp=off", "--set", "val_samples=0", "--workers", "0"]

    # The peak is read by a small Python parent: Linux carries a process's ru_maxrss across exec, so a
    # child spawned straight from this (large) pytest process would report pytest's own peak.
    wrapper = ("import resource, subprocess, sys; r = subprocess.run(sys.argv[1:]); "
               "print('CHILD_MAXRSS_KIB', resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss); sys.exit(r.returncode)")

    def run(extra: list[str]) -> tuple[str, float]:
        r = subprocess.run([sys.executable, "-c", wrapper, *args, *extra], capture_output=True, text=True,
                           env={**os.environ, "COLUMNS": "200", "OMP_NUM_THREADS": "2"}, cwd=tmp_path, timeout=600)
        assert r.returncode == 0, (r.stdout + r.stderr)[-2000:]
        kib = int(re.search(r"CHILD_MAXRSS_KIB (\d+)", r.stdout).group(1))
        return r.stdout, kib / 2**20  # KiB -> GiB (Linux)

    out, _ = run(["--dry-run"])
    reported = float(re.search(r"peak memory per device\s*│\s*([\d.]+) GiB", out).group(1))
    _, measured = run(["--steps", "1", "--out", str(tmp_path / "run")])
    assert abs(reported - measured) <= 0.2 * measured, (reported, measured)


def test_cli_refuses_a_batch_that_does_not_split_and_dry_run_with_resume(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from stereorisk.cli.app import app

    r = CliRunner().invoke(app, ["train", "--recipe", "synthetic", "--batch-size", "3", "--grad-accum", "2",
                                 "--out", str(tmp_path / "run")])
    assert r.exit_code != 0 and "grad_accum" in str(r.exception)
    assert not (tmp_path / "run").exists()  # refused before anything was written
    r = CliRunner().invoke(app, ["train", "--resume", str(tmp_path / "x.pt"), "--dry-run"])
    assert r.exit_code != 0 and "--dry-run" in str(r.exception)


def test_photo_pairs_and_zero_shot_augmentation_train_and_validate_per_kind(tmp_path: Path) -> None:
    """photo_share mixes photo pairs into the training set and into validation, whose metrics come
    per scene kind and pool to the overall figures; zero_shot_aug renders frames larger than the
    crop for scale/stretch; the photo-finetune recipe starts from the first shipped model's weights."""
    from stereorisk.data.mixed import MixedScenes
    from stereorisk.nn.networks import build_model
    from stereorisk.train.loop import build_datasets
    from stereorisk.train.validation import validate

    recipe = _recipe(photo_share=0.5, zero_shot_aug=True, val_samples=4)
    train_set, val = build_datasets(recipe, 32.0)
    assert isinstance(train_set, MixedScenes) and train_set[0]["left"].shape == (64 + 32, 128 + 64, 3)
    names = [val[i]["name"] for i in range(len(val))]
    assert sum(n.startswith("photo_") for n in names) == 2 and sum(n.startswith("synthetic_") for n in names) == 2
    torch.manual_seed(0)
    model = build_model("tiny", max_disp=32.0)
    m = validate(model, val, torch.device("cpu"), 32.0)
    assert {"epe", "bad3", "epe_photo", "epe_synthetic", "bad3_photo", "bad3_synthetic"} <= set(m)
    # pooled over pixels: between the two kinds' figures
    assert min(m["epe_photo"], m["epe_synthetic"]) - 1e-9 <= m["epe"] <= max(m["epe_photo"], m["epe_synthetic"]) + 1e-9
    last = load_checkpoint(train(_recipe(photo_share=0.5, zero_shot_aug=True, steps=2, val_every=2, val_samples=2),
                                 tmp_path / "run"))
    assert last["step"] == 2 and "val_epe_photo" in last["metrics"] and "val_epe_synthetic" in last["metrics"]
    with pytest.raises(ValueError, match="generators"):
        get_recipe("kitti15", data="x", photo_share=0.5)
    r = get_recipe("photo-finetune")
    assert r.init == "training/default-model/last.pt" and r.photo_share >= 0.5 and r.zero_shot_aug and r.preset == "small"
    first = Path(__file__).resolve().parents[1] / r.init  # the first campaign's final state, committed
    assert load_checkpoint(first)["recipe"]["preset"] == "small" and load_checkpoint(first)["step"] == 24_000


def test_a_sigterm_to_the_process_group_interrupts_the_run_resumably(tmp_path: Path) -> None:
    """A SIGTERM to the whole process group (a scheduler stopping a job, ``kill -- -PGID``) reaches
    the data worker too: the run must end as terminated (143) with a resumable checkpoint at its
    last step, not on the worker's death ("Connection reset by peer", or the loader's "worker killed
    by signal") with the steps since the last checkpoint lost, which it did before the workers
    ignored the signal."""
    import signal

    out = tmp_path / "run"
    exe = Path(sys.executable).with_name("stereorisk")
    cmd = [str(exe), "train", "--recipe", "synthetic", "--preset", "tiny", "--steps", "500", "--crop", "64x128",
           "--batch-size", "1", "--workers", "1", "--out", str(out), "--set", "log_every=1", "--set", "val_samples=0",
           "--set", "ckpt_every=1000"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines = []
    assert p.stdout is not None
    for line in p.stdout:  # until the trainer has made a few steps
        lines.append(line)
        if "step 3/" in line:
            break
    assert Path(f"/proc/{p.pid}/task/{p.pid}/children").read_text().split(), "no data worker running"
    os.killpg(p.pid, signal.SIGTERM)
    rest, _ = p.communicate(timeout=120)
    output = "".join(lines) + rest
    assert p.returncode == 143, output
    assert "interrupted at step" in output and "error" not in output and "Traceback" not in output, output
    assert 3 <= load_checkpoint(out / "last.pt")["step"] < 500
