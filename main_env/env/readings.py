"""What a step reads of the world and of MAIN: keys, broadcast poses, message sizes,
the segmentations' jobs and scores, and ground-truth coverage, each from the outcome
table where it holds them, else computed live (and BestSubset's hindsight over them).

``SwarmReadings`` is a part of ``SwarmPerceptionEnv`` (``swarm_env.py``): it reads the
environment's ``world``, ``perception``, ``outcomes``, ``config`` and message sizes, and
the step core (``env/step.py``) for the hindsight rewards.
"""

from __future__ import annotations

import numpy as np

from main_env.data.sensors import dirt_estimate, dirty_cells
from main_env.env.comm import needed_reply_bytes, pose_vector
from main_env.env.feedback import job_rows
from main_env.env.perception import Job, sent_messages
from main_env.env.step import Scores, plan, settle
from main_env.models.registration import cell_stride


class SwarmReadings:
    """The environment's readings (see the module docstring)."""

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
        key = self.world.frame_key(drone, self.world.t)
        stride = cell_stride(self.h, self.model.grid)
        if self.world.registered:
            dirty = dirty_cells(self.world.sensor(key, self.world.pose_draw), stride)
        else:
            dirty = dirt_estimate(self.world.image(key), stride)
        return self._reply_bytes(dirty.sum())

    def needs(self, keys: list) -> np.ndarray:
        """bool (N, Hs, Ws): each drone's own estimate of its dirty cells for its frame
        ``keys[d]`` (registered swarms: ``sensors.dirty_cells`` of its sensor record)."""
        stride = cell_stride(self.h, self.model.grid)
        return self._looked_up("needs", (self.world.t,), "the need maps", lambda: np.stack(
            [dirty_cells(self.world.sensor(k, self.world.pose_draw), stride) for k in keys]))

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
        return self.coverage(self.world.t, self.t_send)

    def coverage(self, t: int, t_send: int) -> np.ndarray:
        """float32 (N, N-1): ground-truth coverage of the degraded drones' cells at ``t``
        by each peer's view at ``t_send`` (from the outcome table where it holds it)."""
        return self._looked_up("coverage", (t, t_send), "the coverage",
                               lambda: self.world.coverage(t, t_send))

    def step_feedback(self, delivered: np.ndarray, t_send: int,
                      jobs: list | None = None) -> np.ndarray:
        """float32 (N, N-1, 3): per drone and peer the (used, confirmed, refused) of its
        fused job of the current step (``jobs``: ``jobs_for(delivered, t_send)[0]``, made
        where not given; ``env/feedback.py``), from the outcome table where it holds the
        step, else from MAIN's fusion (the job decoded again where its fusion left the
        cache)."""
        if self.outcomes is not None:
            hit = self.outcomes.step_feedback(self.world, t_send, delivered)
            if hit is not None:
                return hit
        return self.jobs_feedback(self.jobs_for(delivered, t_send)[0] if jobs is None
                                  else jobs)

    def jobs_feedback(self, jobs: list) -> np.ndarray:
        """float32 (len(jobs), N-1, 3): ``step_feedback``'s rows of each job, computed by
        MAIN (a job whose fusion is not cached is decoded)."""
        n, p = self.n, self.perception
        got = [p.job_feedback(j) for j in jobs]
        todo = [j for j, g in zip(jobs, got, strict=True) if g is None and j.messages]
        if todo:
            p.segment(todo, self.world.image, self.sensor_of)
            got = [p.job_feedback(j) if g is None else g for j, g in zip(jobs, got,
                                                                           strict=True)]
        out = np.empty((len(jobs), n - 1, 3), np.float32)
        for i, (job, fb) in enumerate(zip(jobs, got, strict=True)):
            sent = np.zeros(n, bool)
            sent[[m.sender.drone for m in job.messages]] = True
            out[i] = job_rows(fb, n, job.receiver.drone, sent)
        return out

    def step_scores(self, delivered: np.ndarray, t_send: int) -> np.ndarray:
        """float64 (2N, 2): ``scores`` of the current step's own jobs (``jobs_for(delivered,
        t_send)``, fused then local), in one table lookup where the table holds the step
        (the jobs are then never made)."""
        if self.outcomes is not None:
            hit = self.outcomes.step_scores(self.world, t_send, delivered)
            if hit is not None:
                return hit
        return self.scores(sum(self.jobs_for(delivered, t_send), []))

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

    def degraded_mask(self) -> np.ndarray:
        """bool (N,): which drones' cameras are degraded this episode."""
        out = np.zeros(self.n, bool)
        out[list(self.world.degraded)] = True
        return out

    def state(self) -> np.ndarray:
        """uint8 (N, H, W, 4): every drone's camera image at the last step and its
        degradation mask x 255 (the ParallelEnv's global state)."""
        t = self.world.last_t
        out = np.empty((self.n, self.h, self.w, 4), np.uint8)
        for d in range(self.n):
            out[d, ..., :3] = self.world.image(self.world.frame_key(d, t))
            out[d, ..., 3] = self.world.mask(d, t) * 255
        return out
