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
import warnings
from typing import Any

import gymnasium
import numpy as np
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from main_env.config import build_config, derive_rng
from main_env.env import memory
from main_env.env.actions import parse_actions, peer_order
from main_env.env.comm import apply_key_codec
from main_env.env.config import (
    EnvConfig,
    check,
    check_budget,
    config_keys,
    open_data,
    open_model,
)
from main_env.env.feedback import feedback_arrays, initial_feedback
from main_env.env.infos import (
    PRIVILEGED_FIELDS,
    PRIVILEGED_WARNING,
    PrivilegedInfoWarning,
    agent_infos,
    reset_info_arrays,
)
from main_env.env.mosaic import LastStep
from main_env.env.observation import (
    action_space,
    budget_level,
    build_observation,
    observation_space,
)
from main_env.env.onboard import open_key_model, open_need_map, perception_for, swarm_sizes
from main_env.env.perception import PerceptionService
from main_env.env.readings import SwarmReadings
from main_env.env.scenarios import apply_scenario
from main_env.env.step import LinkState, Scores, StepRule, plan, settle
from main_env.env.world import World
from main_env.errors import ActionError, ConfigError

__all__ = ["SwarmPerceptionEnv", "EnvConfig", "PrivilegedInfoWarning", "config_keys"]


class SwarmPerceptionEnv(SwarmReadings, ParallelEnv):
    metadata = {"name": "swarm_perception_v0", "render_modes": ["rgb_array"],
                "render_fps": 2, "is_parallelizable": True}

    def __init__(self, **kwargs: Any) -> None:
        super().__init__()
        self.config = cfg = build_config(EnvConfig, apply_scenario(kwargs))
        check(cfg)
        if cfg.privileged_infos:
            warnings.warn(PRIVILEGED_WARNING, PrivilegedInfoWarning, stacklevel=2)
        self.dataset = open_data(cfg.data)
        self.model = open_model(cfg.model)
        self.perception = self._perception()
        # The recorded world (episodes, cameras, labels, degradations, ground truth); this
        # class is the task on top: spaces, actions, the link, fusion and rewards.
        self.world = World(self.dataset, cfg.world_config(self.model))
        if cfg.need_map is not None:
            self.world.need_map = open_need_map(cfg.need_map, self.dataset.height,
                                                self.dataset.width)
        self.link = cfg.link_config()
        self.episodes, self.n = self.world.episodes, self.world.n
        self.possible_agents = [f"drone_{i}" for i in range(self.n)]
        self._peers = {a: peer_order(self.n, i) for i, a in enumerate(self.possible_agents)}
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self.agents: list[str] = []
        self.render_mode = cfg.render_mode
        # Named in render()'s title when set (the environment cannot know who acts on it).
        self.render_caption: str | None = None
        self.h, self.w = self.dataset.height, self.dataset.width
        self.key_dim = self.model.net.feature_channels * cfg.key_grid * cfg.key_grid
        self.key_source, self.key_model_id = cfg.key_source, None  # (learned: its digest)
        if cfg.key_source == "learned":
            self._open_key_model(cfg.key_model)
        self.sizes = swarm_sizes(cfg, self.model, self.h, self.w, self.key_dim)
        self.message_bytes, self.request_bytes = self.sizes.feature, self.sizes.request
        self.key_message_bytes = self.sizes.key
        check_budget(cfg, self.n, self.key_message_bytes)
        self.max_step_bytes = (self.n - 1) * self.message_bytes
        self.rule = StepRule(self.link, self.key_message_bytes, self.request_bytes, cfg)
        self._make_spaces()
        self.np_random, self._seed = seeding.np_random(None)
        self.last_step: LastStep | None = None  # what render() draws
        self._privileged: tuple = ({}, {})  # the last step's, for privileged()
        self._open_tables()

    def _make_spaces(self) -> None:
        cfg = self.config
        self._obs_space = observation_space(self.n, self.h, self.w, self.key_dim,
                                            cfg.observe_poses, cfg.observe_feedback,
                                            self.model.grid if cfg.need_map else None)
        self._act_space = action_space(self.n, cfg.single_request)
        self.observation_spaces = {a: self._obs_space for a in self.possible_agents}
        self.action_spaces = {a: self._act_space for a in self.possible_agents}
        self.state_space = gymnasium.spaces.Box(0, 255, (self.n, self.h, self.w, 4), np.uint8)

    def _open_tables(self) -> None:
        """The config's alignment store and outcome table (every score a step can need,
        looked up: env/outcomes.py; misses run live), where it names them."""
        cfg = self.config
        self.store = self.outcomes = None
        if cfg.precomputed is not None:
            from main_env.env.precompute import AlignmentStore

            self.store = AlignmentStore(cfg.precomputed, self)
            self.perception.store = self.store
        if cfg.outcomes is not None:
            from main_env.env.outcomes import OutcomeTable

            self.outcomes = OutcomeTable(cfg.outcomes, self)

    def _perception(self, key_net=None) -> PerceptionService:
        return perception_for(self.config, self.model, key_net)

    def _open_key_model(self, stem) -> None:
        """Load the learned keys (refused if trained for another MAIN or feature width)."""
        net, self.key_model_id = open_key_model(stem, self.model)
        self.perception.key_net = net
        self.key_dim = net.cfg.key_dim

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> gymnasium.spaces.Space:
        return self._obs_space

    def action_space(self, agent: str) -> gymnasium.spaces.Space:
        return self._act_space

    def peer_order(self, agent: str) -> list[int]:
        """Drone indices the agent's action bits refer to, in order."""
        return list(self._peers[agent])

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int | None = None, options: dict | None = None):
        memory.trim()  # hand the last episode's freed tensors back (bounded RSS)
        self.start(seed)
        return self._observe(), self._infos(reset_info_arrays(self.degraded_mask()))

    def start(self, seed: int | None = None) -> None:
        """``reset``'s new episode without its observation and infos (``BatchedSwarm``
        builds those for every copy at once): the episode, its window, degradations,
        link state and pose draw, drawn from the seed's stream (None: it goes on)."""
        if seed is not None:
            self.np_random, self._seed = seeding.np_random(seed)
        rng = self.np_random
        self.world.start(rng, self.config.max_cycles, self.config.random_start)
        # the link's own state (its drop stream): public so a batched step draws what
        # step() would
        self.link_state = LinkState(derive_rng(int(rng.integers(2**31)), 8),
                                    self.link.model.begin(self.n))
        self.world.draw_pose(rng)  # registered swarms: the episode's pose draw, drawn last
        self.feedback = initial_feedback((self.n,), self.n)  # nothing learned yet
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
        t = self.world.t
        keys = [self.world.frame_key(d, t) for d in range(self.n)]
        sent, queries = self.descriptors(keys)
        # A peer's key arrives through the key codec (the bytes counted are that codec's).
        heard = apply_key_codec(sent, self.config.key_codec)
        poses = self.broadcast_poses(keys) if self.config.observe_poses else None
        budget = budget_level(self.link.bandwidth_budget, self.max_step_bytes)
        own = [self._index[a] for a in self.agents]  # each agent's rows of fresh arrays
        peers = np.array([self._peers[a] for a in self.agents], np.int64).reshape(len(own), -1)
        batch = build_observation(
            self.world.images(t, own), heard[peers],
            np.array(queries[own], np.float32), budget,
            None if poses is None else poses[own], None if poses is None else poses[peers],
            copy=False, feedback=self.feedback[own] if self.config.observe_feedback
            else None, need=self.needs(keys)[own] if self.config.need_map else None)
        return {a: {k: v[j] for k, v in batch.items()} for j, a in enumerate(self.agents)}

    # ------------------------------------------------------------------ step
    def step(self, actions: dict):
        if not self.agents:
            raise ActionError("the episode is over: call reset() before step()")
        # validated before any state changes
        req = parse_actions(actions, self.agents, self.possible_agents, self._peers,
                            self.config.single_request)
        t, t_send, n = self.world.t, self.t_send, self.n
        p = plan(req[None], self._copies(self.pair_bytes(req, t_send), 1), self.rule,
                 [self.link_state], self.positions(1))
        scores = self.step_scores(p.delivered[0], t_send)[None]
        if self.config.observe_feedback:
            self.feedback = feedback_arrays(
                p.requests, p.delivered, p.sizes, self.message_bytes,
                self.step_feedback(p.delivered[0], t_send)[None])[0]
        res = settle(p, Scores.of(scores[:, :n]), Scores.of(scores[:, n:]), self.rule)
        arrays = res.info_arrays(self.degraded_mask()[None],
                                 self.coverage(t, t_send)[None], [t])
        infos = self._infos({k: v[0] for k, v in arrays.items()})
        rewards = {a: float(res.reward[0, i]) for i, a in enumerate(self.agents)}
        self.last_step = LastStep(t, t_send, p.delivered[0], res.fused.region[0],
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

    def close(self) -> None:
        self.dataset.close()

    def __getstate__(self) -> dict:
        # Caches are pure functions of their keys: a restored env recomputes them.
        state = self.__dict__.copy()
        state["perception"] = None
        state["_key_net"] = self.perception.key_net  # the learned key model travels too
        state["world"] = copy.copy(self.world)
        state["world"].frames = None
        return state

    def __setstate__(self, state: dict) -> None:
        key_net = state.pop("_key_net", None)
        self.__dict__.update(state)
        self.perception = self._perception(key_net)
        self.perception.store = self.store
        self.world.fresh_cache()

