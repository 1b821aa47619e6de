"""Render one episode's mosaic (every drone's camera, its degradation, its fused
segmentation and whom it asked) to a GIF or MP4, with a policy of your choice.

    python examples/render_episode.py --out episode.gif    # the demo dataset, Oracle
    python examples/render_episode.py --data DIR --policy allcomm --max-cycles 4 --out e.mp4
"""

import argparse

from main_env import swarm_perception_v0
from main_env.env.video import write_video
from policies.base import policy_actions, reset_policy, to_env_action
from policies.registry import make_policy

parser = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--data", default=None, help="a recorded dataset (default: demo preset)")
parser.add_argument("--policy", default="oracle", help="nocomm, allcomm, random1, oracle, ...")
parser.add_argument("--max-cycles", type=int, default=16)
parser.add_argument("--seed", type=int, default=0)
parser.add_argument("--out", default="episode.gif", help="a .gif or .mp4 path")
args = parser.parse_args()

env = swarm_perception_v0.parallel_env(data=args.data, split="test",
                                       max_cycles=args.max_cycles, render_mode="rgb_array")
policy = make_policy(args.policy, env)
obs, infos = env.reset(seed=args.seed)
reset_policy(policy, env, seed=args.seed)
frames = []
while env.agents:
    bits = policy_actions(policy, obs, infos)
    obs, rewards, terms, truncs, infos = env.step({a: to_env_action(env, b)
                                                   for a, b in bits.items()})
    frames.append(env.render())
path = write_video(args.out, frames, fps=env.metadata["render_fps"])
print(f"wrote {path}: {len(frames)} frames of {frames[0].shape[1]}x{frames[0].shape[0]} px")
env.close()
