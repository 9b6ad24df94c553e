"""The shipped model's learning curves from its TensorBoard logs: a table, a CSV and a picture.

A resumed run appends a new event file per segment, and a segment that was stopped mid-way is
repeated from its last checkpoint, so the same step can appear in several files: the file written
last wins (it is the one the run continued from). Per validation step it reports validation EPE and
bad-3 (the run's 32 held-out scenes) and the training EPE and learning rate averaged over the
logged steps since the previous validation, and the wall-clock hours spent training.

    python training/curves.py training/default-model/tb --csv docs/default_model_curve.csv --png docs/default_model_curve.png
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

TAGS = ("val/epe", "val/bad3", "train/epe", "train/lr")


MAX_GAP_S = 600.0  # s between two logged steps; a longer gap is a stop (between segments or sessions)


def read_scalars(events: dict[str, dict[int, tuple[float, float]]]) -> dict[str, dict[int, float]]:
    """``{tag: {step: value}}`` of ``events`` (from :func:`read_events`), the event times dropped."""
    return {tag: {s: v for s, (_, v) in ev.items()} for tag, ev in events.items()}


def training_hours(events: dict[str, dict[int, tuple[float, float]]], tag: str = "train/lr") -> float:
    """Wall-clock hours the run spent training, from the event times of ``tag`` in ``events`` (from
    :func:`read_events`; logged every few steps): the sum of the intervals between consecutive logged
    steps, leaving out gaps longer than ``MAX_GAP_S`` (the run was stopped there; a segment's start-up
    before its first log is not counted)."""
    times = [t for _, (t, _) in sorted(events[tag].items())]
    return sum(b - a for a, b in zip(times, times[1:]) if 0 < b - a <= MAX_GAP_S) / 3600.0


def read_events(logdir: Path) -> dict[str, dict[int, tuple[float, float]]]:
    """``{tag: {step: (wall time s, value)}}`` over every event file in ``logdir``, later files
    overriding earlier ones."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    # events.out.tfevents.<unix seconds>.<host>.<pid>.<n>: the name's time, not the file's (a copy resets mtime)
    files = sorted(logdir.glob("events.out.tfevents.*"), key=lambda p: (int(p.name.split(".")[3]), p.name))
    if not files:
        raise SystemExit(f"{logdir}: no TensorBoard event files")
    out: dict[str, dict[int, tuple[float, float]]] = {t: {} for t in TAGS}
    for f in files:
        ea = EventAccumulator(str(f), size_guidance={"scalars": 0})
        ea.Reload()
        for tag in set(TAGS) & set(ea.Tags()["scalars"]):
            out[tag].update({e.step: (float(e.wall_time), float(e.value)) for e in ea.Scalars(tag)})
    return out


def curve(scalars: dict[str, dict[int, float]]) -> list[dict[str, float]]:
    """One row per validation step: ``step``, ``val_epe``, ``val_bad3``, ``train_epe``, ``lr`` (the
    training means over the logged steps after the previous validation, up to this one)."""
    rows, prev = [], -1
    for step in sorted(scalars["val/epe"]):
        window = [s for s in scalars["train/epe"] if prev < s <= step]
        lr = [scalars["train/lr"][s] for s in window if s in scalars["train/lr"]]
        rows.append({"step": step, "val_epe": scalars["val/epe"][step], "val_bad3": scalars["val/bad3"].get(step, float("nan")),
                     "train_epe": sum(scalars["train/epe"][s] for s in window) / len(window) if window else float("nan"),
                     "lr": sum(lr) / len(lr) if lr else float("nan")})
        prev = step
    return rows


def plot(rows: list[dict[str, float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, ax = plt.subplots(figsize=(7, 3.5))
    steps = [r["step"] for r in rows]
    ax.plot(steps, [r["train_epe"] for r in rows], label="train EPE (mean since previous validation)")
    ax.plot(steps, [r["val_epe"] for r in rows], marker="o", label="validation EPE (32 held-out scenes)")
    ax.set_xlabel("step")
    ax.set_ylabel("EPE, px")
    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())  # 5, 10, 20 px rather than 10^1
    ax.yaxis.set_minor_formatter(matplotlib.ticker.ScalarFormatter())
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logdir", type=Path)
    ap.add_argument("--csv", type=Path)
    ap.add_argument("--png", type=Path)
    ap.add_argument("--cores", type=int, default=2, help="CPU cores the run used (core-hours = wall hours x cores)")
    a = ap.parse_args(argv)
    events = read_events(a.logdir)  # read once: the curves and the hours come from the same files
    rows = curve(read_scalars(events))
    print("| step | val EPE px | val bad-3 % | train EPE px | lr |\n|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['step']} | {r['val_epe']:.2f} | {r['val_bad3']:.2f} | {r['train_epe']:.2f} | {r['lr']:.2e} |")
    hours = training_hours(events)
    # Wall time x cores is an upper bound on the CPU time: other work shared the cores at times.
    print(f"\ntraining wall time {hours:.2f} h (at most {hours * a.cores:.1f} core-hours on {a.cores} cores; stops longer "
          f"than {MAX_GAP_S / 60:.0f} min between logged steps left out)")
    if a.csv:
        with a.csv.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["step"])
            w.writeheader()
            w.writerows(rows)
    if a.png:
        plot(rows, a.png)


if __name__ == "__main__":
    main()
