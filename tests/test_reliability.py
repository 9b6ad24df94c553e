"""Interrupted and long work, untrusted files: SIGKILL + --resume gives the uninterrupted run's
weights; a crafted pickle is refused without running; memory stays flat over 500 pairs."""

from __future__ import annotations

import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from stereorisk.nn.checkpoint import CheckpointError, load_checkpoint

from . import fixtures

EXE = Path(sys.executable).with_name("stereorisk")
TRAIN = ["train", "--recipe", "synthetic", "--preset", "tiny", "--steps", "16", "--crop", "64x128", "--batch-size", "2",
         "--workers", "0", "--set", "ckpt_every=2", "--set", "val_every=1000", "--set", "log_every=1"]


def test_sigkill_then_resume_ends_with_the_uninterrupted_weights(tmp_path: Path) -> None:
    ref, run = tmp_path / "ref", tmp_path / "run"
    assert subprocess.run([str(EXE), *TRAIN, "--out", str(ref)], capture_output=True).returncode == 0
    p = subprocess.Popen([str(EXE), *TRAIN, "--out", str(run)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rng = np.random.default_rng()
    target = run / f"ckpt_{2 * int(rng.integers(2, 6)):07d}.pt"  # a random checkpointed step, 4..10
    t0 = time.time()
    while not target.exists() and p.poll() is None and time.time() - t0 < 300:
        time.sleep(0.02)
    time.sleep(float(rng.uniform(0, 0.3)))  # somewhere inside the next steps
    p.send_signal(signal.SIGKILL)
    p.wait()
    step = torch.load(run / "last.pt", weights_only=True)["step"]
    assert step < 16, "the run finished before it was killed"
    r = subprocess.run([str(EXE), "train", "--resume", str(run / "last.pt")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    a = torch.load(ref / "last.pt", weights_only=True)["model"]
    b = torch.load(run / "last.pt", weights_only=True)["model"]
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


class _Payload:
    """Unpickling this runs ``open(marker, 'w')``: what a malicious model file would do."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_crafted_pickle_is_refused_without_running(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    torch.save({"format": "stereorisk-checkpoint", "model": _Payload(str(marker))}, evil)
    with pytest.raises(CheckpointError):
        load_checkpoint(evil)
    assert not marker.exists()
    (tmp_path / "raw.pt").write_bytes(pickle.dumps(_Payload(str(marker))))
    left = tmp_path / "l.png"
    fixtures.write_rgb(left, fixtures.rgb(np.random.default_rng(0), 40, 70))
    for model in (evil, tmp_path / "raw.pt"):
        r = subprocess.run([str(EXE), "infer", str(left), str(left), "--model", str(model), "--out", str(tmp_path / "o")],
                           capture_output=True, text=True)
        assert r.returncode == 1 and "Traceback" not in r.stderr and "checkpoint" in r.stderr
    assert not marker.exists()
    assert torch.__version__ >= "2.6"  # weights_only=True is safe from 2.6 on (CVE-2025-32434)


def _rss_kb() -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))


def test_memory_is_flat_over_500_pairs(tmp_path: Path) -> None:
    from stereorisk import build_model
    from stereorisk.infer.loop import run_pairs
    from stereorisk.infer.outputs import output_paths, write_outputs
    from stereorisk.pairs import find_pairs
    from stereorisk.runtime.predict import Predictor

    rng = np.random.default_rng(0)
    for i in range(500):
        fixtures.shifted_pair(tmp_path / "L" / f"{i:04d}.png", tmp_path / "R" / f"{i:04d}.png", rng, 32, 48, 2)
    torch.manual_seed(0)
    predictor = Predictor(build_model("tiny").eval())
    pairs = find_pairs(str(tmp_path / "L"), str(tmp_path / "R"))
    out = tmp_path / "out"
    out.mkdir()
    rss = {}

    def progress(n: int) -> None:
        if n in (50, 500):
            rss[n] = _rss_kb()

    stats = run_pairs(predictor, pairs, lambda p, d: write_outputs(d, output_paths(p, out, ["png16", "color"])),
                      progress=progress)
    assert stats.frames == 500 and len(list(out.iterdir())) == 1000
    assert rss[500] <= 1.05 * rss[50], rss
    print(f"RSS after 50 frames {rss[50] / 1024:.1f} MB, after 500 {rss[500] / 1024:.1f} MB")
