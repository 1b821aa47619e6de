"""One swarm of the environment: its state from step to step and what a step reads of the
world and of MAIN.

``SwarmCopy(**config)`` opens what every copy of one configuration shares (the checked
``EnvConfig``, the dataset, MAIN and its perception service, the message sizes and the
step rule, the spaces, the alignment store and the outcome table); ``SwarmCopy(
shared=first)`` is another copy on the same, its frames cache included. Each copy has
its own world (episode cursor, degradations, pose draw), link state, feedback and random
stream, and reads through them: the keys and broadcast poses, the message sizes, the
segmentations' jobs and scores, ground-truth coverage (from the outcome table where it
holds them, else live), and BestSubset's hindsight over them.

The ParallelEnv is a ``SwarmCopy`` with PettingZoo's API (``swarm_env.py``);
``BatchedSwarm`` steps many copies at once (``batched.py``).
"""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium
import numpy as np
from gymnasium.utils import seeding

from main_env.config import build_config, derive_rng
from main_env.data.sensors import dirt_estimate, dirty_cells
from main_env.env.actions import peer_order
from main_env.env.comm import needed_reply_bytes, pose_vector
from main_env.env.config import EnvConfig, check, check_budget, open_data, open_model
from main_env.env.feedback import initial_feedback
from main_env.env.infos import PRIVILEGED_WARNING, PrivilegedInfoWarning
from main_env.env.observation import action_space, observation_space
from main_env.env.onboard import open_key_model, open_need_map, perception_for, swarm_sizes
from main_env.env.perception import Job, sent_messages
from main_env.env.scenarios import apply_scenario
from main_env.env.scorer import LiveScorer, TableScorer
from main_env.env.step import LinkState, Scores, StepRule, plan, settle
from main_env.env.world import World
from main_env.errors import ConfigError
from main_env.models.registration import cell_stride


class SwarmCopy:
    """One copy of a swarm (see the module docstring)."""

    def __init__(self, shared: SwarmCopy | None = None, **kwargs: Any) -> None:
        if shared is None:
            self._open(kwargs)
        elif kwargs:
            raise ConfigError(f"a copy on another's setup takes no config of its own, got "
                              f"{sorted(kwargs)}")
        else:
            self._share(shared)
        self.np_random, self._seed = seeding.np_random(None)
        self.link_state: LinkState | None = None  # made at each episode's start
        self.feedback = initial_feedback((self.n,), self.n)  # nothing learned yet
        self.render_mode = None  # a copy draws nothing (the ParallelEnv renders its own)

    def _open(self, kwargs: dict) -> None:
        """Open the configuration's shared resources, and this copy's world on them."""
        self.config = cfg = build_config(EnvConfig, apply_scenario(kwargs))
        check(cfg)
        if cfg.privileged_infos:
            warnings.warn(PRIVILEGED_WARNING, PrivilegedInfoWarning, stacklevel=4)
        self.dataset = open_data(cfg.data)
        self.model = open_model(cfg.model)
        self.perception = perception_for(cfg, self.model, None)
        # The recorded world (episodes, cameras, labels, degradations, ground truth); the
        # rest is the task on top: spaces, the link, fusion and rewards.
        self.world = World(self.dataset, cfg.world_config(self.model))
        if cfg.need_map is not None:
            self.world.need_map = open_need_map(cfg.need_map, self.dataset.height,
                                                self.dataset.width)
        self.link = cfg.link_config()
        self.n = self.world.n
        self.possible_agents = [f"drone_{i}" for i in range(self.n)]
        self._peers = {a: peer_order(self.n, i) for i, a in enumerate(self.possible_agents)}
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self.h, self.w = self.dataset.height, self.dataset.width
        self.key_dim = self.model.net.feature_channels * cfg.key_grid * cfg.key_grid
        self.key_source, self.key_model_id = cfg.key_source, None  # (learned: its digest)
        if cfg.key_source == "learned":
            net, self.key_model_id = open_key_model(cfg.key_model, self.model)
            self.perception.key_net = net
            self.key_dim = net.cfg.key_dim
        self.sizes = swarm_sizes(cfg, self.model, self.h, self.w, self.key_dim)
        self.message_bytes, self.request_bytes = self.sizes.feature, self.sizes.request
        self.key_message_bytes = self.sizes.key
        check_budget(cfg, self.n, self.key_message_bytes)
        self.max_step_bytes = (self.n - 1) * self.message_bytes
        self.rule = StepRule(self.link, self.key_message_bytes, self.request_bytes, cfg)
        self._obs_space = observation_space(self.n, self.h, self.w, self.key_dim,
                                            cfg.observe_poses, cfg.observe_feedback,
                                            self.model.grid if cfg.need_map else None)
        self._act_space = action_space(self.n, cfg.single_request)
        self.state_space = gymnasium.spaces.Box(0, 255, (self.n, self.h, self.w, 4),
                                                np.uint8)
        self._open_tables()

    #: What a copy shares with the copy it is made on (everything but its world's state,
    #: its link, feedback and random stream).
    SHARED = ("config", "dataset", "model", "perception", "link", "n", "possible_agents",
              "_peers", "_index", "h", "w", "key_dim", "key_source", "key_model_id",
              "sizes", "message_bytes", "request_bytes", "key_message_bytes",
              "max_step_bytes", "rule", "_obs_space", "_act_space", "state_space", "store",
              "outcomes", "scorer")

    def _share(self, other: SwarmCopy) -> None:
        for name in self.SHARED:
            setattr(self, name, getattr(other, name))
        self.world = World(self.dataset, self.config.world_config(self.model),
                           frames=other.world.frames)  # recorded frames: read once for all
        self.world.need_map = other.world.need_map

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
        self.scorer = self.make_scorer()

    def make_scorer(self):
        """The scorer of this setup (``env/scorer.py``): live MAIN, with the outcome
        table in front of it where the config names one."""
        live = LiveScorer(self.perception)
        return live if self.outcomes is None else TableScorer(self.outcomes, live)

    @property
    def episodes(self) -> list:
        """The episodes of the config's split."""
        return self.world.episodes

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> gymnasium.spaces.Space:
        return self._obs_space

    def action_space(self, agent: str) -> gymnasium.spaces.Space:
        return self._act_space

    @property
    def observation_spaces(self) -> dict:
        return {a: self._obs_space for a in self.possible_agents}

    @property
    def action_spaces(self) -> dict:
        return {a: self._act_space for a in self.possible_agents}

    def peer_order(self, agent: str) -> list[int]:
        """Drone indices the agent's action bits refer to, in order."""
        return list(self._peers[agent])

    # ------------------------------------------------------------------ episode
    def start(self, seed: int | None = None) -> None:
        """A new episode: its window, degradations, link state and pose draw, drawn from
        the seed's stream (None: it goes on); the feedback starts empty."""
        if seed is not None:
            self.np_random, self._seed = seeding.np_random(seed)
        rng = self.np_random
        self.world.start(rng, self.config.max_cycles, self.config.random_start)
        # the link's own state (its drop stream), drawn from the episode's stream
        self.link_state = LinkState(derive_rng(int(rng.integers(2**31)), 8),
                                    self.link.model.begin(self.n))
        self.world.draw_pose(rng)  # registered swarms: the episode's pose draw, drawn last
        self.feedback = initial_feedback((self.n,), self.n)

    def close(self) -> None:
        """Close the dataset (every copy on this one's setup shares it)."""
        self.dataset.close()

    # ------------------------------------------------------------------ readings
    @staticmethod
    def _copies(sizes, copies: int):
        """``pair_bytes``'s sizes for ``copies`` copies of one swarm's step."""
        return sizes if np.ndim(sizes) == 0 else np.broadcast_to(sizes, (copies,) +
                                                                 np.shape(sizes))

    def positions(self, copies: int) -> np.ndarray | None:
        """float64 (copies, N, 3): the drones' true positions at the current step for
        ``copies`` plans of it, where the link model reads them (else None)."""
        if not self.link.model.needs_positions:
            return None
        return np.broadcast_to(self.world.positions(self.world.t), (copies, self.n, 3))

    def broadcast_poses(self, keys: list) -> np.ndarray:
        """float32 (N, 12): each drone's pose estimate as it broadcasts it with its key
        (rotation row-major, then position, world frame; fp32 on the wire), for the
        current frames ``keys`` (one per drone)."""
        return np.stack([pose_vector(self.world.pose_estimate(k, self.world.pose_draw))
                         for k in keys])

    def frame_keys_now(self) -> list:
        """Every drone's frame key at the current step (what its camera shows now)."""
        t = self.world.t
        return [self.world.frame_key(d, t) for d in range(self.n)]

    def descriptors(self) -> tuple[np.ndarray, np.ndarray]:
        """(keys, queries) float32 (N, D) of the current frames: what each drone
        broadcasts and what it compares its peers' keys against (its own pooled key, or
        its learned query), through the scorer (the outcome table where it holds them,
        else the encoder, cached)."""
        keys, queries = self.scorer.keys([self])
        return keys[0], queries[0]

    def pair_bytes(self, req: np.ndarray, t_send: int):
        """Each message's bytes this step (features from ``t_send``, this copy's own):
        ``message_bytes`` for every pair, or with ``send="needed"`` int64 (N, N) per
        (receiver, sender) reply, for the requested pairs (the rest are never charged):
        the cells the sender's warp fills among those the receiver asks for."""
        if self.config.send != "needed":
            return self.message_bytes
        return self.reply_sizes(self.scorer.cells([self], np.asarray(req, bool)[None]))[0]

    def reply_sizes(self, cells: np.ndarray) -> np.ndarray:
        """int64 (..., N, N): the bytes of ``send="needed"`` replies of ``cells`` cells
        (0 on the diagonal: nobody asks itself)."""
        size = np.vectorize(self._reply_bytes, otypes=[np.int64])(cells)
        return np.where(np.eye(self.n, dtype=bool), 0, size).astype(np.int64)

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
        key = self.world.frame_key(drone, self.world.t)
        stride = cell_stride(self.h, self.model.grid)
        if self.world.registered:
            dirty = dirty_cells(self.world.sensor(key, self.world.pose_draw), stride)
        else:
            dirty = dirt_estimate(self.world.image(key), stride)
        return self._reply_bytes(dirty.sum())

    def needs(self) -> np.ndarray:
        """bool (N, Hs, Ws): each drone's own estimate of its dirty cells now (registered
        swarms: ``sensors.dirty_cells`` of its sensor record), through the scorer."""
        return self.scorer.needs([self])[0]

    def messages(self, t_send: int, t: int | None = None) -> tuple[list, list]:
        """(every drone's frame key at ``t`` (default now), every drone's Message from
        ``t_send``)."""
        t = self.world.t if t is None else t
        own = [self.world.frame_key(d, t) for d in range(self.n)]
        return own, sent_messages(self.world, self.config, t_send)

    @property
    def t_send(self) -> int:
        """The timestep whose features arrive this step (``latency_steps`` back, never
        before the window's start)."""
        return max(self.world.t0, self.world.t - self.config.latency_steps)

    def jobs_for(self, delivered: np.ndarray, t_send: int,
                 t: int | None = None) -> tuple[list, list]:
        """The segmentations a step at ``t`` (default now) with ``delivered`` bool (N, N)
        (row: receiver) and features from ``t_send`` needs: (fused jobs, local-only jobs),
        one per drone."""
        n = self.n
        own, sent = self.messages(t_send, t)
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
                     [self.link_state.fork() for _ in range(m)], self.positions(m))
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

    def allocation_rewards(self, requests: np.ndarray) -> np.ndarray:
        """float64 (M, N): every agent's reward this step if the swarm made each of the
        ``requests`` bool (M, N, N) at once, with the budget and this step's link draws
        (forks of the link's state); nothing changes. The joint hindsight search under a
        swarm budget (``BestJoint``), where one drone's requests change another's."""
        n, t_send, m = self.n, self.t_send, len(requests)
        req = np.asarray(requests, bool)
        p = plan(req, self._copies(self.pair_bytes(req.any(0), t_send), m), self.rule,
                 [self.link_state.fork() for _ in range(m)], self.positions(m))
        jobs, local = [], None
        for s in range(m):
            fused, local = self.jobs_for(p.delivered[s], t_send)
            jobs += fused
        scores = self.scores(jobs + local)
        fused = scores[:m * n].reshape(m, n, 2)
        base = np.broadcast_to(scores[m * n:], (m, n, 2))
        return settle(p, Scores.of(fused), Scores.of(base), self.rule, team=False).reward

    def peer_coverage(self) -> np.ndarray:
        """float32 (N, N-1): for the current timestep, the share of each degraded agent's
        degraded cells each peer's view covers (ground truth; zeros for clean agents). The
        privileged signal the Oracle policy uses; the agents' observations never hold it."""
        return self.scorer.coverage([self])[0]

    def jobs_feedback(self, jobs: list) -> np.ndarray:
        """float32 (len(jobs), N-1, 3): per fused job and peer the (used, confirmed,
        refused) of its reply (``env/feedback.py``), computed by MAIN."""
        return self.scorer.live.jobs_feedback(self, jobs)

    def scores(self, jobs: list) -> np.ndarray:
        """float64 (len(jobs), 2): frame and reward-region mIoU of each job's
        segmentation, from the outcome table where it holds the job, else from MAIN."""
        return self.scorer.scores([(self, j) for j in jobs])

    def score_jobs(self, jobs: list) -> np.ndarray:
        """float64 (len(jobs), 2): mIoU over the frame and over the reward region of each
        job's segmentation, computed by MAIN (never from an outcome table); cached per
        job, so a warm step decodes nothing."""
        return self.scorer.live.job_scores(self, jobs)

    @property
    def sensor_of(self):
        """``World.sensor`` in a registered swarm (what aligns its messages), else None."""
        return self.world.sensor if self.world.registered else None

    def degraded_mask(self) -> np.ndarray:
        """bool (N,): which drones' cameras are degraded this episode (a fresh array)."""
        return self.world.degraded_mask().copy()

    def state(self) -> np.ndarray:
        """uint8 (N, H, W, 4): every drone's camera image at the last step and its
        degradation mask x 255 (the ParallelEnv's global state)."""
        t = self.world.last_t
        out = np.empty((self.n, self.h, self.w, 4), np.uint8)
        for d in range(self.n):
            out[d, ..., :3] = self.world.image(self.world.frame_key(d, t))
            out[d, ..., 3] = self.world.mask(d, t) * 255
        return out
