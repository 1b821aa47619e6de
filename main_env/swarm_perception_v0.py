"""swarm_perception_v0: the versioned entry point, as PettingZoo's own environments have.

``parallel_env(**config)`` is the ParallelEnv, ``env(**config)`` its AEC form (through
``parallel_to_aec``), ``raw_env`` the class. See main_env/env/swarm_env.py for the spaces,
rewards and every config key.
"""

from __future__ import annotations

from pettingzoo.utils.conversions import parallel_to_aec

from main_env.env.swarm_env import EnvConfig, SwarmPerceptionEnv, config_keys

raw_env = SwarmPerceptionEnv
__all__ = ["parallel_env", "env", "raw_env", "EnvConfig", "config_keys"]


def parallel_env(**config) -> SwarmPerceptionEnv:
    """The ParallelEnv. Every keyword is an ``EnvConfig`` field."""
    return SwarmPerceptionEnv(**config)


def env(**config):
    """The AEC form of the environment (PettingZoo's ``parallel_to_aec``)."""
    return parallel_to_aec(SwarmPerceptionEnv(**config))
