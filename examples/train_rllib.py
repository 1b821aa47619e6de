"""Train a shared who-to-ask PPO policy on swarm_perception_v0 with Ray RLlib: env runners
sample in their own processes (one MAIN each), the learner updates one module shared by
every drone. Needs the optional extra: ``pip install -e ".[rllib]"``.

    python examples/train_rllib.py --iterations 20 --env-runners 2       # this machine
    python examples/train_rllib.py --address auto --env-runners 32       # a Ray cluster
    python examples/train_rllib.py --alignment pose --observe-poses --geometry  # registered

Resumable: run it again with the same --out to continue from the last iteration. On a
cluster every node needs the dataset at --data's path (or leave --data out: each runner
records the small demo preset into its cache on first use).
"""

import argparse

from policies.rllib import train

parser = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--data", default=None, help="a recorded dataset (default: demo preset)")
parser.add_argument("--iterations", type=int, default=20)
parser.add_argument("--env-runners", type=int, default=2)
parser.add_argument("--fragment", type=int, default=32, help="env steps per runner and "
                    "iteration")
parser.add_argument("--address", default=None, help="Ray cluster address (default: local)")
parser.add_argument("--lambda-bytes", type=float, default=0.01, help="reward cost per MB")
parser.add_argument("--max-cycles", type=int, default=16)
parser.add_argument("--alignment", default=None, help="none (default), pose, pose+learned")
parser.add_argument("--observe-poses", action="store_true",
                    help="keys carry the pose estimates (a registered swarm)")
parser.add_argument("--geometry", action="store_true", help="the geometric rule's shares "
                    "in the observation (needs --alignment and --observe-poses)")
parser.add_argument("--scenario", default=None, help="a registered scenario "
                    "(main-env env scenarios)")
parser.add_argument("--outcomes", default=None, help="an outcome table: steps are lookups")
parser.add_argument("--out", default="runs/rllib-example")
args = parser.parse_args()

env = {"data": args.data, "lambda_bytes": args.lambda_bytes, "max_cycles": args.max_cycles,
       "split": "train"}
if args.scenario is None and args.outcomes is None:
    env["degradation_pool"] = 4  # a scenario or a table brings its own pools
for key in ("alignment", "scenario", "outcomes"):
    if getattr(args, key) is not None:
        env[key] = getattr(args, key)
if args.observe_poses:
    env["observe_poses"] = True
if args.geometry:
    env["geometry"] = True
doc = train(env, args.out, iterations=args.iterations, env_runners=args.env_runners,
            address=args.address, fragment=args.fragment)
last = doc["iterations"][-1]
print(f"{last['iteration']} iterations; last: {last['agent_steps']} agent-steps in "
      f"{last['seconds']:.1f} s ({last['agent_steps_per_s']:.1f}/s); checkpoint {args.out}")
