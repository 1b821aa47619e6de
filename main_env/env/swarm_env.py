"""``swarm_perception_v0``: a PettingZoo ParallelEnv for learning whom to ask.

The environment composes the layers above it: a recorded dataset (``data``), MAIN
(``models``, served cached and batched by ``env.perception``) and the communication model
(``env.comm``). One step is one recorded timestep; every agent chooses which peers to ask
for their feature maps, the granted and delivered maps are fused with MAIN's multi-robot
procedure, and each agent is rewarded by the mIoU of its segmentation.

- Agents: ``drone_0 .. drone_{N-1}`` (N = ``num_drones``: 2..the dataset's drones,
  default all).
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

Config keys: the fields of ``EnvConfig`` (``env/config.py``), whose docstring tables
them with their defaults and meaning (unknown keys raise ConfigError listing them).
"""

from __future__ import annotations

import copy
import warnings
from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from main_env.config import build_config, derive_rng
from main_env.env import memory
from main_env.env.actions import parse_actions, peer_order
from main_env.env.comm import (
    LinkConfig,
    apply_key_codec,
    message_sizes,
    needed_reply_bytes,
    pose_vector,
)
from main_env.env.config import EnvConfig, check, config_keys, open_data, open_model
from main_env.env.infos import PRIVILEGED_FIELDS, agent_infos, reset_info_arrays
from main_env.env.mosaic import LastStep
from main_env.env.observation import (
    action_space,
    budget_level,
    build_observation,
    observation_space,
)
from main_env.env.onboard import open_key_model, perception_for
from main_env.env.perception import Job, PerceptionService, sent_messages
from main_env.env.step import LinkState, Scores, StepRule, plan, settle
from main_env.env.world import World, WorldConfig
from main_env.errors import ActionError, ConfigError
from main_env.models.registration import DEPTH_FACTOR, cell_stride

__all__ = ["SwarmPerceptionEnv", "EnvConfig", "PrivilegedInfoWarning", "config_keys"]


class PrivilegedInfoWarning(UserWarning):
    """An environment was made with ``privileged_infos=True``: ground truth in infos."""


class SwarmPerceptionEnv(ParallelEnv):
    metadata = {"name": "swarm_perception_v0", "render_modes": ["rgb_array"],
                "render_fps": 2, "is_parallelizable": True}

    def __init__(self, **kwargs: Any) -> None:
        super().__init__()
        self.config = cfg = build_config(EnvConfig, kwargs)
        check(cfg)
        if cfg.privileged_infos:
            warnings.warn("privileged_infos=True puts ground truth (the true degraded "
                          "drones, the peers' coverage, the oracle's answer) into every "
                          "agent's infos['privileged']: for analysis only; a policy or "
                          "wrapper that reads it trains on the answer",
                          PrivilegedInfoWarning, stacklevel=2)
        self.dataset = open_data(cfg.data)
        self.model = open_model(cfg.model)
        self.perception = self._perception()
        # The recorded world (episodes, cameras, labels, degradations, ground truth); this
        # class is the task on top: spaces, actions, the link, fusion and rewards.
        self.world = World(self.dataset, WorldConfig(
            cfg.split, cfg.num_drones, cfg.degradation_config(), cfg.degraded_agents,
            cfg.degradation_pool, cfg.degradation_drift, self.model.grid,
            self.model.no_match, int(cfg.cache_mb * 0.25 * 2**20), cfg.sensor_noise(),
            cfg.pose_noise_pool))
        self.link = LinkConfig(codec=cfg.codec, key_codec=cfg.key_codec,
                               bandwidth_budget=cfg.bandwidth_budget,
                               swarm_budget=cfg.swarm_budget, drop_prob=cfg.drop_prob,
                               latency_steps=cfg.latency_steps)
        self.episodes = self.world.episodes
        self.n = self.world.n
        self.possible_agents = [f"drone_{i}" for i in range(self.n)]
        self._peers = {a: peer_order(self.n, i) for i, a in enumerate(self.possible_agents)}
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self.agents: list[str] = []
        self.render_mode = cfg.render_mode
        # Named in render()'s title when set (the environment cannot know who acts on it).
        self.render_caption: str | None = None
        self.h, self.w = self.dataset.height, self.dataset.width
        k = self.model.net.feature_channels
        hs, ws = self.model.grid
        self.key_dim = k * cfg.key_grid * cfg.key_grid
        self.key_source = cfg.key_source
        self.key_model_id = None  # the learned key model's fingerprint
        if cfg.key_source == "learned":
            self._open_key_model(cfg.key_model)
        with torch.no_grad():
            _, skips = self.model.encode(torch.zeros(1, 3, self.h, self.w, dtype=torch.uint8))
        self.sizes = sizes = message_sizes(
            k, (hs, ws), [tuple(i.shape[1:]) for i, _ in skips], self.key_dim, cfg.codec,
            cfg.key_codec, peer_switches=self.model.cfg.switches == "peer",
            registered=cfg.registered, depth_shape=(self.h // DEPTH_FACTOR,
                                                    self.w // DEPTH_FACTOR),
            send=cfg.send, observe_poses=cfg.observe_poses)
        self.message_bytes, self.request_bytes = sizes.feature, sizes.request
        self.key_message_bytes = sizes.key
        keys = (self.n - 1) * self.key_message_bytes
        if cfg.bandwidth_budget is not None and 0 < cfg.bandwidth_budget < keys:
            raise ConfigError(f"bandwidth_budget {cfg.bandwidth_budget} bytes is below the "
                              f"{self.n - 1} keys every agent receives first ({keys} bytes); "
                              f"use 0 for keys only (no features) or at least {keys}")
        self.max_step_bytes = (self.n - 1) * self.message_bytes
        self.rule = StepRule(self.link, self.key_message_bytes, self.request_bytes, cfg)
        self._obs_space = observation_space(self.n, self.h, self.w, self.key_dim,
                                            cfg.observe_poses)
        self._act_space = action_space(self.n, cfg.single_request)
        self.observation_spaces = {a: self._obs_space for a in self.possible_agents}
        self.action_spaces = {a: self._act_space for a in self.possible_agents}
        self.state_space = gymnasium.spaces.Box(0, 255, (self.n, self.h, self.w, 4), np.uint8)
        self.np_random, self._seed = seeding.np_random(None)
        self.last_step: LastStep | None = None  # what render() draws
        self._privileged: dict[str, dict] = {}  # the last step's, for privileged()
        self.store = None
        if cfg.precomputed is not None:
            from main_env.env.precompute import AlignmentStore

            self.store = AlignmentStore(cfg.precomputed, self)
            self.perception.store = self.store
        # Every score a step can need, looked up (env/outcomes.py); misses run live.
        self.outcomes = None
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
        if seed is not None:
            self.np_random, self._seed = seeding.np_random(seed)
        rng = self.np_random
        self.world.start(rng, self.config.max_cycles, self.config.random_start)
        # the link's own state (its drop stream): public so a batched step draws what
        # step() would
        self.link_state = LinkState(derive_rng(int(rng.integers(2**31)), 8))
        self.world.draw_pose(rng)  # registered swarms: the episode's pose draw, drawn last
        self.agents = list(self.possible_agents)
        self.last_step = None
        obs = self._observe()
        return obs, self._infos(reset_info_arrays(self.degraded_mask()))

    def _infos(self, arrays: dict) -> dict:
        """Each agent's infos from the fields' arrays (``env/infos.py``), the privileged
        record kept for ``privileged()`` (and copied in with ``privileged_infos``)."""
        infos = agent_infos(arrays, self.agents)
        self._privileged = agent_infos(arrays, self.agents, PRIVILEGED_FIELDS)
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
        if agent not in self._privileged:
            raise ConfigError(f"no privileged record for {agent!r}: call reset() first, "
                              f"agents are {self.possible_agents}")
        # A copy the caller may change (its arrays copied; the rest are Python scalars):
        # a quarter of a deepcopy's time, for a call evaluations make every agent-step.
        return {k: v.copy() if isinstance(v, np.ndarray) else v
                for k, v in self._privileged[agent].items()}

    def degraded_mask(self) -> np.ndarray:
        """bool (N,): which drones' cameras are degraded this episode."""
        out = np.zeros(self.n, bool)
        out[list(self.world.degraded)] = True
        return out

    # ------------------------------------------------------------------ observation
    def _observe(self) -> dict:
        t = self.world.t
        keys = [self.world.frame_key(d, t) for d in range(self.n)]
        sent, queries = self.descriptors(keys)
        # A peer's key arrives through the key codec (the bytes counted are that codec's).
        heard = apply_key_codec(sent, self.config.key_codec)
        poses = self.broadcast_poses(keys) if self.config.observe_poses else None
        budget = budget_level(self.link.bandwidth_budget, self.max_step_bytes)
        obs = {}
        for i, a in enumerate(self.agents):
            peers = list(self._peers[a])
            obs[a] = build_observation(
                self.world.image(keys[i]), heard[peers], queries[i], budget,
                None if poses is None else poses[i], None if poses is None else poses[peers])
        return obs

    def broadcast_poses(self, keys: list) -> np.ndarray:
        """float32 (N, 12): each drone's pose estimate as it broadcasts it with its key
        (rotation row-major, then position, world frame; fp32 on the wire), for the
        current frames ``keys`` (one per drone)."""
        return np.stack([pose_vector(self.world.pose_estimate(k, self.world.pose_draw))
                         for k in keys])

    def descriptors(self, keys: list) -> tuple[np.ndarray, np.ndarray]:
        """(keys, queries) float32 (N, D) of the current frames ``keys`` (one per drone):
        what each drone broadcasts and what it compares its peers' keys against (its own
        pooled key, or its learned query), from the outcome table where it holds them,
        else from the encoder (cached)."""
        return self._looked_up("keys", (self.world.t,), "the keys", lambda: (
            self.perception.keys(keys, self.world.image, self.config.key_grid)))

    def _looked_up(self, name: str, at: tuple, what: str, live):
        """``OutcomeTable.<name>(world, *at)`` where the table holds it, else ``live()``
        (the miss reported: ``at``'s last timestep is the step's t_send)."""
        if self.outcomes is not None:
            hit = getattr(self.outcomes, name)(self.world, *at)
            if hit is not None:
                return hit
            self.outcomes.report_miss(self.outcomes.step_reason(self.world, at[-1])
                                      or f"{what} at t={self.world.t} are not in it")
        return live()

    # ------------------------------------------------------------------ step
    def _parse_actions(self, actions: dict) -> np.ndarray:
        return parse_actions(actions, self.agents, self.possible_agents, self._peers,
                             self.config.single_request)

    def step(self, actions: dict):
        if not self.agents:
            raise ActionError("the episode is over: call reset() before step()")
        req = self._parse_actions(actions)  # validated before any state changes
        t, t_send, n = self.world.t, self.t_send, self.n
        p = plan(req[None], self._copies(self.pair_bytes(req, t_send), 1), self.rule,
                 [self.link_state])
        jobs, local_jobs = self.jobs_for(p.delivered[0], t_send)
        scores = self.scores(jobs + local_jobs)[None]  # (1, 2N, 2): frame, region mIoU
        res = settle(p, Scores.of(scores[:, :n]), Scores.of(scores[:, n:]), self.rule)
        arrays = res.info_arrays(self.degraded_mask()[None],
                                 self.coverage(t, t_send)[None], [t])
        infos = self._infos({k: v[0] for k, v in arrays.items()})
        rewards = {a: float(res.reward[0, i]) for i, a in enumerate(self.agents)}
        self.last_step = LastStep(t, jobs, p.delivered[0], res.fused.region[0],
                                  res.local.region[0], res.nbytes.received[0],
                                  int(res.nbytes.total[0]))
        done = self.world.advance()  # at the end, the cursor stays on the last frame
        terminations = {a: False for a in self.agents}
        truncations = {a: done for a in self.agents}
        obs = self._observe()
        if done:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    @staticmethod
    def _copies(sizes, copies: int):
        """``pair_bytes``'s sizes for ``copies`` copies of one swarm's step."""
        return sizes if np.ndim(sizes) == 0 else np.broadcast_to(sizes, (copies,) +
                                                                 np.shape(sizes))

    def pair_bytes(self, req: np.ndarray, t_send: int):
        """Each message's bytes: ``message_bytes`` for every pair, or with
        ``send="needed"`` int64 (N, N) per (receiver, sender) reply at this step, computed
        for the requested pairs (the rest are never charged): the cells the sender's warp
        fills among those the receiver asks for (from the outcome table where it holds
        them)."""
        if self.config.send != "needed":
            return self.message_bytes
        n = self.n

        def live() -> np.ndarray:
            cells = np.zeros((n, n), np.int64)
            pairs = [(a, b) for a in range(n) for b in range(n) if a != b and req[a, b]]
            if pairs:
                own, sent = self.messages(t_send)
                got = self.perception.sent_cells([(own[a], sent[b]) for a, b in pairs],
                                                 self.sensor_of)
                for (a, b), c in zip(pairs, got, strict=True):
                    cells[a, b] = c
            return cells

        cells = self._looked_up("cells", (self.world.t, t_send),
                                "the cells of needed replies", live)
        size = np.vectorize(self._reply_bytes)(cells)
        return np.where(np.eye(n, dtype=bool), 0, size).astype(np.int64)

    def _reply_bytes(self, cells) -> int:
        """A ``send="needed"`` reply of ``cells`` cells in this swarm's codec."""
        return needed_reply_bytes(int(cells), self.model.net.feature_channels,
                                  self.config.codec, self.sizes.switch_bits)

    def largest_reply_bytes(self, drone: int) -> int:
        """The most bytes one granted request of ``drone`` can bring back this step, as
        the drone itself can know it: with ``send="all"`` a whole feature message; with
        ``send="needed"`` a reply filling every cell its request asks for (its own dirt
        estimate), whatever the sender's warp then fills (never more)."""
        if self.config.send != "needed":
            return int(self.message_bytes)
        from main_env.data.sensors import dirt_estimate

        image = self.world.image(self.world.frame_key(drone, self.world.t))
        return self._reply_bytes(dirt_estimate(image, cell_stride(self.h, self.model.grid))
                                 .sum())

    def messages(self, t_send: int) -> tuple[list, list]:
        """(every drone's frame key now, every drone's Message from ``t_send``)."""
        own = [self.world.frame_key(d, self.world.t) for d in range(self.n)]
        return own, sent_messages(self.world, self.config, t_send)

    @property
    def t_send(self) -> int:
        """The timestep whose features arrive this step (``latency_steps`` back, never
        before the window's start)."""
        return max(self.world.t0, self.world.t - self.config.latency_steps)

    def jobs_for(self, delivered: np.ndarray, t_send: int) -> tuple[list, list]:
        """The segmentations a step with ``delivered`` bool (N, N) (row: receiver) and
        features from ``t_send`` needs: (fused jobs, local-only jobs), one per drone."""
        n = self.n
        own, sent = self.messages(t_send)
        jobs = [Job(own[a], tuple(sent[b] for b in range(n) if delivered[a, b]))
                for a in range(n)]
        return jobs, [Job(own[a], ()) for a in range(n)]

    def subset_rewards(self, agents: list[str], subsets: list[tuple[int, ...]]) -> dict:
        """Per agent, float64 (len(subsets),): the reward this step would give the agent if
        it requested exactly each subset of peer positions (in its peer order), with the
        budget and this step's link draws; nothing changes. BestSubset's search: every
        subset's segmentation is decoded, in one batch."""
        n, t_send, m = self.n, self.t_send, len(subsets)
        jobs, local, plans = [], [], []
        for a in agents:
            i, peers = self._index[a], self._peers[a]
            req = np.zeros((m, n, n), bool)
            for s, sub in enumerate(subsets):
                req[s, i, [peers[k] for k in sub]] = True
            # every subset against the same link draws (forks of the link's state)
            p = plan(req, self._copies(self.pair_bytes(req.any(0), t_send), m), self.rule,
                     [self.link_state.fork() for _ in range(m)])
            for s in range(m):
                fused, own = self.jobs_for(p.delivered[s], t_send)
                jobs.append(fused[i])
            local.append(own[i])
            plans.append((i, p))
        scores = self.scores(jobs + local)
        out = {}
        for k, (a, (i, p)) in enumerate(zip(agents, plans, strict=True)):
            fused, base = np.full((m, n, 2), np.nan), np.full((m, n, 2), np.nan)
            fused[:, i] = scores[k * m:(k + 1) * m]
            base[:, i] = scores[len(jobs) + k]
            res = settle(p, Scores.of(fused), Scores.of(base), self.rule, team=False)
            out[a] = res.reward[:, i]
        return out

    def peer_coverage(self) -> np.ndarray:
        """float32 (N, N-1): for the current timestep, the share of each degraded agent's
        degraded cells each peer's view covers (ground truth; zeros for clean agents). The
        privileged signal the Oracle policy uses; the agents' observations never hold it."""
        return self.coverage(self.world.t, self.t_send)

    def coverage(self, t: int, t_send: int) -> np.ndarray:
        """float32 (N, N-1): ground-truth coverage of the degraded drones' cells at ``t``
        by each peer's view at ``t_send`` (from the outcome table where it holds it)."""
        return self._looked_up("coverage", (t, t_send), "the coverage",
                               lambda: self.world.coverage(t, t_send))

    def scores(self, jobs: list) -> np.ndarray:
        """float64 (len(jobs), 2): frame and reward-region mIoU of each job's
        segmentation, from the outcome table where it holds the job, else from MAIN."""
        if self.outcomes is not None:
            return self.outcomes.scores(jobs, self.world, self.score_jobs)
        return self.score_jobs(jobs)

    def score_jobs(self, jobs: list) -> np.ndarray:
        """float64 (len(jobs), 2): mIoU over the frame and over the reward region of each
        job's segmentation, computed by MAIN (never from an outcome table); cached per
        job, so a warm step decodes nothing."""
        return self.world.scores(jobs, lambda todo: self.perception.segment(
            todo, self.world.image, self.sensor_of))

    @property
    def sensor_of(self):
        """``World.sensor`` in a registered swarm (what aligns its messages), else None."""
        return self.world.sensor if self.world.registered else None

    # ------------------------------------------------------------------ extras
    def state(self) -> np.ndarray:
        t = self.world.last_t
        out = np.empty((self.n, self.h, self.w, 4), np.uint8)
        for d in range(self.n):
            out[d, ..., :3] = self.world.image(self.world.frame_key(d, t))
            out[d, ..., 3] = self.world.mask(d, t) * 255
        return out

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without render_mode='rgb_array'")
            return None
        from main_env.env.mosaic import step_mosaic

        last = self.last_step
        segs = (self.perception.segment(last.jobs, self.world.image, self.sensor_of)
                if last else None)
        return step_mosaic(self.world, last, segs, self.render_caption)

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

