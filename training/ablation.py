"""The paper's head ablations at a small scale on the synthetic scenes (issue 21, point 6).

Every training run is the same recipe (small preset, bf16 autocast on this CPU, the same seed, so the
same initial weights, scenes, augmentation and data order); only the head it trains through differs:
expectation (L2), L1 risk with the Laplacian kernel (ours), L1 risk with the Gaussian kernel, and the
Huber risk with beta 4. Every model is then scored on the same held-out synthetic scenes (another seed)
with several test-time heads, which gives the paper's tables:

- head ablation (Tab. "ablation"): train expectation / L1 risk x test expectation / L1 risk;
- loss ablation (Tab. "loss_ablation"): the L1-trained model tested with L2, Huber beta 10 / 4 / 1, L1
  (the paper's L2 row equals its "L1-risk trained, expectation tested" cell, so its loss ablation
  varies the test-time head of the L1-trained network), plus the Huber-trained model;
- kernel ablation: trained and tested with the Gaussian against the Laplacian kernel;
- tolerance ablation: adaptive bisection with tau 0.3 / 0.1 / 0.01 and its mean / max iterations.

The L1 / Huber test heads use the paper's Algorithm 1 (``--iters adaptive``, tau 0.1 unless varied).
Resumable: a finished training run (its ``last.pt`` at the last step) or evaluation (its JSON) is
skipped. From the repository root, on an otherwise idle machine:

    python training/ablation.py --steps 1200 --out runs/ablation

Writes one JSON per evaluation and ``results.md`` (the tables) into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

TRAIN = {  # run name -> head options it trains with
    "expectation": ["--head", "expectation"],
    "l1": ["--head", "risk"],
    "l1-gaussian": ["--head", "risk", "--set", "kernel=gaussian"],
    "huber4": ["--head", "huber", "--set", "beta=4"],
    # the 2x2 again from another seed (other initial weights, scenes and order): how much of a
    # train-time difference is the seed's
    "expectation-seed1": ["--head", "expectation", "--seed", "1"],
    "l1-seed1": ["--head", "risk", "--seed", "1"],
}
ADAPTIVE = ["--iters", "adaptive"]
TESTS = {  # evaluation name -> (trained run, test-time head options)
    "exp/exp": ("expectation", ["--head", "expectation"]),
    "exp/l1": ("expectation", ["--head", "risk", "--kernel", "laplacian", *ADAPTIVE, "--tol", "0.1"]),
    "l1/exp": ("l1", ["--head", "expectation"]),
    "l1/l1": ("l1", ["--head", "risk", "--kernel", "laplacian", *ADAPTIVE, "--tol", "0.1"]),
    "l1/huber10": ("l1", ["--head", "huber", "--beta", "10", *ADAPTIVE, "--tol", "0.1"]),
    "l1/huber4": ("l1", ["--head", "huber", "--beta", "4", *ADAPTIVE, "--tol", "0.1"]),
    "l1/huber1": ("l1", ["--head", "huber", "--beta", "1", *ADAPTIVE, "--tol", "0.1"]),
    "l1/tol0.3": ("l1", ["--head", "risk", "--kernel", "laplacian", *ADAPTIVE, "--tol", "0.3"]),
    "l1/tol0.01": ("l1", ["--head", "risk", "--kernel", "laplacian", *ADAPTIVE, "--tol", "0.01"]),
    "l1/fixed11": ("l1", ["--head", "risk", "--kernel", "laplacian", "--iters", "11"]),
    "gauss/gauss": ("l1-gaussian", ["--head", "risk", "--kernel", "gaussian", *ADAPTIVE, "--tol", "0.1"]),
    "gauss/lap": ("l1-gaussian", ["--head", "risk", "--kernel", "laplacian", *ADAPTIVE, "--tol", "0.1"]),
    "huber4/huber4": ("huber4", ["--head", "huber", "--beta", "4", *ADAPTIVE, "--tol", "0.1"]),
    "huber4/l1": ("huber4", ["--head", "risk", "--kernel", "laplacian", *ADAPTIVE, "--tol", "0.1"]),
    "seed1 exp/exp": ("expectation-seed1", ["--head", "expectation"]),
    "seed1 exp/l1": ("expectation-seed1", ["--head", "risk", "--kernel", "laplacian", *ADAPTIVE, "--tol", "0.1"]),
    "seed1 l1/exp": ("l1-seed1", ["--head", "expectation"]),
    "seed1 l1/l1": ("l1-seed1", ["--head", "risk", "--kernel", "laplacian", *ADAPTIVE, "--tol", "0.1"]),
}


def json_path(out: Path, test: str) -> Path:
    return out / f"{test.replace('/', '__').replace(' ', '_')}.json"


def run(cmd: list[str]) -> None:
    print("$", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, env={**os.environ, "COLUMNS": "160"})


def step_of(path: Path) -> int:
    if not path.is_file():
        return -1
    from stereorisk.nn.checkpoint import load_checkpoint

    return int(load_checkpoint(path)["step"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1200)
    ap.add_argument("--crop", default="128x256")
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--max-disp", type=float, default=64.0, help="synthetic disparity range, px")
    ap.add_argument("--scenes", type=int, default=50, help="held-out test scenes")
    ap.add_argument("--out", type=Path, default=Path("runs/ablation"))
    ap.add_argument("--only", default="", help="comma-separated training runs to do (default: all)")
    args = ap.parse_args()
    exe = [sys.executable, "-m", "stereorisk.cli.app"]
    only = [r for r in args.only.split(",") if r] or list(TRAIN)
    for name in only:
        out = args.out / name
        if step_of(out / "last.pt") >= args.steps:
            continue
        common = ["--recipe", "synthetic", "--preset", "small", "--steps", str(args.steps), "--crop", args.crop,
                  "--batch-size", str(args.batch_size), "--workers", "1", "--set", "amp=bf16",
                  "--set", f"synthetic_max_disp={args.max_disp:g}", "--set", "val_samples=0",
                  "--set", "ckpt_every=400", "--set", "log_every=100"]
        if (out / "last.pt").is_file():
            run([*exe, "train", "--resume", str(out / "last.pt")])
        else:
            run([*exe, "train", *common, *TRAIN[name], "--out", str(out)])
    h, w = (int(v) for v in args.crop.split("x"))
    for test, (trained, opts) in TESTS.items():
        ckpt, js = args.out / trained / "last.pt", json_path(args.out, test)
        if js.is_file() or step_of(ckpt) < args.steps:
            continue
        run([*exe, "eval", "synthetic", "--model", str(ckpt), "--limit", str(args.scenes), "--size", f"{h}x{w}",
             "--gt-max", f"{args.max_disp:g}", "--seed", "2026", *opts, "--json", str(js)])
    write_tables(args.out)


def write_tables(out: Path) -> None:
    """``results.md``: one row per evaluation that exists (EPE, bad-1, bad-2 Noc / All; iterations)."""
    rows = ["| train / test | EPE Noc | EPE All | >1px Noc | >1px All | >2px Noc | >2px All | iterations mean / max |",
            "|---|---|---|---|---|---|---|---|"]
    for test in TESTS:
        js = json_path(out, test)
        if not js.is_file():
            continue
        r = json.loads(js.read_text())
        m = r["metrics"]
        it = r.get("iterations")
        rows.append(f"| {test} | {m['noc']['EPE']:.3f} | {m['all']['EPE']:.3f} | {m['noc']['bad-1']:.2f} | "
                    f"{m['all']['bad-1']:.2f} | {m['noc']['bad-2']:.2f} | {m['all']['bad-2']:.2f} | "
                    + (f"{it['mean']:.2f} / {it['max']}" if it else "") + " |")
    (out / "results.md").write_text("\n".join(rows) + "\n")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
