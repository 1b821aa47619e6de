"""Write your own communication policy: a degraded-looking drone asks the peer whose key
is most similar to its own, everyone else stays silent. Then compare it with the
baselines on the same seeded episodes.

    python examples/custom_policy.py                       # the demo dataset
    python examples/custom_policy.py --data DIR --episodes 1 --max-cycles 4
"""

import argparse

import numpy as np

from main_env import swarm_perception_v0
from policies.base import Policy
from policies.evaluate import run_episodes
from policies.registry import make_policy


class NearestKey(Policy):
    """Ask the one peer whose key is nearest to mine, if my image looks noisy."""

    name = "nearestkey"

    def act(self, agent, obs, info=None):
        bits = np.zeros(self.n - 1, np.int64)
        # Sensor noise is high-frequency: a large mean gradient means a dirty lens.
        img = obs["image"].astype(np.float32).mean(axis=2)
        if np.abs(np.diff(img, axis=1)).mean() > 12.0:
            dist = np.linalg.norm(obs["peer_keys"] - obs["own_key"], axis=1)
            bits[int(np.argmin(dist))] = 1
        return bits


parser = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--data", default=None, help="a recorded dataset (default: demo preset)")
parser.add_argument("--episodes", type=int, default=2)
parser.add_argument("--max-cycles", type=int, default=16)
args = parser.parse_args()

env = swarm_perception_v0.parallel_env(data=args.data, split="test",
                                       max_cycles=args.max_cycles)
print("| policy | mIoU degraded | gain | MB/agent/step | who acc. | clean ask |")
print("|---|---|---|---|---|---|")
for policy in (NearestKey(), make_policy("nocomm"), make_policy("random1"),
               make_policy("oracle", env)):  # the privileged bound: built with its env
    r = run_episodes(policy, env, args.episodes, seed=0)
    print(f"| {policy.name} | {r['miou_degraded']:.2f} | {r['gain_degraded']:+.2f} | "
          f"{r['mb_per_agent_step']:.4f} | {r['who_accuracy']:.0f} | "
          f"{r['clean_ask_rate']:.0f} |")
env.close()
