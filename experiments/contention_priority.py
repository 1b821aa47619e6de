"""How much of `contention`'s gap to the best joint allocation knowing the other drones'
needs closes: a centralised bound, not a deployable policy.

Every drone runs the tuned rule (`guarded:backoff=1,min_dirt=0.1,min_share=0.6`); then
only the two drones whose request has the highest priority keep it (the swarm budget's
two replies), the others ask nobody. The priority is read from every drone's own
observation at once, as if each broadcast it beside its key: ``dirt`` its need map's
dirty share of cells, ``dirtshare`` that share times the part of its dirty ground its
chosen peer sees (``peer_shares``). Both runs meet the same runs as the rule, so the
difference is paired.

Usage: python experiments/contention_priority.py --data DIR [--split test] [--seeds 32]
       [--episodes 4] [--priority dirt,dirtshare]

Prints one JSON line: per policy the mean gain (mIoU points in the degraded drones'
rectangles over their cameras alone) with its standard error over runs, and per priority
its paired difference from the rule.
"""

from __future__ import annotations

import argparse
import json
import warnings

import numpy as np

from main_env import swarm_perception_v0
from main_env.wrappers.views import need_map, peer_shares
from policies.base import Policy
from policies.evaluate import run_episodes
from policies.registry import make_policy

RULE = "guarded:backoff=1,min_dirt=0.1,min_share=0.6"
PRIORITIES = ("dirt", "dirtshare")


class TopPriority(Policy):
    """The rule's requests, kept only for the ``keep`` drones of highest priority."""

    def __init__(self, rule: Policy, priority: str, keep: int = 2) -> None:
        self.rule, self.priority, self.keep = rule, priority, keep
        self.name = f"top{keep}-{priority}"

    def reset(self, env, seed=None):
        super().reset(env, seed)
        self.rule.reset(env, seed)

    def act_all(self, obs, infos=None):
        bits = self.rule.act_all(obs, infos)
        view, score = self.env, {}
        for a, o in obs.items():
            if not bits[a].any():
                continue
            i = view.possible_agents.index(a)
            dirty = need_map(o, view.cell_stride)
            share = peer_shares(o["image"], o["own_pose"], o["peer_poses"],
                                view.intrinsics[i], view.intrinsics[view.peer_order(a)],
                                view.cell_stride, dirty)[0]
            score[a] = dirty.mean() * (share[bits[a] > 0].max()
                                       if self.priority == "dirtshare" else 1.0)
        kept = sorted(score, key=lambda a: -score[a])[:self.keep]
        return {a: b if a in kept else np.zeros_like(b) for a, b in bits.items()}


def run_gains(policy, env, seeds: int, episodes: int) -> np.ndarray:
    """Each run's mean gain, runs in the order of ``policy eval``'s seeds."""
    out = []
    for s in range(seeds):
        r = run_episodes(policy, env, episodes, s)
        out += [float(np.mean(r["gain_values"][r["run_values"] == e]))
                for e in range(episodes)]
    return np.array(out)


def se(v: np.ndarray) -> float:
    """The standard error of the mean of ``v``."""
    return float(v.std(ddof=1) / np.sqrt(len(v)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--seeds", type=int, default=32)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--priority", default=",".join(PRIORITIES))
    args = ap.parse_args()
    chosen = args.priority.split(",")
    unknown = sorted(set(chosen) - set(PRIORITIES))
    if unknown:
        ap.error(f"unknown priority {unknown}; expected some of {list(PRIORITIES)}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = swarm_perception_v0.parallel_env(scenario="contention", data=args.data,
                                               split=args.split, max_cycles=6,
                                               cache_mb=3072)
    rule = run_gains(make_policy(RULE, env), env, args.seeds, args.episodes)
    out = {"runs": len(rule), "rule": {"gain": float(rule.mean()), "se": se(rule)}}
    for p in chosen:
        got = run_gains(TopPriority(make_policy(RULE, env), p), env, args.seeds,
                        args.episodes)
        out[f"top2-{p}"] = {"gain": float(got.mean()), "se": se(got),
                            "minus_rule": float((got - rule).mean()),
                            "minus_rule_se": se(got - rule)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
