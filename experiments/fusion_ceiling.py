"""How much of MAIN's possible gain the environment's fusion reaches: on the degraded drone
of each step of the demo preset's test episodes, fuse the oracle's peer (the one covering
most degraded cells) with MAIN's own correspondences and with the ground-truth ones forced
in, and score both against the drone's local-only output in its degraded rectangle.

Usage: python experiments/fusion_ceiling.py [--model CKPT] [--seeds 3] [--episodes 2]
       [--max-cycles 32] [--data DATA]

Prints one JSON line: mean oracle-peer coverage of the degraded cells, region mIoU
(fraction) of the local output, of the fusion with its own matches and with the true
ones, their gains' standard errors over the degraded steps, the share of degraded cells
with a true match matched within one cell, and the share of degraded cells fed from the
peer. Episodes are drawn by ``reset(seed=100 * s + e)``, not those of ``policy eval``.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from main_env import metrics, swarm_perception_v0
from main_env.data.correspond import cell_correspondence, episode_motion, pixel_correspondence


def _region_miou(logits: torch.Tensor, labels: np.ndarray, region: np.ndarray) -> float:
    pred = logits.argmax(1).numpy().astype(np.uint8)
    conf = metrics.batch_confusion(pred, labels[None], region[None])
    return float(np.nan_to_num(metrics.mean_iou(conf))[0])


def _chw(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(img).permute(2, 0, 1)[None]


def probe(model: str | None, data: str | None, seeds: int, episodes: int,
          max_cycles: int) -> dict:
    env = swarm_perception_v0.parallel_env(model=model, data=data, split="test",
                                           max_cycles=max_cycles)
    net, w = env.model, env.world
    stride = env.h // net.grid[0]
    ws = net.grid[1]
    rows = []
    torch.set_grad_enabled(False)
    for s in range(seeds):
        for e in range(episodes):
            env.reset(seed=100 * s + e)
            done = False
            while not done:
                t = w.t
                for a in sorted(w.degraded):
                    cov = w.coverage(t, t)[a]
                    if cov.max() <= 0:
                        continue
                    b = [j for j in range(w.n) if j != a][int(cov.argmax())]
                    ia, ib = _chw(w.image(w.frame_key(a, t))), _chw(w.image(w.frame_key(b, t)))
                    fa, fb = w.gt_frame(t, a), w.gt_frame(t, b)
                    pix = pixel_correspondence(fa, fb, episode_motion(w.episode, t, t))
                    truth = cell_correspondence(pix, fb.depth.shape, stride).astype(np.int64)
                    labels, region = w.labels(t)[a], w.mask(a, t)
                    own = net(ia, ib)
                    forced = net(ia, ib, forced_corr=torch.from_numpy(truth)[None, None])
                    local = _region_miou(net(ia)["logits"], labels, region)
                    cells = region[stride // 2::stride, stride // 2::stride]
                    has = (truth != net.no_match) & cells
                    idx = net.match(net.encode(ia)[0], net.encode(ib)[0],
                                    with_logits=False)[0][0].numpy()
                    off = np.maximum(np.abs(idx // ws - truth // ws), np.abs(idx % ws - truth % ws))
                    fed = own["source"][0].numpy() > 0
                    rows.append({"coverage": float(cov.max()), "local": local,
                                 "fused": _region_miou(own["logits"], labels, region),
                                 "fused_true_matches": _region_miou(forced["logits"], labels,
                                                                    region),
                                 "within_one_cell": float(((off <= 1) & has).sum()
                                                          / max(1, has.sum())),
                                 "degraded_cells_fed": float(fed[cells].mean())})
                done = w.advance()
    if not rows:
        raise SystemExit("no degraded step had a covering peer; evaluate more steps")
    out = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    for k in ("fused", "fused_true_matches"):
        gains = [r[k] - r["local"] for r in rows]
        out[f"gain_{k}"] = float(np.mean(gains))
        out[f"gain_{k}_se"] = float(np.std(gains, ddof=1) / np.sqrt(len(gains)))
    out["degraded_steps"] = len(rows)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="MAIN checkpoint (default: the shipped one)")
    ap.add_argument("--data", default=None, help="dataset (default: the demo preset)")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--max-cycles", type=int, default=32)
    args = ap.parse_args()
    res = probe(args.model, args.data, args.seeds, args.episodes, args.max_cycles)
    print(json.dumps({k: round(v, 4) for k, v in res.items()}))


if __name__ == "__main__":
    main()
