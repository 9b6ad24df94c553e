"""fp32 vs bf16 autocast on this CPU, one run each in the same process: it/s and the loss curves.

Both runs are the shipped model's recipe (``default-model``) from the same seed, data order and
initialisation, for the first ``--steps`` steps, at a smaller crop so the fp32 run stays short.
Run it on an otherwise idle machine, from the repository root:

    python training/compare_amp.py --steps 300 --out runs/amp_compare

Writes ``curves.csv`` (step, loss and EPE of both runs) and ``summary.md`` (it/s of both, their
ratio, and the loss averaged over windows of 50 steps) into ``--out``.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np


def scalars(tb_dir: Path, tag: str) -> dict[int, float]:
    """``{step: value}`` of one TensorBoard scalar tag (the last value wins for repeated steps)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tb_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {e.step: e.value for e in acc.Scalars(tag)} if tag in acc.Tags()["scalars"] else {}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--crop", default="128x256")
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("runs/amp_compare"))
    args = ap.parse_args()

    import torch
    from rich.console import Console

    from stereorisk.train.loop import get_recipe, train

    h, w = (int(v) for v in args.crop.split("x"))
    console = Console(quiet=True)
    seconds = {}
    for amp in ("off", "bf16"):
        recipe = get_recipe("default-model", amp=amp, crop=(h, w), batch_size=args.batch_size, log_every=1,
                            val_every=10**9, ckpt_every=10**9, val_samples=1)
        out = args.out / amp
        if out.exists():
            raise SystemExit(f"{out} exists; choose another --out")
        torch.manual_seed(recipe.seed)
        t = time.perf_counter()
        train(recipe, out, stop_after=args.steps, console=console)
        seconds[amp] = time.perf_counter() - t

    loss = {amp: scalars(args.out / amp / "tb", "train/loss") for amp in seconds}
    epe = {amp: scalars(args.out / amp / "tb", "train/epe") for amp in seconds}
    sps = {amp: scalars(args.out / amp / "tb", "train/samples_per_s") for amp in seconds}
    steps = sorted(set(loss["off"]) & set(loss["bf16"]))
    with open(args.out / "curves.csv", "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["step", "loss_fp32", "loss_bf16", "epe_fp32", "epe_bf16"])
        for s in steps:
            wr.writerow([s, loss["off"][s], loss["bf16"][s], epe["off"].get(s), epe["bf16"].get(s)])
    # it/s from the logged per-step rates (median: robust to the first steps' warm-up and to noise).
    ips = {amp: float(np.median(list(sps[amp].values()))) / args.batch_size for amp in seconds}
    lines = [f"# fp32 vs bf16 autocast, recipe default-model, batch {args.batch_size} of {h}x{w}, {args.steps} steps",
             "", "| | fp32 | bf16 | ratio |", "|---|---:|---:|---:|",
             f"| it/s (median of logged steps) | {ips['off']:.3f} | {ips['bf16']:.3f} | {ips['bf16'] / ips['off']:.2f}x |",
             f"| wall s (incl. data and startup) | {seconds['off']:.0f} | {seconds['bf16']:.0f} | "
             f"{seconds['off'] / seconds['bf16']:.2f}x |", "",
             "| steps | mean loss fp32 | mean loss bf16 | mean train EPE fp32 | mean train EPE bf16 |",
             "|---|---:|---:|---:|---:|"]
    for lo in range(0, len(steps), 50):
        win = steps[lo : lo + 50]
        m = lambda d: float(np.mean([d[s] for s in win]))  # noqa: E731
        lines.append(f"| {win[0]}-{win[-1]} | {m(loss['off']):.3f} | {m(loss['bf16']):.3f} | "
                     f"{m(epe['off']):.3f} | {m(epe['bf16']):.3f} |")
    (args.out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
