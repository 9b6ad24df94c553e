"""What upsampling a 1/4-resolution disparity map costs when the map itself is exact (issue 56: why
the fast network upsamples convexly, docs/network.md).

The ground truth of N held-out scenes of each kind (synthetic scenes and photo pairs, seed 2026,
256x512) is taken to 1/4 resolution (a 4x4 mean, or every 4th pixel) and brought back by bilinear
or nearest-neighbour upsampling; EPE, bad-2 and bad-3 against the ground truth over its valid
pixels. Usage, from the repository root: ``python training/upsampling_floor.py 16``.
"""

from __future__ import annotations

import sys

import numpy as np
import torch
import torch.nn.functional as F

from stereorisk.data.photopairs import PhotoStereo
from stereorisk.data.synthetic import SyntheticStereo


def main(n: int) -> None:
    sets = {"synthetic": SyntheticStereo(n, seed=2026, height=256, width=512, max_disp=192),
            "photo pairs": PhotoStereo(n, seed=2026, height=256, width=512, max_disp=192, photo_dir="runs/photos")}
    for name, ds in sets.items():
        errs: dict[str, list[np.ndarray]] = {"bilinear of the 4x4 mean": [], "bilinear of every 4th": [],
                                             "nearest of every 4th": []}
        for i in range(len(ds)):
            s = ds[i]
            d = torch.as_tensor(np.asarray(s["disp"], np.float32))[None, None]
            valid = np.asarray(s["valid"]).astype(bool)
            lows = {"bilinear of the 4x4 mean": (F.avg_pool2d(d, 4), "bilinear"),
                    "bilinear of every 4th": (d[:, :, 1::4, 1::4], "bilinear"),
                    "nearest of every 4th": (d[:, :, 1::4, 1::4], "nearest")}
            for key, (low, mode) in lows.items():
                extra = {"align_corners": False} if mode == "bilinear" else {}
                up = F.interpolate(low, scale_factor=4, mode=mode, **extra)[0, 0].numpy()
                errs[key].append(np.abs(up - d[0, 0].numpy())[valid])
        for key, v in errs.items():
            e = np.concatenate(v)
            print(f"{name}, {key}: EPE {e.mean():.3f} px, bad-2 {100 * (e > 2).mean():.2f} %, bad-3 {100 * (e > 3).mean():.2f} %")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 16)
