"""Codec and budget sweep under MAIN: how much segmentation a degraded drone gets back
for the bytes it receives, asking every peer (AllComm) or only the oracle's peer.

    python examples/bandwidth_sweep.py                     # the demo dataset
    python examples/bandwidth_sweep.py --data DIR --episodes 1 --max-cycles 4
"""

import argparse

from main_env import swarm_perception_v0
from policies.evaluate import run_episodes
from policies.registry import make_policy

parser = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--data", default=None, help="a recorded dataset (default: demo preset)")
parser.add_argument("--episodes", type=int, default=2)
parser.add_argument("--max-cycles", type=int, default=16)
parser.add_argument("--codecs", default="fp32,fp16,int8")
parser.add_argument("--budgets", default="none,200000,400000",
                    help="bytes per agent per step ('none': unlimited)")
args = parser.parse_args()

print("| codec | budget (B) | policy | mIoU degraded | gain | MB/agent/step | links |")
print("|---|---|---|---|---|---|---|")
for codec in args.codecs.split(","):
    for budget in args.budgets.split(","):
        env = swarm_perception_v0.parallel_env(
            data=args.data, split="test", max_cycles=args.max_cycles, codec=codec,
            bandwidth_budget=None if budget == "none" else float(budget))
        for name in ("allcomm", "oracle"):
            r = run_episodes(make_policy(name, env), env, args.episodes, seed=0)
            print(f"| {codec} | {budget} | {name} | {r['miou_degraded']:.2f} | "
                  f"{r['gain_degraded']:+.2f} | {r['mb_per_agent_step']:.4f} | "
                  f"{r['links_per_agent_step']:.2f} |")
        env.close()
