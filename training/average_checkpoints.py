"""Average states of one training run into a weights-only checkpoint (stochastic weight averaging
over a flat stretch of the curve; ``stereorisk.nn.checkpoint.average_weights``).

Usage, from the repository root (the output must not exist)::

    python training/average_checkpoints.py runs/photo-finetune/average.pt runs/photo-finetune/ckpt_0002250.pt ...
"""

from __future__ import annotations

import sys
from pathlib import Path

from stereorisk.nn.checkpoint import CheckpointError, average_weights


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    if len(args) < 3:
        raise SystemExit("usage: python training/average_checkpoints.py OUT.pt CKPT CKPT [CKPT ...]")
    out = Path(args[0])
    if out.exists():
        raise SystemExit(f"{out} exists already; choose another name or remove it")
    try:
        average_weights(args[1:], out)
    except CheckpointError as exc:
        raise SystemExit(str(exc)) from None
    print(f"{out}: the mean of {len(args) - 1} states")


if __name__ == "__main__":
    main()
