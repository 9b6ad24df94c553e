"""Compare checkpoints on the held-out selection sets (issue 34, point 6: selection on synthetic scenes
and photo pairs only, never on a real pair).

For each checkpoint, its eager fp32 forward (the ``range_opening`` it was trained with) on ``N``
held-out synthetic scenes and ``N`` photo pairs (seed 2027 at 256x512, never trained on, and not the
model card's seed 2026, so that the card's scenes stay out of the choice): EPE and bad-3 over every pixel with ground truth and the phantom share, as
``training/range_opening.py`` measures them, plus the two sets' mean EPE (each set weighs half).
Usage, from the repository root::

    python training/select_checkpoint.py 50 stereorisk/models/default.pt runs/photo-finetune/ckpt_*.pt

``THREADS`` (environment, default 1) sets torch's threads: one beside a training segment.
"""

from __future__ import annotations

import json
import os
import sys

import torch

from stereorisk.nn.checkpoint import model_from_checkpoint

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from range_opening import held_out_sets, measure  # (the same sets and scoring as the range_opening choice)

SELECT_SEED = 2027


def score(path: str, sets: dict[str, list[dict]]) -> dict:
    """One checkpoint on :func:`held_out_sets`: each set's EPE, bad-3 and phantoms, the step, and the
    two sets' mean EPE (each set weighs half)."""
    model, ckpt = model_from_checkpoint(path)
    model.eval()
    row = {"checkpoint": path, "step": ckpt.get("step")}
    for name, samples in sets.items():
        row[name] = {m: round(v, 4) for m, v in measure(model, samples).items()}
    row["mean_EPE"] = round((row["synthetic"]["EPE"] + row["photopairs"]["EPE"]) / 2, 4)
    return row


def main() -> None:
    torch.set_num_threads(int(os.environ.get("THREADS", "1")))
    n, paths = int(sys.argv[1]), sys.argv[2:]
    sets = held_out_sets(n, SELECT_SEED)
    for path in paths:
        print(json.dumps(score(path, sets)), flush=True)


if __name__ == "__main__":
    main()
