"""Where phantom near points come from (issue 34, point 4).

On held-out synthetic scenes and photo pairs (seed 2026 at 256x512: `stereorisk eval`'s defaults,
never trained on), a checkpoint's eager fp32 forward is run stage by stage, and every phantom pixel
(refined prediction above 1.25 x the scene's nearest ground truth + 5 px, `metrics.phantoms`) is
asked: was the coarse stage already a phantom there, is the pixel occluded in the right view, is it
textureless (9x9 gray std < 3), and what risk does it carry. Usage, from the repository root:

    python training/phantoms.py stereorisk/models/default.pt 20
"""
import sys, numpy as np, torch, torch.nn.functional as F, cv2
from stereorisk.nn.checkpoint import model_from_checkpoint
from stereorisk.evaluation.evaluate import open_dataset
from stereorisk.nn.risk import risk_value
from stereorisk.nn.model import _upsample
from stereorisk.nn.volume import concat_volume
torch.set_num_threads(1)
model, ck = model_from_checkpoint(sys.argv[1]); model.eval()
scale = float(ck.get("risk_scale", 1.0))
n = int(sys.argv[2]) if len(sys.argv) > 2 else 20
rows = []
for name in ("synthetic", "photopairs"):
    data = open_dataset(name, None, limit=n, seed=2026, size=(256, 512))
    tot = dict(px=0, ph=0, coarse_ph=0, occ=0, flat=0, occ_all=0, flat_all=0, risk_ph=[], risk_all=[], far_scene_ph=0, coarse_top=0)
    for i in range(n):
        s = data[i]
        L = torch.from_numpy(s["left"]).permute(2, 0, 1)[None].float(); R = torch.from_numpy(s["right"]).permute(2, 0, 1)[None].float()
        with torch.no_grad():
            m = model; b = 1
            x = (torch.cat([L, R]) - m.mean) / m.std
            f4, f2 = m.features(x)
            hyp4 = m.coarse_hypotheses()
            cost4 = m.coarse(concat_volume(f4[:1], f4[1:], hyp4.view(1, -1, 1, 1) / 4.0))
            coarse = m.head(F.softmax(cost4.float(), 1), hyp4)
            ch = F.interpolate(coarse.unsqueeze(1), scale_factor=2.0, mode="bilinear", align_corners=False)[:, 0]
            hyp2 = m.refined_hypotheses(ch)
            prob2 = F.softmax(m.fine(concat_volume(f2[:1], f2[1:], hyp2 / 2.0)).float(), 1)
            rh = m.head(prob2, hyp2)
            refined = _upsample(rh, 2)[0].numpy(); coarse_full = _upsample(coarse, 4)[0].numpy()
            risk = _upsample(risk_value(rh, prob2, hyp2, sigma=m.cfg.sigma, kernel=m.cfg.kernel), 2)[0].numpy() * scale
        gt = s["disp"]; valid = np.isfinite(gt) & (gt > 0)
        limit = 1.25 * gt[valid].max() + 5
        ph = valid & (refined > limit)
        gray = cv2.cvtColor(s["left"], cv2.COLOR_RGB2GRAY).astype(np.float32)
        std = np.sqrt(np.maximum(cv2.blur(gray ** 2, (9, 9)) - cv2.blur(gray, (9, 9)) ** 2, 0))
        flat = std < 3.0
        noc = s.get("noc", np.ones_like(valid))
        tot["px"] += valid.sum(); tot["ph"] += ph.sum(); tot["coarse_ph"] += (ph & (coarse_full > limit)).sum()
        tot["occ"] += (ph & ~noc).sum(); tot["flat"] += (ph & flat).sum()
        tot["occ_all"] += (valid & ~noc).sum(); tot["flat_all"] += (valid & flat).sum()
        tot["coarse_top"] += (ph & (coarse_full > 0.9 * m.cfg.max_disp)).sum()
        if ph.any(): tot["far_scene_ph"] += ph.sum() * (gt[valid].max() < 96)
        tot["risk_ph"] += list(risk[ph]); tot["risk_all"] += list(risk[valid][::50])
        print(name, i, f"gt_max {gt[valid].max():.0f} phantoms {ph.sum()} (coarse already {(ph & (coarse_full > limit)).sum()})", flush=True)
    P = max(tot["ph"], 1)
    print(f"== {name}: phantom share {100 * tot['ph'] / tot['px']:.3f} % ({tot['ph']} px); of them: coarse already phantom {100 * tot['coarse_ph'] / P:.0f} %, "
          f"coarse > 0.9 max_disp {100 * tot['coarse_top'] / P:.0f} %, occluded {100 * tot['occ'] / P:.0f} % (all pixels {100 * tot['occ_all'] / tot['px']:.0f} %), "
          f"textureless {100 * tot['flat'] / P:.0f} % (all {100 * tot['flat_all'] / tot['px']:.0f} %), in scenes nearer than 96 px max {100 * tot['far_scene_ph'] / P:.0f} %; "
          f"risk at phantoms median {np.median(tot['risk_ph']) if tot['risk_ph'] else float('nan'):.1f} px (all pixels {np.median(tot['risk_all']):.1f}), "
          f"phantoms with risk > 3 px {100 * np.mean(np.array(tot['risk_ph']) > 3) if tot['risk_ph'] else float('nan'):.0f} % (all {100 * np.mean(np.array(tot['risk_all']) > 3):.0f} %)", flush=True)
