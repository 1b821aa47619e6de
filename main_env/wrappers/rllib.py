"""Ray RLlib's view of swarm_perception_v0: the environment under RLlib's own PettingZoo
wrapper (``ParallelPettingZooEnv``), registered as ``swarm_perception_v0`` so that env
runners in their own processes, or on a Ray cluster, build it from its config
(``policies/rllib.py`` trains on it).
"""

from __future__ import annotations

import torch
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
from ray.tune.registry import register_env

from main_env import swarm_perception_v0
from main_env.wrappers.views import GeometryObservations

ENV_NAME = "swarm_perception_v0"


def make_env(env_config: dict) -> ParallelPettingZooEnv:
    """The environment as RLlib sees it (RLlib's PettingZoo wrapper of the ParallelEnv);
    ``env_config`` is EnvConfig's keywords (``data``, ``lambda_bytes``, ...), plus
    ``torch_threads`` for this runner's MAIN (default 1: runners share the cores) and
    ``geometry`` (the geometric rule's entries in every observation, a registered swarm
    with ``observe_poses``: ``main_env.wrappers.views.GeometryObservations``)."""
    cfg = dict(env_config)
    torch.set_num_threads(int(cfg.pop("torch_threads", 1)))
    geometry = bool(cfg.pop("geometry", False))
    env = swarm_perception_v0.parallel_env(**cfg)
    if geometry:
        env = GeometryObservations(env)
    return ParallelPettingZooEnv(env)


register_env(ENV_NAME, make_env)
