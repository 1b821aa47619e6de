"""Extending main-env from a script of your own: a link model and a scenario, written
here, with no edit to the package, run in the ParallelEnv, in BatchedSwarm and in the
evaluation (docs/extending.md walks through it).

    python examples/extending.py [--data DIR] [--episodes 2]
    main-env policy eval --scenario examples/extending.py:SHORT_RANGE --policies nocomm,guarded

The link is a short-range radio (a 60 GHz or optical link, say): a message arrives only
while its two drones are within ``range_m`` of each other, and fades out over
``edge_m`` beyond it. In swarm-city-v1's tight formation the median distance between
two drones is about 12 m, so a 15 m range cuts a fair share of the pairs.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

from main_env import swarm_perception_v0
from main_env.env.batched import BatchedSwarm
from main_env.env.linkmodel import LinkModel
from main_env.env.scenarios import Scenario
from policies.evaluate import evaluate_policies


@dataclass(frozen=True)
class ShortRange(LinkModel):
    """A message arrives with probability 1 within ``range_m`` metres, falling linearly to
    0 over the next ``edge_m`` metres; one uniform draw per ordered pair and step."""

    range_m: float = 15.0
    edge_m: float = 5.0
    name = "short-range"
    needs_positions = True  # the core hands ``deliver`` the drones' true positions

    def deliver(self, granted, rng, state, positions):
        d = np.linalg.norm(positions[:, None] - positions[None, :], axis=-1)
        arrive = np.clip(1.0 - (d - self.range_m) / self.edge_m, 0.0, 1.0)
        return granted & (rng.random(granted.shape) < arrive), state


#: The registered swarm over that link. What it hides: nothing a pose does not carry (the
#: peers' broadcast poses give their distances, so a rule can read who is in range).
SHORT_RANGE = Scenario(
    "short-range", "the registered swarm over a 15 m short-range link", None,
    "nothing a pose does not carry: the broadcast poses give each peer's distance",
    {"link_model": ShortRange()})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None, help="dataset folder (default: the demo)")
    ap.add_argument("--episodes", type=int, default=2)
    args = ap.parse_args()
    config = {"scenario": SHORT_RANGE, "data": args.data, "split": "test", "max_cycles": 3}

    env = swarm_perception_v0.parallel_env(**config)
    obs, infos = env.reset(seed=0)
    asked = lost = 0
    while env.agents:
        actions = {a: np.ones(env.n - 1, np.int64) for a in env.agents}  # ask everyone
        obs, rewards, _, _, infos = env.step(actions)
        asked += sum(int(i["granted"].sum()) for i in infos.values())
        lost += sum(int((i["granted"] & ~i["delivered"]).sum()) for i in infos.values())
    print(f"ParallelEnv: {lost} of {asked} granted messages out of range")

    venv = BatchedSwarm(copies=2, seed=0, **config)
    venv.reset()
    _, rew, _, _, info = venv.step(np.ones((2, venv.n, venv.n - 1), np.int64))
    print(f"BatchedSwarm: {int(info['delivered'].sum())} of {int(info['granted'].sum())} "
          f"granted messages arrived in the first step of 2 copies")

    doc = evaluate_policies(["nocomm", "allcomm"], config, [None], episodes=args.episodes,
                            seeds=(0,), progress=False)
    for row in doc["rows"]:
        print(f"{row['policy']:>8}: gain {row['gain_degraded']:+.2f} points, "
              f"{row['links_per_agent_step']:.2f} links per agent-step")


if __name__ == "__main__":
    main()
