"""Soak run (its own process, so its memory is its own): random actions for many agent-
steps across many episodes; prints one JSON line with the peak RSS, the RSS after the
warm-up and at the end, and the largest cache size seen against its limit.

    python tests/soak.py DATA --agent-steps 20000 --cache-mb 16
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch

from main_env import swarm_perception_v0
from main_env.models.variants import build_model


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_rss_mb() -> float:
    """This process's own peak resident memory (VmHWM). Not getrusage's ru_maxrss: Linux
    carries the parent's high-water mark across fork and exec into it, so a soak started
    from a large pytest process reported pytest's peak (2,075 MB for a 13 MB child)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmHWM line in /proc/self/status")


def rss_parts_mb() -> dict:
    """Resident memory split as the kernel counts it: anonymous (heap, tensors), file-
    backed (mapped libraries and files), shared memory."""
    out = {}
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(("RssAnon", "RssFile", "RssShmem")):
                name, kb = line.split(":")
                out[name.strip()] = int(kb.split()[0]) / 1024
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("--agent-steps", type=int, default=20000)
    ap.add_argument("--cache-mb", type=float, default=16.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--series", type=int, default=0,
                    help="also record RSS parts and cache bytes every this many agent-steps")
    args = ap.parse_args()
    torch.manual_seed(0)
    torch.set_num_threads(1)
    model = build_model("main", "lite").eval()  # random weights: the cost is the same
    env = swarm_perception_v0.parallel_env(data=args.data, model=model,
                                           cache_mb=args.cache_mb, degradation_pool=2,
                                           split="all")
    rng = np.random.default_rng(args.seed)
    caches = [env.perception.cache, env.world.frames]
    limit = sum(c.max_bytes for c in caches)
    steps = episodes = 0
    peak_cache = 0
    warm_rss = None
    series = []
    next_sample = args.series
    t0 = time.perf_counter()
    while steps < args.agent_steps:
        env.reset(seed=int(rng.integers(2**31)))
        episodes += 1
        while env.agents and steps < args.agent_steps:
            env.step({a: rng.integers(0, 2, env.n - 1) for a in env.agents})
            steps += env.n
            peak_cache = max(peak_cache, sum(c.bytes for c in caches))
            if warm_rss is None and steps >= args.agent_steps // 10:
                warm_rss = rss_mb()
            if args.series and steps >= next_sample:
                next_sample += args.series
                series.append({"agent_steps": steps, "rss_mb": rss_mb(),
                               "cache_mb": sum(c.bytes for c in caches) / 2**20,
                               "entries": sum(len(c) for c in caches), **rss_parts_mb()})
    print(json.dumps({
        "agent_steps": steps, "episodes": episodes, "seconds": time.perf_counter() - t0,
        "peak_rss_mb": peak_rss_mb(),
        "rss_after_warmup_mb": warm_rss, "rss_end_mb": rss_mb(),
        "peak_cache_bytes": peak_cache, "cache_limit_bytes": limit,
        "evictions": sum(c.evictions for c in caches),
        "open_shards": len(env.dataset._open),
        "max_open_shards": env.dataset.max_open_shards, "rss_end_parts_mb": rss_parts_mb(),
        **({"series": series} if series else {})}))


if __name__ == "__main__":
    main()
