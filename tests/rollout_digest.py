"""Prints the sha256 of every observation, reward and info of a seeded random-action
rollout (its own process, so tests can vary PYTHONHASHSEED and torch's settings).

    python tests/rollout_digest.py DATA [--deterministic]
"""

from __future__ import annotations

import argparse
import hashlib
import sys

import numpy as np
import torch

from main_env import swarm_perception_v0
from main_env.models.variants import build_model


def digest(env, seed: int = 3, episodes: int = 2) -> str:
    h = hashlib.sha256()
    rng = np.random.default_rng(seed)

    def feed(x):
        if isinstance(x, dict):
            for k in sorted(x):
                h.update(str(k).encode())
                feed(x[k])
        elif isinstance(x, (list, tuple)):
            for v in x:
                feed(v)
        elif isinstance(x, np.ndarray):
            h.update(x.dtype.str.encode() + str(x.shape).encode() + x.tobytes())
        else:
            h.update(repr(x).encode())

    for e in range(episodes):
        feed(env.reset(seed=seed if e == 0 else None))
        while env.agents:
            feed(env.step({a: rng.integers(0, 2, env.n - 1) for a in env.agents}))
    return h.hexdigest()


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("--deterministic", action="store_true")
    args = ap.parse_args()
    if args.deterministic:
        torch.use_deterministic_algorithms(True)
    torch.manual_seed(0)
    model = build_model("main", "lite").eval()
    env = swarm_perception_v0.parallel_env(data=args.data, model=model, max_cycles=4)
    sys.stdout.write(digest(env) + "\n")
