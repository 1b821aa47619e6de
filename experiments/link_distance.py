"""The distance-dependent link over a preset's recorded distances: how far apart two drones
fly, and what ``DistanceLoss`` (env/linkmodel.py) loses at those distances.

Usage: python experiments/link_distance.py [--preset swarm-city-v1] [--seed 0]
                                          [--out experiments/results/link-distance]

The distances are the cameras' exact positions of every episode the preset records with
``--seed`` (``data.generate.flight_plan``: the poses a recording holds, without rendering
it), every step and every pair of drones. Writes OUT.json and OUT.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from main_env.data.generate import flight_plan, preset_config
from main_env.env.linkmodel import DistanceLoss
from main_env.files import atomic_write_bytes, atomic_write_json

PERCENTILES = (5, 25, 50, 75, 95, 99, 100)


def distances(preset: str, seed: int) -> np.ndarray:
    """float64 (M,): every pair's distance in metres, at every step of every episode."""
    cfg = preset_config(preset)
    out = []
    for plan in cfg.plan():
        _, poses = flight_plan(cfg, seed, plan)
        p = poses[:, :, :3, 3]
        d = np.linalg.norm(p[:, :, None] - p[:, None, :], axis=-1)
        i, j = np.triu_indices(p.shape[1], 1)
        out.append(d[:, i, j].ravel())
    return np.concatenate(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="swarm-city-v1")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="experiments/results/link-distance")
    args = ap.parse_args()
    d = distances(args.preset, args.seed)
    model = DistanceLoss()
    q = np.percentile(d, PERCENTILES)
    doc = {"what": f"pair distances of {args.preset} (seed {args.seed}) and the loss of "
                   f"DistanceLoss's defaults at them",
           "command": f"python experiments/link_distance.py --preset {args.preset} "
                      f"--seed {args.seed} --out {args.out}",
           "model": model.describe(), "pairs": int(len(d)),
           "percentiles": {str(p): {"distance_m": round(float(v), 2),
                                    "loss": float(model.loss(v))}
                           for p, v in zip(PERCENTILES, q, strict=True)},
           "mean_loss": float(model.loss(d).mean()),
           "range_m": {str(p): round(model.range_m(p), 1) for p in (0.01, 0.1, 0.5)}}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out.with_suffix(".json"), doc)
    rows = "\n".join(f"| {p} | {v['distance_m']:.1f} | {v['loss']:.2e} |"
                     for p, v in doc["percentiles"].items())
    r = doc["range_m"]
    text = (f"# The distance-dependent link over {args.preset}'s distances\n\n"
            f"`{doc['command']}`\n\n"
            f"| percentile of {doc['pairs']:,} pair-steps | distance (m) | p(loss) |\n"
            f"|---|---|---|\n{rows}\n\n"
            f"`DistanceLoss()` (an 802.11g radio at 2.4 GHz, 6 Mb/s: 20 dBm, -82 dBm "
            f"sensitivity, free-space loss with exponent 2, 4 dB of shadowing) loses "
            f"{doc['mean_loss']:.1e} of the messages on average at these distances. It "
            f"loses 1 % at {r['0.01']:,} m, 10 % at {r['0.1']:,} m and half at "
            f"{r['0.5']:,} m, far beyond the formation's widest pair: in this tight "
            f"formation the radio's range is no mechanism, and a distance-dependent loss "
            f"needs either a weaker link (its parameters) or a swarm that spreads out.\n")
    atomic_write_bytes(out.with_suffix(".md"), text.encode())
    print(text)


if __name__ == "__main__":
    main()
