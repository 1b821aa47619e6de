"""The policy interface and the baseline policies.

Every policy emits request bits int64 (N-1,) in the environment's peer order
(``env.peer_order(agent)``); ``to_env_action`` converts them for a ``single_request``
environment (the first requested peer, 0 for nobody). Privileged policies (Oracle,
BestSubset) read ground truth through the environment and say so in ``privileged``:
they are bounds, not deployable policies.
"""

from __future__ import annotations

import itertools

import numpy as np

from main_env.errors import ConfigError


class Policy:
    """Maps observations to request bits. Subclasses implement ``act`` (one agent) or
    override ``act_all`` (every live agent at once)."""

    name = "policy"
    privileged = False

    def reset(self, env, seed: int | None = None) -> None:
        """Called after each ``env.reset``; ``env`` is the (unwrapped) environment."""
        self.env = env
        self.n = env.n

    def act(self, agent: str, obs: dict, info: dict | None = None) -> np.ndarray:
        raise NotImplementedError

    def act_all(self, obs: dict, infos: dict | None = None) -> dict[str, np.ndarray]:
        infos = infos or {}
        return {a: self.act(a, o, infos.get(a)) for a, o in obs.items()}


def to_env_action(env, bits: np.ndarray):
    """Request bits -> the environment's action format."""
    bits = np.asarray(bits, np.int64)
    if env.config.single_request:
        on = np.flatnonzero(bits)
        return int(on[0] + 1) if on.size else 0
    return bits


class NoComm(Policy):
    """Ask nobody: the local (Inpainting) output, the lower bound."""

    name = "nocomm"

    def act(self, agent, obs, info=None):
        return np.zeros(self.n - 1, np.int64)


class AllComm(Policy):
    """Ask every peer: MAIN with all the information, at the most bytes."""

    name = "allcomm"

    def act(self, agent, obs, info=None):
        return np.ones(self.n - 1, np.int64)


class RandomK(Policy):
    """Ask k peers drawn uniformly (When2com's RandCom), seeded per episode."""

    def __init__(self, k: int = 1) -> None:
        if k < 0:
            raise ConfigError(f"RandomK needs k >= 0, got {k}")
        self.k = k
        self.name = f"random{k}"

    def reset(self, env, seed=None):
        super().reset(env, seed)
        self.rng = np.random.default_rng(seed)

    def act(self, agent, obs, info=None):
        bits = np.zeros(self.n - 1, np.int64)
        bits[self.rng.choice(self.n - 1, min(self.k, self.n - 1), replace=False)] = 1
        return bits


class Oracle(Policy):
    """A degraded agent asks the peer(s) whose views cover most of its degraded cells
    (ground-truth correspondences, ``env.peer_coverage()``); clean agents ask nobody."""

    privileged = True

    def __init__(self, k: int = 1) -> None:
        self.k = k
        self.name = "oracle" if k == 1 else f"oracle{k}"

    def act_all(self, obs, infos=None):
        cov = self.env.peer_coverage()
        out = {}
        for a in obs:
            c = cov[self.env.possible_agents.index(a)]
            bits = np.zeros(self.n - 1, np.int64)
            if c.max() > 0:
                top = np.argsort(-c, kind="stable")[:self.k]
                bits[top[c[top] > 0]] = 1
            out[a] = bits
        return out

    def act(self, agent, obs, info=None):
        return self.act_all({agent: obs})[agent]


class BestSubset(Policy):
    """Exhaustive search: per agent, the subset of at most ``max_links`` peers whose
    delivered features give the highest reward this step (each agent's reward depends
    only on what it receives, so agents are searched independently). The upper bound."""

    privileged = True

    def __init__(self, max_links: int | None = None) -> None:
        self.max_links = max_links
        self.name = "bestsubset" if max_links is None else f"bestsubset{max_links}"

    def act_all(self, obs, infos=None):
        env = self.env
        m = env.n - 1
        kmax = m if self.max_links is None else self.max_links
        subsets = [s for k in range(kmax + 1) for s in itertools.combinations(range(m), k)]
        rewards = env.subset_rewards(list(obs), subsets)
        out = {}
        for a in obs:
            best = subsets[int(np.argmax(rewards[a]))]  # ties: the smallest subset first
            bits = np.zeros(m, np.int64)
            bits[list(best)] = 1
            out[a] = bits
        return out
