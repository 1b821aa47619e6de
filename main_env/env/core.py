"""The batched core: a step of C swarm copies at once, through the step rules.

``SwarmCore(copies)`` steps a list of ``SwarmCopy`` objects on one setup (the
ParallelEnv is the core at one copy, ``BatchedSwarm`` the core at C) and writes, once:

- the observation builder (``observe``): every copy's cameras gathered in one array,
  the keys and need maps from the scorer for all copies at once, the broadcast poses and
  feedback; arrays (C, N, ...);
- the step (``step``): the message sizes, ``step.plan`` over every copy's link state,
  the scorer's scores and feedback for every copy's delivered subsets, each copy's new
  feedback, ``step.settle``, and every info field (``env/infos.py``), arrays (C, N, ...);
- the infos at reset (``reset_arrays``);
- ``settle``, the step's rules and infos from scores, which the swarm runtime's scorer
  (``deploy/scorer.py``) applies to a flown step's observed plan and published outputs.

The scorer (``env/scorer.py``) is live MAIN or an outcome table in front of it; the core
never asks which.
"""

from __future__ import annotations

import numpy as np

from main_env.env.actions import peer_table
from main_env.env.comm import apply_key_codec
from main_env.env.feedback import feedback_arrays
from main_env.env.infos import reset_info_arrays
from main_env.env.observation import budget_level, build_observation
from main_env.env.step import Plan, Scores, StepResult, plan, settle


class SwarmCore:
    """C copies of one swarm stepped together (see the module docstring)."""

    def __init__(self, copies: list) -> None:
        self.copies = copies
        first = copies[0]
        self.n, self.config, self.scorer = first.n, first.config, first.scorer
        self.rule, self.link = first.rule, first.link
        self.message_bytes = first.message_bytes
        self._peers = peer_table(self.n)
        self._budget = budget_level(first.link.bandwidth_budget, first.max_step_bytes)
        self._drones = list(range(self.n))
        self._where = None  # where the last observation found the copies (``observe``)

    def _of(self, which) -> list:
        return self.copies if which is None else [self.copies[k] for k in which]

    # ------------------------------------------------------------------ observation
    def observe(self, which=None) -> dict[str, np.ndarray]:
        """Every agent's observation of the copies ``which`` (default all), arrays
        (B, N, ...) in the observation space's dtypes, fresh."""
        copies, cfg = self._of(which), self.config
        first = copies[0]
        image = np.empty((len(copies), self.n, first.h, first.w, 3), np.uint8)
        for c, cp in enumerate(copies):
            cp.world.images(cp.world.t, self._drones, out=image[c])
        # one lookup of where the copies are for this observation and the step after it
        # (nothing moves the worlds between the two); observing some copies alone (an
        # autoreset's) leaves the next step to locate them all again
        where = self.scorer.locate(copies)
        self._where = where if which is None else None
        sent, queries = self.scorer.keys(copies, where)
        # a peer's key arrives through the key codec (the bytes counted are that codec's)
        heard = apply_key_codec(sent, cfg.key_codec)
        poses = None
        if cfg.observe_poses:
            poses = np.stack([cp.broadcast_poses(cp.frame_keys_now()) for cp in copies])
        return build_observation(
            image, heard[:, self._peers], queries, self._budget, poses,
            None if poses is None else poses[:, self._peers], copy=False,
            feedback=np.stack([cp.feedback for cp in copies]) if cfg.observe_feedback
            else None, need=self.scorer.needs(copies, where) if cfg.need_map else None)

    # ------------------------------------------------------------------ step
    def plan(self, requests: np.ndarray, where=None) -> Plan:
        """``step.plan`` for every copy's ``requests`` bool (C, N, N): its messages'
        sizes (``send="needed"``: each requested reply's cells, from the scorer), its
        link state and, for a link model that reads them, the drones' positions."""
        copies = self.copies
        sizes = self.message_bytes
        if self.config.send == "needed":
            sizes = copies[0].reply_sizes(self.scorer.cells(copies, requests, where))
        positions = None
        if self.link.model.needs_positions:
            positions = np.stack([cp.world.positions(cp.world.t) for cp in copies])
        return plan(requests, sizes, self.rule, [cp.link_state for cp in copies],
                    positions)

    def step(self, requests: np.ndarray) -> tuple[StepResult, dict, bool]:
        """(the step core's result, every info field as arrays (C, N, ...), whether an
        outcome table answered every copy) of ``requests`` bool (C, N, N), checked; each
        copy's feedback is its step's where the config observes it. The copies' worlds
        are not advanced."""
        copies, n = self.copies, self.n
        where, self._where = self._where or self.scorer.locate(copies), None
        p = self.plan(requests, where)
        feedback = bool(self.config.observe_feedback)
        scores, fusion, looked_up = self.scorer.step(copies, p.delivered, feedback, where)
        if feedback:
            got = feedback_arrays(p.requests, p.delivered, p.sizes, self.message_bytes,
                                  fusion)
            for cp, f in zip(copies, got, strict=True):
                cp.feedback = f
        res, arrays = self.settle(p, scores[:, :n], scores[:, n:], where)
        return res, arrays, looked_up

    def settle(self, p: Plan, fused: np.ndarray, local: np.ndarray, where=None,
               nbytes=None) -> tuple[StepResult, dict]:
        """(``step.settle``'s result, every info field as arrays (C, N, ...)) of the
        plan ``p`` with each copy's fused and local-only scores float (C, N, 2) (frame,
        region), at the copies' current step. ``nbytes`` (``StepBytes``) is what the wire
        carried where it was measured (the swarm runtime's flown step, ``deploy/
        scorer.py``), else the plan's own."""
        copies = self.copies
        res = settle(p, Scores.of(fused), Scores.of(local), self.rule, nbytes=nbytes)
        arrays = res.info_arrays(self.degraded(), self.scorer.coverage(copies, where),
                                 [cp.world.t for cp in copies])
        return res, arrays

    def degraded(self, which=None) -> np.ndarray:
        """bool (B, N): which drones' cameras are degraded in each copy's episode."""
        return np.stack([cp.world.degraded_mask() for cp in self._of(which)])

    def reset_arrays(self, which=None) -> dict[str, np.ndarray]:
        """Every info field at reset of the copies ``which`` (default all), arrays
        (B, N, ...): nothing measured yet."""
        return reset_info_arrays(self.degraded(which))
