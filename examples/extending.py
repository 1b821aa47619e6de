"""Extending main-env from a script of your own: a link model, an aligner and scenarios,
written here, with no edit to the package, run in the ParallelEnv, in BatchedSwarm and in
the evaluation (docs/extending.md walks through it).

    python examples/extending.py [--data DIR] [--episodes 2]
    main-env policy eval --scenario examples/extending.py:SHORT_RANGE --policies nocomm,guarded

The link is a short-range radio (a 60 GHz or optical link, say): a message arrives only
while its two drones are within ``range_m`` of each other, and fades out over
``edge_m`` beyond it. In swarm-city-v1's tight formation the median distance between
two drones is about 12 m, so a 15 m range cuts a fair share of the pairs.

The aligner is the registered pose warp with a drone's own check on it: a reply whose warp
MAIN's features confirm on fewer than ``min_agreement`` of the windowed matches of the
receiver's clean cells is refused (fuses nothing), rather than risk a wrong warp.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

from main_env import swarm_perception_v0
from main_env.env.aligner import Pose
from main_env.env.batched import BatchedSwarm
from main_env.env.linkmodel import LinkModel
from main_env.env.scenarios import Scenario
from main_env.models.registration import Alignment, Registered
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


@dataclass(frozen=True)
class ConfirmedPose(Pose):
    """The pose warp, refused where MAIN's features confirm it on fewer than
    ``min_agreement`` of the windowed matches of the receiver's clean cells."""

    min_agreement: float = 0.3  # what pose+learned refuses below (MIN_AGREEMENT)
    name = "confirmed-pose"
    reads_features = True  # the service hands align() both frames' features
    needed_replies = False  # it reads the sender's whole map around the cells it fills

    def align(self, receiver, geometry, stride, fa=None, fb=None, window=None):
        got = super().align(receiver, geometry, stride, fa, fb)  # the warp, its agreement
        if not got.agreement >= self.min_agreement:  # (nan: no features to confirm with)
            nothing = Alignment(got.alignment.index, 0 * got.alignment.score,
                                0 * got.alignment.nomatch + 1)
            return Registered(nothing, refused=True, agreement=got.agreement)
        return got


#: The registered swarm over that link. What it hides: nothing a pose does not carry (the
#: peers' broadcast poses give their distances, so a rule can read who is in range).
SHORT_RANGE = Scenario(
    "short-range", "the registered swarm over a 15 m short-range link", None,
    "nothing a pose does not carry: the broadcast poses give each peer's distance",
    {"link_model": ShortRange()})

#: The registered swarm whose drones refuse the replies their features do not confirm.
CONFIRMED = Scenario(
    "confirmed-pose", "the registered swarm, refusing unconfirmed warps", None,
    "nothing: the refusal is the drone's own computation on what it received",
    {"alignment": ConfirmedPose()})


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

    env = swarm_perception_v0.parallel_env(**{**config, "scenario": CONFIRMED})
    env.reset(seed=0)
    while env.agents:
        env.step({a: np.ones(env.n - 1, np.int64) for a in env.agents})
    refused, aligned = env.perception.refinements["refused"], env.perception.counts["aligned"]
    print(f"ConfirmedPose: refused {refused} of the {aligned} replies it aligned")

    doc = evaluate_policies(["nocomm", "allcomm"], config, [None], episodes=args.episodes,
                            seeds=(0,), progress=False)
    for row in doc["rows"]:
        print(f"{row['policy']:>8}: gain {row['gain_degraded']:+.2f} points, "
              f"{row['links_per_agent_step']:.2f} links per agent-step")


if __name__ == "__main__":
    main()
