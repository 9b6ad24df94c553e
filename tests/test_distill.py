"""Distillation of a cascade's coarse distribution into the fast network (stereorisk.train.distill)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.fixtures import tiny_checkpoint
from stereorisk.errors import StereoRiskError


def test_the_pool_shares_each_pixel_hypothesis_between_its_two_teacher_hypotheses() -> None:
    """Hand-computed columns for teacher hypotheses 0, 4, 8 px and 1-px points 0-9: 2 px half to 0 and
    half to 4, 5 px a quarter to 8, 9 px (past the last) all to 8. Columns sum to 1 and keep the
    mean inside the span."""
    from stereorisk.train.distill import pool_matrix

    p = pool_matrix(torch.tensor([0.0, 4.0, 8.0]), 10).numpy()
    want = np.zeros((3, 10))
    for j in range(9):
        i, frac = divmod(j, 4)
        want[i, j] += 1.0 - frac / 4.0
        if frac:
            want[i + 1, j] += frac / 4.0
    want[2, 8], want[2, 9] = 1.0, 1.0
    np.testing.assert_allclose(p, want, atol=1e-7)
    assert p[0, 2] == p[1, 2] == 0.5 and p[2, 5] == 0.25
    np.testing.assert_allclose(p.sum(0), np.ones(10), atol=1e-7)
    np.testing.assert_allclose(np.array([0.0, 4.0, 8.0]) @ p[:, :9], np.arange(9.0), atol=1e-6)


def test_the_kl_term_is_torchs_kl_divergence_and_zero_on_itself() -> None:
    from stereorisk.train.distill import kl_per_pixel

    torch.manual_seed(0)
    t = torch.softmax(torch.randn(2, 7, 3, 4), 1)
    t[0, :3, 0, 0] = 0.0  # zero target masses: 0 log 0 = 0
    t = t / t.sum(1, keepdim=True)
    log_q = torch.log_softmax(torch.randn(2, 7, 3, 4), 1)
    want = torch.nn.functional.kl_div(log_q, t, reduction="none").sum(1)
    torch.testing.assert_close(kl_per_pixel(t, log_q.exp()), want, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(kl_per_pixel(t, t), torch.zeros(2, 3, 4), atol=1e-6, rtol=0)
    assert bool((kl_per_pixel(t, log_q.exp()) > 0).all())
    assert bool(torch.isfinite(kl_per_pixel(t, torch.zeros_like(t))).all())  # an underflowed q: large, finite


def _fast_student(max_disp: float = 64.0):
    from stereorisk.config import get_config
    from stereorisk.nn.networks import network_from_config

    return network_from_config(get_config("fast-filter", max_disp=max_disp)).train()


def test_the_teacher_gives_its_coarse_distribution_and_pools_the_student_onto_it(tmp_path: Path) -> None:
    """The targets are the teacher checkpoint's coarse distribution (a reference loaded on its own);
    the pooled student is a distribution over the teacher's 16 hypotheses with the student's mean
    (its mass inside 0-60 px); the teacher never trains."""
    from stereorisk.nn.checkpoint import model_from_checkpoint
    from stereorisk.train.distill import Teacher

    path = tiny_checkpoint(tmp_path / "teacher.pt")
    teacher = Teacher(path, _fast_student(), torch.device("cpu"))
    assert not any(p.requires_grad for p in teacher.model.parameters()) and not teacher.model.training
    rng = np.random.default_rng(1)
    left = torch.from_numpy(rng.integers(0, 256, (2, 3, 64, 128)).astype(np.float32))
    right = torch.roll(left, -5, dims=3)
    reference, _ = model_from_checkpoint(path)
    with torch.no_grad():
        want, hyp4 = reference.eval().coarse_probabilities(left, right)
    t = teacher.targets(left, right)
    assert t.shape == (2, 16, 16, 32)
    torch.testing.assert_close(t, want)
    logits = torch.randn(2, 64, 16, 32)
    logits[:, 61:] = -1e4  # no mass past the teacher's last hypothesis, 60 px
    q = torch.softmax(logits, 1)
    pooled = teacher.pooled(torch.log_softmax(logits, 1))
    assert pooled.shape == (2, 16, 16, 32)
    torch.testing.assert_close(pooled.sum(1), torch.ones(2, 16, 32))
    torch.testing.assert_close((pooled * hyp4.view(1, -1, 1, 1)).sum(1), (q * torch.arange(64.0).view(1, -1, 1, 1)).sum(1),
                               atol=1e-4, rtol=1e-5)


def test_a_teacher_the_student_cannot_use_is_a_one_line_error(tmp_path: Path) -> None:
    from stereorisk.nn.checkpoint import save_checkpoint
    from stereorisk.nn.networks import build_model
    from stereorisk.train.distill import Teacher

    cpu = torch.device("cpu")
    path = tiny_checkpoint(tmp_path / "teacher.pt")
    with pytest.raises(StereoRiskError, match="distillation trains the fast presets"):
        Teacher(path, build_model("tiny"), cpu)
    with pytest.raises(StereoRiskError, match="must match"):
        Teacher(path, _fast_student(192.0), cpu)
    fast = _fast_student()
    other = save_checkpoint(tmp_path / "fast.pt", {"model": fast.state_dict(), "config": fast.cfg.to_dict(), "step": 0,
                                                  "recipe": {"name": "test", "preset": "fast-filter"}})
    with pytest.raises(StereoRiskError, match="no coarse stage"):
        Teacher(other, fast, cpu)
    with pytest.raises(StereoRiskError):
        Teacher(tmp_path / "missing.pt", fast, cpu)
    from stereorisk.train.loop import get_recipe, train

    fast_pt = Path(__file__).resolve().parents[1] / "stereorisk" / "models" / "fast.pt"
    recipe = get_recipe("fast-distill", init=str(fast_pt), teacher=str(tmp_path / "missing.pt"), workers=0)
    with pytest.raises(StereoRiskError, match="no such file"):
        train(recipe, tmp_path / "run")
    assert not (tmp_path / "run").exists()  # the run's folder is made after everything that can fail


def test_a_run_with_a_teacher_trains_logs_its_term_and_resumes_exactly(tmp_path: Path) -> None:
    """The fast recipe with ``teacher`` (a tiny cascade, 0-64 px): the KL term is in the loss (a
    different first step than without it), logged, finite and falling to no error; a resumed
    run equals the straight one bit for bit; the teacher's file is untouched."""
    from stereorisk.nn.checkpoint import load_checkpoint
    from stereorisk.train.loop import get_recipe, train

    teacher = tiny_checkpoint(tmp_path / "teacher.pt")
    before = teacher.read_bytes()
    small = dict(crop=(64, 128), batch_size=2, workers=0, photo_share=0.0, synthetic_max_disp=32.0, val_samples=2,
                 val_every=100, ckpt_every=2, expectation_warmup=0, steps=4, log_every=1, max_disp=64.0,
                 preset="fast-filter")
    plain = load_checkpoint(train(get_recipe("fast-model", **small), tmp_path / "plain"))
    recipe = get_recipe("fast-model", **small, teacher=str(teacher), distill_weight=2.0)
    straight = load_checkpoint(train(recipe, tmp_path / "a"))
    first = train(recipe, tmp_path / "b", stop_after=2)
    resumed = load_checkpoint(train(recipe, tmp_path / "b", resume=first))
    assert straight["recipe"]["teacher"] == str(teacher) and straight["recipe"]["distill_weight"] == 2.0
    for k, v in straight["model"].items():
        assert torch.equal(v, resumed["model"][k]), k
    assert any(not torch.equal(v, plain["model"][k]) for k, v in straight["model"].items())
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(tmp_path / "a" / "tb")).Reload()
    kl = [e.value for e in events.Scalars("train/loss_distill")]
    assert len(kl) == 4 and all(np.isfinite(kl)) and all(v > 0 for v in kl)
    assert "train/loss_distill" not in EventAccumulator(str(tmp_path / "plain" / "tb")).Reload().Tags()["scalars"]
    assert teacher.read_bytes() == before
    assert straight["recipe"]["teacher_sha256"] == hashlib.sha256(before).hexdigest()
    torch.manual_seed(7)  # another teacher file at the same path: the resume is refused, nothing is written
    from stereorisk.nn.checkpoint import save_checkpoint
    from stereorisk.nn.networks import build_model

    other = build_model("tiny")
    save_checkpoint(teacher, {"model": other.state_dict(), "config": other.cfg.to_dict(), "step": 0,
                              "recipe": {"name": "test", "preset": "tiny"}})
    kept = (tmp_path / "b" / "last.pt").read_bytes()
    with pytest.raises(StereoRiskError, match="not the file this run began with"):
        train(None, tmp_path / "b", resume=first, stop_after=4)
    assert (tmp_path / "b" / "last.pt").read_bytes() == kept


def test_a_weight_of_zero_is_the_control_run_and_the_shipped_recipe_names_real_files() -> None:
    """``distill_weight`` 0 trains without the teacher (an ablation's control arm, no teacher
    forward); ``fast-distill`` starts from the shipped fast model and distils the shipped default
    model, both files of this repository."""
    from stereorisk.train.distill import teacher_for
    from stereorisk.train.recipes import get_recipe

    recipe = get_recipe("fast-distill")
    control = get_recipe("fast-distill", distill_weight=0.0)
    assert teacher_for(control, _fast_student(192.0), torch.device("cpu")) == (None, control)
    root = Path(__file__).resolve().parents[1]
    assert (root / recipe.init).is_file() and (root / recipe.teacher).is_file()
    assert recipe.preset == "fast-filter" and recipe.amp == "off" and recipe.distill_weight > 0
