"""``swarm_perception_v0``: a PettingZoo ParallelEnv for learning whom to ask.

The environment composes the layers above it: a recorded dataset (``data``), MAIN
(``models``, served cached and batched by ``env.perception``) and the communication model
(``env.comm``). One step is one recorded timestep; every agent chooses which peers to ask
for their feature maps, the granted and delivered maps are fused with MAIN's multi-robot
procedure, and each agent is rewarded by the mIoU of its segmentation.

- Agents: ``drone_0 .. drone_{N-1}`` (N = ``num_drones``, default the dataset's).
- Observation: ``Dict(image uint8 (H, W, 3), peer_keys float32 (N-1, key_dim),
  own_key float32 (key_dim,), budget float32 (1,))``; the image is the agent's own camera
  after degradation; the agent is not told whether it is degraded. ``own_key`` is what the
  agent compares its peers' keys against: its own pooled key, or with
  ``key_source='learned'`` its query (computed on board, never sent).
- Action: ``MultiDiscrete([2] * (N-1))``, bit k asks ``peer_order(agent)[k]``; with
  ``single_request=True``, ``Discrete(N)``: 0 asks nobody, k asks peer k-1.
- Peer order: ascending drone index without the agent, e.g. drone_2 -> (0, 1, 3, 4, 5).
- Reward: ``iou_gain`` (mIoU minus the local-only mIoU, default) or ``iou``, over the
  degraded region (the whole frame for agents that are not degraded) or the whole frame,
  minus ``lambda_bytes`` x megabytes received; per agent, or the team mean.
- With ``observe_poses=True`` (a registered swarm) also ``own_pose float32 (12,)`` and
  ``peer_poses float32 (N-1, 12)``: the pose estimates the drones broadcast with their keys
  (rotation row-major, then position; 48 bytes more per key message).
- State: uint8 (N, H, W, 4): every drone's degraded image and its degradation mask x 255.

Config keys: ``EnvConfig``'s fields (``env/config.py``; unknown keys raise ConfigError).
"""

from __future__ import annotations

import copy
from typing import Any

import gymnasium
from pettingzoo import ParallelEnv

from main_env.env import memory
from main_env.env.actions import parse_actions
from main_env.env.config import EnvConfig, config_keys
from main_env.env.core import SwarmCore
from main_env.env.infos import (
    PRIVILEGED_FIELDS,
    PrivilegedInfoWarning,
    agent_infos,
    reset_info_arrays,
)
from main_env.env.mosaic import LastStep
from main_env.env.onboard import perception_for
from main_env.env.swarm_copy import SwarmCopy
from main_env.errors import ActionError, ConfigError

__all__ = ["SwarmPerceptionEnv", "EnvConfig", "PrivilegedInfoWarning", "config_keys"]


class SwarmPerceptionEnv(SwarmCopy, ParallelEnv):
    """The ParallelEnv: one ``SwarmCopy`` (its state and readings) with PettingZoo's API
    (see the module docstring)."""

    metadata = {"name": "swarm_perception_v0", "render_modes": ["rgb_array"],
                "render_fps": 2, "is_parallelizable": True}

    def __init__(self, **kwargs: Any) -> None:
        SwarmCopy.__init__(self, **kwargs)
        self.agents: list[str] = []
        self.render_mode = self.config.render_mode
        # Named in render()'s title when set (the environment cannot know who acts on it).
        self.render_caption: str | None = None
        self.last_step: LastStep | None = None  # what render() draws
        self._privileged: tuple = ({}, {})  # the last step's, for privileged()
        self.core = SwarmCore([self])  # the batched core at one copy

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int | None = None, options: dict | None = None):
        memory.trim()  # hand the last episode's freed tensors back (bounded RSS)
        self.start(seed)
        return self._observe(), self._infos(reset_info_arrays(self.degraded_mask()))

    def start(self, seed: int | None = None) -> None:
        """``reset``'s new episode without its observation and infos
        (``SwarmCopy.start``): every agent alive, nothing to render yet."""
        SwarmCopy.start(self, seed)
        self.agents = list(self.possible_agents)
        self.last_step = None

    def _infos(self, arrays: dict) -> dict:
        """Each agent's infos from the fields' arrays (``env/infos.py``), the privileged
        record kept for ``privileged()`` (and copied in with ``privileged_infos``)."""
        infos = agent_infos(arrays, self.agents)
        # the privileged fields' arrays and each agent's row, made into a record if asked
        self._privileged = (arrays, {a: i for i, a in enumerate(self.agents)})
        if self.config.privileged_infos:
            for a in self.agents:
                infos[a]["privileged"] = self.privileged(a)
        return infos

    def privileged(self, agent: str) -> dict:
        """What only the simulator knows of ``agent``'s last step (or reset):
        ``PRIVILEGED_FIELDS`` (whether its camera is truly degraded, the ground-truth
        peer coverage, the oracle's peers, the whole link's bytes). For analysis and
        evaluation, never for a deployable policy; the agents' infos hold it only with
        ``privileged_infos=True``."""
        arrays, row = self._privileged
        if agent not in row:
            raise ConfigError(f"no privileged record for {agent!r}: call reset() first, "
                              f"agents are {self.possible_agents}")
        # fresh arrays (and Python scalars) the caller may change
        return agent_infos({k: arrays[k][row[agent]:row[agent] + 1]
                            for k in PRIVILEGED_FIELDS}, [agent], PRIVILEGED_FIELDS)[agent]

    # ------------------------------------------------------------------ observation
    def _observe(self) -> dict:
        batch = self.core.observe()  # arrays (1, N, ...), fresh: each agent gets its rows
        return {a: {k: v[0, j] for k, v in batch.items()} for j, a in enumerate(self.agents)}

    # ------------------------------------------------------------------ step
    def step(self, actions: dict):
        if not self.agents:
            raise ActionError("the episode is over: call reset() before step()")
        # validated before any state changes
        req = parse_actions(actions, self.agents, self.possible_agents, self._peers,
                            self.config.single_request)
        t, t_send = self.world.t, self.t_send
        res, arrays, _ = self.core.step(req[None])
        infos = self._infos({k: v[0] for k, v in arrays.items()})
        rewards = {a: float(res.reward[0, i]) for i, a in enumerate(self.agents)}
        self.last_step = LastStep(t, t_send, res.plan.delivered[0], res.fused.region[0],
                                  res.local.region[0], res.nbytes.received[0],
                                  int(res.nbytes.total[0]))
        done = self.world.advance()  # at the end, the cursor stays on the last frame
        terminations = {a: False for a in self.agents}
        truncations = {a: done for a in self.agents}
        obs = self._observe()
        if done:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    # ------------------------------------------------------------------ extras
    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without render_mode='rgb_array'")
            return None
        from main_env.env.mosaic import step_mosaic

        last = self.last_step
        segs = (self.perception.segment(self.last_jobs(), self.world.image, self.sensor_of)
                if last else None)
        return step_mosaic(self.world, last, segs, self.render_caption)

    def last_jobs(self) -> list:
        """The last step's fused job of each drone (``jobs_for``; none before a step)."""
        last = self.last_step
        return [] if last is None else self.jobs_for(last.delivered, last.t_send, last.t)[0]

    def __getstate__(self) -> dict:
        # Caches are pure functions of their keys: a restored env recomputes them.
        state = self.__dict__.copy()
        state["perception"] = state["scorer"] = state["core"] = None  # (rebuilt)
        state["_key_net"] = self.perception.key_net  # the learned key model travels too
        state["world"] = copy.copy(self.world)
        state["world"].frames = None
        return state

    def __setstate__(self, state: dict) -> None:
        key_net = state.pop("_key_net", None)
        self.__dict__.update(state)
        self.perception = perception_for(self.config, self.model, key_net)
        self.perception.store = self.store
        self.scorer = self.make_scorer()
        self.core = SwarmCore([self])
        self.world.fresh_cache()

