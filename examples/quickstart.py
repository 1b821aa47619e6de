"""A gym-style loop over swarm_perception_v0: every drone asks a random subset of peers.

    python examples/quickstart.py                # the demo dataset + the shipped lite MAIN
    python examples/quickstart.py --data DIR --steps 5
"""

import argparse

import numpy as np

from main_env import swarm_perception_v0

parser = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--data", default=None, help="a recorded dataset (default: demo preset)")
parser.add_argument("--steps", type=int, default=20)
args = parser.parse_args()

env = swarm_perception_v0.parallel_env(data=args.data)
obs, infos = env.reset(seed=0)
for step in range(args.steps):
    if not env.agents:
        obs, infos = env.reset()
    actions = {agent: env.action_space(agent).sample() for agent in env.agents}
    obs, rewards, terminations, truncations, infos = env.step(actions)
    # which drones are truly degraded is ground truth: the simulator's, not an agent's
    degraded = [a for a in infos if env.privileged(a)["degraded"]]
    for a in degraded:
        i = infos[a]
        # requested/delivered are bool arrays over the agent's peers (env.peer_order)
        peers = np.array([env.possible_agents[d] for d in env.peer_order(a)])
        asked, got = list(peers[i["requested"]]), list(peers[i["delivered"]])
        print(f"step {step:2d} {a}: asked {asked}, got {got}, "
              f"mIoU in the degraded region {i['miou_degraded_region']:.3f} "
              f"(alone {i['miou_degraded_region_local']:.3f}), "
              f"received {i['bytes_received'] / 1e3:.0f} kB, reward {rewards[a]:+.3f}")
env.close()
