"""Issue 51, point 3: which features go into the third campaign, by a rule written before measuring.

The rule (registered 2026-12-23, before any of the runs below): three equal short runs of the
``backbone-finetune`` recipe, each from the second campaign's final state
(``training/photo-finetune/last.pt``, the shipped weights), with the same steps, schedule, data and
seed, differing only in ``features``:

- ``resnet``: today's trainable features (the shipped network, trained on);
- ``lite0``: frozen EfficientNet-Lite0 stages + a fresh trainable adaptor (the ResNet dropped);
- ``lite0+resnet``: both, summed (the adaptor's outputs start at zero: step 0 is the shipped model).

Each final state is scored, eager fp32, on ``N`` held-out synthetic scenes and ``N`` photo pairs of
seed **2028** at 256x512 (never trained on; not the card's seed 2026 nor the last selection's 2027;
no real pair): the lowest mean of the two sets' EPE wins. Within 1 % of the best mean, the cheaper
network at 384x1248 wins. Usage, from the repository root, in the background::

    python training/features_ablation.py 200 30 > runs/ablation.log 2>&1

(STEPS per run, N scenes per set; runs in ``runs/ablation-<features>/``, skipped when their final
state exists and resumed from a stopped one, also from ``training/ablation/<run>.pt``, where a session
that ends mid-ablation commits each run's state.) ``THREADS`` (default 2) sets torch's threads for scoring.

``N=30 python training/features_ablation.py --score A.pt B.pt ...`` scores given states on the same
rule's sets (seed 2028, N of each kind), the follow-up comparison of training/README.md.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import torch

from stereorisk.nn.checkpoint import load_checkpoint

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from range_opening import held_out_sets
from select_checkpoint import score

VARIANTS = ("resnet", "lite0", "lite0+resnet")
ABLATION_SEED = 2028


def run(features: str, steps: int) -> Path:
    """Train one variant for ``steps`` (its OneCycle spans them); the path of its final state."""
    out = Path(f"runs/ablation-{features.replace('+', '-')}")
    last = out / "last.pt"
    committed = Path(f"training/ablation/{out.name}.pt")  # a stopped run's state, committed at a session's end
    if committed.exists() and (not last.exists() or load_checkpoint(committed)["step"] > load_checkpoint(last)["step"]):
        out.mkdir(parents=True, exist_ok=True)
        shutil.copy(committed, last)
    done = load_checkpoint(last).get("step") if last.exists() else None
    if done == steps:
        return last
    if done is not None and load_checkpoint(last)["recipe"].get("steps") == steps:  # a stopped run: continue it
        cmd = ["stereorisk", "train", "--resume", str(last)]
    else:
        cmd = ["stereorisk", "train", "--recipe", "backbone-finetune", "--out", str(out), "--force",
               "--set", f"features={features}", "--set", f"steps={steps}", "--set", f"val_every={steps}",
               "--set", f"ckpt_every={steps}", "--set", "photo_dir=runs/photos"]
    print("running:", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)
    return last


def score_states(rows: dict[str, str], n: int, key: str = "state") -> None:
    """One JSON line per ``{label: state path}``: its scores on the rule's sets (``n`` of each kind,
    seed 2028), the label under ``key``."""
    torch.set_num_threads(int(os.environ.get("THREADS", "2")))
    sets = held_out_sets(n, ABLATION_SEED)
    for label, path in rows.items():  # score()'s row carries the checkpoint's step
        print(json.dumps({key: label, **score(path, sets)}), flush=True)


def main() -> None:
    if sys.argv[1] == "--score":
        score_states({path: path for path in sys.argv[2:]}, int(os.environ.get("N", "30")))
        return
    steps, n = int(sys.argv[1]), int(sys.argv[2])
    if not Path("runs/photos").is_dir():  # the recipe's photographs, as training/run.sh installs them on a new machine
        subprocess.run(["bash", "training/install_photos.sh", "runs/photos"], check=True)
    finals = {f: run(f, steps) for f in VARIANTS}
    rows = {"shipped (step 0)": "training/photo-finetune/last.pt", **{f: str(p) for f, p in finals.items()}}
    score_states(rows, n, key="variant")


if __name__ == "__main__":
    main()
