"""Choose the fair SGBM baseline's mode and block size on held-out generated scenes (issue 34).

Every combination of OpenCV's MODE_SGBM / MODE_HH / MODE_SGBM_3WAY and block sizes 3, 5, 7, each
with the range fitted to the pair (stereorisk.runtime.sgbm.fitted_range) and with the fixed 192 px range of
the earlier baseline, on held-out synthetic scenes and photo pairs (seeds never trained on: the
training runs use seeds 2024 and 3034 and their validation +1,000,003). Scored as eval scores
SGBM: dense after hole filling, every valid pixel (All). Real pairs are never used here.

    python training/sgbm_sweep.py --scenes 24 --out docs/sgbm_sweep.json

prints a markdown table (EPE, bad-1/2/3 per scene kind and pooled, seconds per pair).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from stereorisk.data import SyntheticStereo
from stereorisk.data.photopairs import PhotoStereo
from stereorisk.runtime.sgbm import MODES, SGBM

SEED = 777


def scenes(n: int, height: int, width: int) -> dict[str, list[dict]]:
    """``n`` held-out scenes of each kind (0-192 px)."""
    opts = dict(seed=SEED, height=height, width=width, max_disp=192.0)
    return {"synthetic": list(SyntheticStereo(n, **opts)), "photo": list(PhotoStereo(n, **opts))}


def score(method: SGBM, samples: list[dict]) -> dict[str, float]:
    """Pooled EPE (px) and bad-1/2/3 (%) over valid pixels, and seconds per pair."""
    errs, t = [], 0.0
    for s in samples:
        t0 = time.perf_counter()
        pred = method(s["left"], s["right"])
        t += time.perf_counter() - t0
        errs.append(np.abs(pred - s["disp"])[s["valid"]])
    e = np.concatenate(errs)
    return {"epe": float(e.mean()), **{f"bad{k}": 100.0 * float((e > k).mean()) for k in (1, 2, 3)},
            "s_per_pair": t / len(samples)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=24, help="held-out scenes of each kind")
    ap.add_argument("--size", default="256x512", help="HxW of the scenes")
    ap.add_argument("--out", type=Path, help="write the rows as JSON")
    args = ap.parse_args()
    h, w = (int(v) for v in args.size.split("x"))
    data = scenes(args.scenes, h, w)
    rows = []
    for mode in MODES:
        for block in (3, 5, 7):
            for fixed in (None, 192.0):
                row = {"mode": mode, "block": block, "range": "fixed 192" if fixed else "fitted"}
                for kind, samples in data.items():
                    row[kind] = score(SGBM(mode=mode, block=block, max_disp=fixed), samples)
                row["pooled_bad2"] = float(np.mean([row[k]["bad2"] for k in data]))
                rows.append(row)
                print(json.dumps(row), flush=True)
    print("\n| mode | block | range | synthetic EPE | synthetic bad-2 % | photo EPE | photo bad-2 % | mean bad-2 % | s/pair |")
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|")
    for r in sorted(rows, key=lambda r: r["pooled_bad2"]):
        print(f"| {r['mode']} | {r['block']} | {r['range']} | {r['synthetic']['epe']:.2f} | {r['synthetic']['bad2']:.1f} | "
              f"{r['photo']['epe']:.2f} | {r['photo']['bad2']:.1f} | {r['pooled_bad2']:.1f} | "
              f"{(r['synthetic']['s_per_pair'] + r['photo']['s_per_pair']) / 2:.2f} |")
    if args.out:
        args.out.write_text(json.dumps({"scenes": args.scenes, "size": args.size, "seed": SEED, "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
