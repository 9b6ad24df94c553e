"""The risk's window-edge term (issue 51, point 5; ``risk_edge``, docs/evaluation.md): the mean AUSE
of a model's risk map per kind of held-out scene, with the term off and at each ``D`` px, through
the network's own switch (``configure_head(risk_edge=D)``), eager fp32 at 256x512.

Usage, from the repository root (``THREADS``, default 1: one beside a training segment)::

    python training/risk_edge.py stereorisk/models/default.pt 6063 20 16
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np
import torch

from stereorisk.evaluation.confidence import sparsification
from stereorisk.nn.checkpoint import model_from_checkpoint

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from range_opening import held_out_sets  # (held-out synthetic scenes and photo pairs of a seed)


def main() -> None:
    torch.set_num_threads(int(os.environ.get("THREADS", "1")))
    path, seed, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    edges = [0.0] + [float(v) for v in sys.argv[4:]]
    model, _ = model_from_checkpoint(path)
    model.eval()
    model.return_risk = True
    for name, samples in held_out_sets(n, seed).items():
        ause: dict[float, list[float]] = {d: [] for d in edges}
        for s in samples:
            left, right = (torch.from_numpy(s[k]).permute(2, 0, 1)[None].float() for k in ("left", "right"))
            ok = (s["valid"] > 0) & np.isfinite(s["disp"]) & (s["disp"] > 0)
            for d in edges:
                model.configure_head(risk_edge=d)
                with torch.no_grad():
                    disp, risk = model(left, right)
                err = np.abs(disp[0].numpy() - s["disp"])[ok]
                ause[d].append(sparsification(err, risk[0].numpy()[ok])["ause"])
        for d, values in ause.items():
            print(json.dumps({"model": path, "seed": seed, "set": name, "scenes": n, "risk_edge": d,
                              "ause": round(float(np.mean(values)), 4)}), flush=True)


if __name__ == "__main__":
    main()
