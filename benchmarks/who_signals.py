"""How much of Oracle's gain can a who-to-ask rule get, from which signal?

On the evaluation's own episodes (``policy eval``'s seeds: the test split, 3 seeds x 2
episodes, 32 steps), for every degraded agent-step, the degraded-region mIoU gain of
*every* subset of peers is decoded (``env.subset_rewards``, bandwidth price 0). Rules
that pick a subset from some signal are then scored on those same steps:

- hindsight bounds: the best subset, the best single peer, the mean subset of each size
  (RandomK's expectation), every peer (AllComm);
- privileged geometry: the peer covering most degraded cells (Oracle), every peer
  covering more than a share;
- MAIN's own matching, which an agent only has *after* receiving every peer's features:
  the peer MAIN's hard selection takes most cells from (over the frame, or in the
  degraded region), and the one with the largest match-over-no-match margin there;
- the previous step's answer (the same rules one step late), and camera poses (nearest
  peer, smallest angle between optical axes), which the agents are not given.

Run: ``python -m benchmarks.who_signals [--data DIR] [--out experiments/results/policies]``
(about 2 minutes on 2 cores with ``--precomputed``). Writes who_signals.json / .md.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import numpy as np
import torch

from main_env import swarm_perception_v0
from main_env.env.perception import Message
from main_env.files import atomic_write_bytes, atomic_write_json
from main_env.models.main import MAIN


def main_shares(env, agent: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For ``agent`` at the current step, fusing every peer: the share of its cells MAIN
    takes from each peer, over the frame and inside the degraded region, and each peer's
    mean positive (match - no-match) margin in the region. Uses the environment's
    perception service directly (its caches and alignment store)."""
    w = env.world
    i, t = env.possible_agents.index(agent), w.t
    own = w.frame_key(i, t)
    msgs = [Message(w.frame_key(b, t), env.config.codec) for b in env.peer_order(agent)]
    keys = [own] + [m.sender for m in msgs]
    feats = dict(zip(keys, env.perception.features(keys, w.image), strict=True))
    match = env.perception.matches([(own, m) for m in msgs], feats)
    aligned = [MAIN.gather(feats[m.sender][None], match[(own, m)].index[None]) for m in msgs]
    _, src = MAIN.select(feats[own][None], aligned,
                         [match[(own, m)].score[None] for m in msgs],
                         [match[(own, m)].nomatch[None] for m in msgs])
    stride = env.h // env.model.grid[0]
    mask = torch.from_numpy(w.mask(i, t)[stride // 2::stride, stride // 2::stride])
    frame = np.array([(src[0] == k + 1).float().mean().item() for k in range(len(msgs))])
    region = np.array([(src[0][mask] == k + 1).float().mean().item()
                       for k in range(len(msgs))])
    margin = np.array([float((match[(own, m)].score - match[(own, m)].nomatch)[mask]
                             .clamp(min=0).mean()) for m in msgs])
    return frame, region, margin


def pose_signals(env, agent: str) -> tuple[np.ndarray, np.ndarray]:
    """Distance to each peer's camera (m) and angle between optical axes (rad)."""
    i, t = env.possible_agents.index(agent), env.world.t
    poses = [env.world.gt_frame(t, d).pose for d in range(env.n)]
    peers = env.peer_order(agent)
    dist = np.array([np.linalg.norm(poses[b][:3, 3] - poses[i][:3, 3]) for b in peers])
    ang = np.array([np.arccos(np.clip(poses[i][:3, 2] @ poses[b][:3, 2], -1, 1))
                    for b in peers])
    return dist, ang


def collect(env, seeds: list[int]) -> list[dict]:
    subsets = [s for k in range(1, env.n) for s in itertools.combinations(range(env.n - 1), k)]
    rows = []
    for seed in seeds:
        _, infos = env.reset(seed=seed)
        degraded = [a for a in env.agents if env.privileged(a)["degraded"]]
        while env.agents:
            gains = env.subset_rewards(degraded, subsets)
            coverage = env.peer_coverage()
            step = []
            for a in degraded:
                frame, region, margin = main_shares(env, a)
                dist, ang = pose_signals(env, a)
                step.append({"seed": seed, "agent": a, "t": env.world.t,
                             "gain": gains[a].tolist(),
                             "coverage": coverage[env.possible_agents.index(a)].tolist(),
                             "share_frame": frame.tolist(), "share_region": region.tolist(),
                             "margin_region": margin.tolist(), "distance": dist.tolist(),
                             "axis_angle": ang.tolist()})
            env.step({a: np.zeros(env.n - 1, np.int64) for a in env.agents})
            rows += step
    return rows


def score(rows: list[dict], n_peers: int) -> dict:
    """Mean gain (mIoU points) of each rule over the degraded agent-steps."""
    subsets = [s for k in range(1, n_peers + 1)
               for s in itertools.combinations(range(n_peers), k)]
    index = {s: k for k, s in enumerate(subsets)}
    gains = np.array([r["gain"] for r in rows])  # (S, subsets)

    def pick(sub) -> np.ndarray:
        return np.array([gains[k, index[s]] if s else 0.0 for k, s in enumerate(sub)])

    def argmax_of(key, sign=1):
        return pick([(int(np.argmax(sign * np.array(r[key]))),) for r in rows])

    out = {"best subset (hindsight)": gains.max(1),
           "best single peer (hindsight)": pick([(int(np.argmax(gains[k, :n_peers])),)
                                                for k in range(len(rows))])}
    for size in range(1, n_peers + 1):
        cols = [index[s] for s in subsets if len(s) == size]
        out[f"mean subset of {size} (RandomK)"] = gains[:, cols].mean(1)
    out["Oracle: most coverage (privileged)"] = argmax_of("coverage")
    for thr in (0.0, 0.2):
        out[f"every peer covering > {thr:.0%} (privileged)"] = pick(
            [tuple(k for k in range(n_peers) if r["coverage"][k] > thr) for r in rows])
    out["MAIN's most-selected peer, frame (after receiving all)"] = argmax_of("share_frame")
    out["MAIN's most-selected peer, degraded region (after receiving all)"] = argmax_of(
        "share_region")
    out["MAIN's largest match margin, degraded region (after receiving all)"] = argmax_of(
        "margin_region")
    # One step late: the rule's choice at t - 1 of the same episode (AllComm at its start).
    late = {"Oracle one step late (privileged)": "coverage",
            "MAIN's most-selected peer one step late, region": "share_region"}
    for name, key in late.items():
        sub, prev = [], None
        for r in rows:
            cur = (r["seed"], r["agent"])
            sub.append(tuple(range(n_peers)) if prev is None or prev[0] != cur
                       else (int(np.argmax(prev[1])),))
            prev = (cur, r[key])
        out[name] = pick(sub)
    out["nearest camera (poses, not observed)"] = argmax_of("distance", -1)
    out["smallest optical-axis angle (poses, not observed)"] = argmax_of("axis_angle", -1)
    return {k: float(100 * np.mean(v)) for k, v in out.items()}


def markdown(doc: dict) -> str:
    oracle = doc["gains"]["Oracle: most coverage (privileged)"]
    lines = [f"Degraded agent-steps: {doc['agent_steps']}; gain = mean degraded-region mIoU "
             f"over the local output, points; share = of Oracle's {oracle:.2f}.", "",
             "| rule | gain | share of Oracle |", "|---|---|---|"]
    for name, g in doc["gains"].items():
        lines.append(f"| {name} | {g:+.2f} | {100 * g / oracle:.0f} % |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=None)
    ap.add_argument("--precomputed", default="runs/store-demo-p4")
    ap.add_argument("--degradation-pool", type=int, default=4)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--max-cycles", type=int, default=32)
    ap.add_argument("--out", default="experiments/results/policies")
    args = ap.parse_args(argv)
    cfg = {"split": "test", "max_cycles": args.max_cycles,
           "degradation_pool": args.degradation_pool, "lambda_bytes": 0.0}
    if args.data:
        cfg["data"] = args.data
    if args.precomputed and Path(args.precomputed).exists():
        cfg["precomputed"] = args.precomputed
    env = swarm_perception_v0.parallel_env(**cfg)
    seeds = [s * 1000 + e for s in range(args.seeds) for e in range(args.episodes)]
    t0 = time.perf_counter()
    rows = collect(env, seeds)
    argv = sys.argv[1:] if argv is None else argv
    doc = {"command": " ".join(["python -m benchmarks.who_signals", *argv]),
           "env_config": {k: str(v) for k, v in cfg.items()}, "seeds": seeds,
           "agent_steps": len(rows), "seconds": time.perf_counter() - t0,
           "gains": score(rows, env.n - 1)}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "who_signals.json", doc)
    atomic_write_bytes(out / "who_signals.md", markdown(doc).encode())
    print(markdown(doc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
