"""Many copies of ``swarm_perception_v0`` stepped together: arrays in, arrays out.

``BatchedSwarm(copies, seed, **config)`` is the batched core (``env/core.py``) at
``copies`` copies of a swarm of N drones (``SwarmCopy``: each its own seed, ``seed + k``,
its own episodes and link draws; one setup for all: MAIN, its cache, the table, the
recorded frames), stepped with one array of actions. With an outcome table
(``outcomes=ROOT``) a step is array lookups: the link rule, the table's scores and
coverage, the reward formula and the byte accounting run vectorised over every copy
and agent, and MAIN does not run. Without a table, or for the copies whose step the
table cannot answer, the segmentations are computed in one batch. Either way the numbers
are those of ``parallel_env(**config)`` copies reset with ``seed + k`` and then without
a seed (``tests/test_batched.py``).

    venv = BatchedSwarm(copies=64, seed=0, outcomes="runs/outcomes", split="train")
    obs = venv.reset()                          # dict of arrays (copies, N, ...)
    obs, rew, term, trunc, info = venv.step(actions)  # actions int (copies, N, N-1)

``step`` resets a copy whose episode ended (same-step autoreset): its row of ``obs`` is the
new episode's first observation and ``info["final_obs"]`` holds the last one of every
copy (rows of copies that did not end are the current observation). ``info`` is a dict
of arrays (copies, N, ...) with the ParallelEnv infos' fields, dtypes and peer order
(``env/infos.py``) plus ``done`` bool (copies,); ``reset_infos`` holds the same fields
as each copy's latest reset gave them (nothing measured yet). What only the simulator
knows of the last step (the true degraded drones, coverage, the oracle's peers) is
``venv.privileged``, and in ``info["privileged"]`` only with ``privileged_infos=True``.
"""

from __future__ import annotations

import numpy as np

from main_env.env import memory
from main_env.env.actions import array_requests
from main_env.env.core import SwarmCore
from main_env.env.infos import PRIVILEGED_FIELDS, batched_infos
from main_env.env.swarm_copy import SwarmCopy
from main_env.errors import ActionError, ConfigError


class BatchedSwarm:
    """``copies`` environments stepped with arrays (see the module docstring)."""

    def __init__(self, copies: int = 8, seed: int = 0, **config) -> None:
        if not isinstance(copies, (int, np.integer)) or copies < 1:
            raise ConfigError(f"copies must be a positive integer, got {copies!r}")
        # one setup for all (MAIN, its cache, the table, the recorded frames), a world,
        # link and feedback each
        first = SwarmCopy(**config)
        self.envs = [first] + [SwarmCopy(shared=first) for _ in range(copies - 1)]
        self.copies, self.n = int(copies), first.n
        self.seed = seed
        self.config = first.config
        self.possible_agents = list(first.possible_agents)
        self.observation_space = first.observation_space(self.possible_agents[0])
        self.action_space = first.action_space(self.possible_agents[0])
        self.core = SwarmCore(self.envs)
        self.table = first.outcomes
        self.lookups = 0  # steps answered by the table
        self.live_steps = 0  # steps that ran MAIN (no table, or one it could not answer)
        self._obs: dict | None = None
        self.reset_infos: dict[str, np.ndarray] = {}  # filled by reset()
        # what only the simulator knows of the last step (or reset), arrays (copies, N,
        # ...): env/infos.py's PRIVILEGED_FIELDS; for evaluation, never for a policy
        self.privileged: dict[str, np.ndarray] = {}

    # ------------------------------------------------------------------ episodes
    def reset(self, seed: int | None = None, seeds: list | None = None,
              options: list | None = None) -> dict[str, np.ndarray]:
        """Reset every copy and return the first observations, arrays (copies, N, ...).
        Copy k is seeded with ``seed + k`` (default: the constructor's seed), or with
        ``seeds[k]`` when a list is given (None: the copy's stream goes on)."""
        if seeds is None:
            base = self.seed if seed is None else seed
            seeds = [base + k for k in range(self.copies)]
        if len(seeds) != self.copies:
            raise ConfigError(f"seeds must hold one entry per copy ({self.copies}), got "
                              f"{len(seeds)}")
        memory.trim()  # (each copy's start is its ParallelEnv's reset without the dicts)
        for k, e in enumerate(self.envs):
            e.start(seeds[k])
        # the infos at reset, with the fields and shapes of every step's (env/infos.py)
        self.reset_infos = self._split(self.core.reset_arrays())
        self._obs = self.core.observe()
        return self._obs

    # ------------------------------------------------------------------ step
    def _requests(self, actions) -> np.ndarray:
        """bool (copies, N, N) requests of an action array, checked."""
        return array_requests(actions, self.n, self.config.single_request, (self.copies,))

    def step(self, actions) -> tuple:
        """Step every copy; see the module docstring for what comes back."""
        if self._obs is None:
            raise ActionError("call reset() before step()")
        res, arrays, looked_up = self.core.step(self._requests(actions))
        if looked_up:
            self.lookups += 1
        else:
            self.live_steps += 1
        rewards, infos = res.reward, self._split(arrays)
        done = np.array([e.world.advance() for e in self.envs])
        final = self.core.observe()
        obs = final
        ended = np.flatnonzero(done)
        if len(ended):
            for k in ended:
                self.envs[k].start()  # no seed: the copy's own stream goes on
            fresh = self.core.reset_arrays(ended)
            for name, v in batched_infos(fresh).items():
                self.reset_infos[name][ended] = v
            if self.config.privileged_infos:
                for name, v in batched_infos(fresh, PRIVILEGED_FIELDS).items():
                    self.reset_infos["privileged"][name][ended] = v
            # the ended copies' first observations over a copy of the final ones
            obs = {k: v.copy() for k, v in final.items()}
            for k, v in self.core.observe(ended).items():
                obs[k][ended] = v
        infos["done"] = done
        infos["final_obs"] = final
        self._obs = obs
        term = np.zeros((self.copies, self.n), bool)
        trunc = np.repeat(done[:, None], self.n, 1)
        return obs, rewards, term, trunc, infos

    def _split(self, arrays: dict) -> dict:
        """The agents' infos of ``arrays``; the privileged fields kept as
        ``self.privileged`` (and, with ``privileged_infos``, in ``infos["privileged"]``)."""
        self.privileged = batched_infos(arrays, PRIVILEGED_FIELDS)
        infos = batched_infos(arrays)
        if self.config.privileged_infos:
            infos["privileged"] = self.privileged
        return infos

    # ------------------------------------------------------------------ extras
    def close(self) -> None:
        self.envs[0].close()  # (the copies share one dataset)
