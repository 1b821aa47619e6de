"""Train a shared who-to-ask PPO policy on swarm_perception_v0, then compare it with the
baselines on the test episodes.

    python examples/train_ppo.py                                  # demo dataset, ~100k steps
    python examples/train_ppo.py --data DIR --timesteps 2000 --out runs/ppo-small

The second line is a smoke test of the loop: 2,000 agent-steps are far too few to learn
whom to ask, and such a policy usually never asks (its gain is 0). The first takes about
30-40 minutes on 2 cores (PPO here runs at 40-60 agent-steps/s); the shipped `ppo` policy
trained on 193,536 agent-steps (experiments/results/policies.md).

Resumable: run it again with the same --out to continue. `main-env policy train` and
`main-env policy eval` do the same with more options.
"""

import argparse

from policies.evaluate import evaluate_policies, markdown
from policies.train import PPOConfig, train_ppo

parser = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--data", default=None, help="a recorded dataset (default: demo preset)")
parser.add_argument("--timesteps", type=int, default=100_000, help="agent-steps")
parser.add_argument("--out", default="runs/ppo-example")
parser.add_argument("--lambda-bytes", type=float, default=0.1, help="reward cost per MB")
parser.add_argument("--max-cycles", type=int, default=16)
args = parser.parse_args()

env = {"data": args.data, "lambda_bytes": args.lambda_bytes, "max_cycles": args.max_cycles,
       "degradation_pool": 4}
config = PPOConfig(timesteps=args.timesteps, save_every=max(1, args.timesteps // 4),
                   n_steps=16, batch_size=96, env={**env, "split": "train"})
out = train_ppo(config, args.out)

# The same seeded test episodes for the learned policy and the baselines.
doc = evaluate_policies(["nocomm", "allcomm", "random1", "oracle", f"ppo:{out}"],
                        {**env, "split": "test"}, budgets=[None], episodes=2, seeds=(0,))
print(markdown(doc), end="")
