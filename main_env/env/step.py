"""The rules of one step, written once: plan the link, then settle the scores.

A step is two halves around the segmentation scores, each vectorised over a leading
copies axis C (independent swarms; one environment is C = 1):

- ``plan(requests, sizes, rule, links) -> Plan``: the budget rule grants requests
  (``comm.grant``, in the order ``LinkState.order`` draws), the link model lets some of
  the granted messages through (``LinkState.drop``, ``env/linkmodel.py``) and
  what arrives is ``Plan.delivered``, from which the caller builds MAIN's jobs;
- ``settle(plan, fused, local, rule) -> StepResult``: the byte accounting
  (``comm.account``) and the reward (``config.compute_reward``) from the scores of the
  delivered subsets (``Scores``: frame and reward-region mIoU), from a table or from MAIN.

The ParallelEnv's ``step``, BestSubset's hindsight (``subset_rewards``), ``BatchedSwarm``
and the swarm runtime's scorer all call these two; the scorer settles with what it
observed on the wire (``Plan.observed`` and the logged bytes) instead of a simulated link.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from main_env.env.comm import LinkConfig, StepBytes, account, grant
from main_env.env.config import EnvConfig, compute_reward
from main_env.env.infos import step_info_arrays
from main_env.errors import ActionError


@dataclass(frozen=True)
class StepRule:
    """What a step's rules read of a swarm's configuration: its link, one key message's
    bytes, one request's bytes and the reward's definition (``EnvConfig``'s reward keys)."""

    link: LinkConfig
    key_message_bytes: int
    request_bytes: int
    reward: EnvConfig


@dataclass
class LinkState:
    """What one swarm's link carries from step to step: its random stream and its link
    model's state (``env/linkmodel.py``; a Gilbert-Elliott link's is which ordered pairs
    are bad).

    Each step it draws, in this order and only what its link needs: the grant order
    (``grant_order="random"``: one permutation of the receivers), then what the link
    model draws for the granted messages (independent losses: one uniform per ordered
    pair; Gilbert-Elliott: one per pair for the state's move, none at the first step,
    where the states are drawn from the chain's stationary law, and one per pair for the
    loss). The draws never depend on the requests, so every request meets the same
    link."""

    rng: np.random.Generator
    state: Any = None

    def fork(self) -> LinkState:
        """An independent copy whose draws are the ones this state would make next (a
        hindsight search evaluates many requests against the same link)."""
        return LinkState(copy.deepcopy(self.rng), copy.deepcopy(self.state))

    def order(self, n: int, link: LinkConfig) -> np.ndarray | None:
        """int (N,): the receivers in the order the swarm's budgets serve them this step
        (None: ascending index, nothing drawn)."""
        if link.grant_order != "random":
            return None
        return self.rng.permutation(n)

    def drop(self, granted: np.ndarray, link: LinkConfig,
             positions: np.ndarray | None = None) -> np.ndarray:
        """delivered bool (N, N): the granted messages the link model lets through this
        step (a lossless link draws nothing: nothing could change); ``positions`` float64
        (N, 3), the drones' true positions, for a model that reads them."""
        model = link.model
        if not model.lossy:
            return granted
        delivered, self.state = model.deliver(granted, self.rng, self.state, positions)
        return delivered


class Scores(NamedTuple):
    """Segmentation scores, float64 (..., N): mIoU over the frame and over the reward's
    region (the degraded rectangle, or the frame for a clean drone)."""

    frame: np.ndarray
    region: np.ndarray

    @classmethod
    def of(cls, table: np.ndarray) -> Scores:
        """From an array (..., 2) whose last axis is (frame, region)."""
        table = np.asarray(table, np.float64)
        return cls(table[..., 0], table[..., 1])

    def stacked(self) -> np.ndarray:
        """float64 (..., 2): (frame, region) on the last axis."""
        return np.stack([self.frame, self.region], -1)


@dataclass(frozen=True)
class Plan:
    """What the link does with a step's requests, bool (C, N, N) (row: receiver, column:
    sender): ``sizes`` one message's bytes or int64 (C, N, N) per pair (``send="needed"``)."""

    requests: np.ndarray
    sizes: int | np.ndarray
    granted: np.ndarray
    delivered: np.ndarray

    @classmethod
    def observed(cls, requests: np.ndarray, delivered: np.ndarray,
                 sizes: int | np.ndarray = 0) -> Plan:
        """A real link's step (the swarm runtime): every request granted (no budget),
        ``delivered`` what arrived and decoded."""
        requests = check_requests(requests)
        return cls(requests, sizes, requests, np.asarray(delivered, bool))


@dataclass(frozen=True)
class StepResult:
    """One step's outcome, arrays with leading axes (C, N): the plan, the fused and the
    local-only scores, the bytes and the reward."""

    plan: Plan
    fused: Scores
    local: Scores
    nbytes: StepBytes
    reward: np.ndarray

    def info_arrays(self, degraded: np.ndarray, coverage: np.ndarray, t) -> dict:
        """Every info field (``env/infos.py``), arrays (C, N, ...), given what only the
        world knows: ``degraded`` bool (C, N), ``coverage`` (C, N, N-1) and the step's
        frame index ``t`` (C,)."""
        p = self.plan
        return step_info_arrays(self.fused.stacked(), self.local.stacked(), self.nbytes,
                                p.requests, p.granted, p.delivered, degraded, coverage, t)


def check_requests(requests: np.ndarray) -> np.ndarray:
    """bool (C, N, N) requests, checked: ActionError names a wrong dtype or shape, or a
    drone that asks itself."""
    req = np.asarray(requests)
    if req.dtype != np.bool_:
        raise ActionError(f"requests must be a bool array (copies, N, N), got dtype "
                          f"{req.dtype}")
    if req.ndim != 3 or req.shape[1] != req.shape[2] or req.shape[1] < 2:
        raise ActionError(f"requests must have shape (copies, N, N) with N >= 2 (row: "
                          f"asker, column: asked), got {req.shape}")
    selfish = np.argwhere(req[:, np.arange(req.shape[1]), np.arange(req.shape[1])])
    if len(selfish):
        c, d = selfish[0]
        raise ActionError(f"drone {d} of copy {c} asks itself; a drone asks only its "
                          f"peers (the diagonal must be False)")
    return req


def plan(requests: np.ndarray, sizes: int | np.ndarray, rule: StepRule,
         links: list[LinkState], positions: np.ndarray | None = None) -> Plan:
    """The link's decisions for ``requests`` bool (C, N, N), each copy's messages of
    ``sizes`` (one size, or int64 (C, N, N)), over each copy's ``links[c]``;
    ``positions`` float64 (C, N, 3), the drones' true positions at the step, for a link
    model that reads them (``LinkModel.needs_positions``)."""
    req = check_requests(requests)
    if len(links) != len(req):
        raise ActionError(f"plan needs one link state per copy ({len(req)}), got "
                          f"{len(links)}")
    n = req.shape[-1]
    order = None
    if rule.link.grant_order == "random":
        order = np.stack([s.order(n, rule.link) for s in links])
    granted = grant(req, sizes, rule.link, key_message_bytes=rule.key_message_bytes,
                    order=order)
    delivered = granted
    if rule.link.lossy:
        model = rule.link.model
        if model.needs_positions and positions is None:
            raise ActionError(f"link model {model.name!r} reads the drones' positions: "
                              f"plan needs positions (copies, N, 3)")
        where = positions if model.needs_positions else [None] * len(links)
        delivered = np.stack([s.drop(g, rule.link, x) for g, s, x in zip(
            granted, links, where, strict=True)])
    return Plan(req, sizes, granted, delivered)


def settle(plan: Plan, fused: Scores, local: Scores, rule: StepRule,
           nbytes: StepBytes | None = None, team: bool = True) -> StepResult:
    """The step's bytes and rewards (C, N) from the scores of each drone's delivered
    subset (``fused``) and of its camera alone (``local``). ``nbytes``: the bytes a real
    link logged, in place of the simulated accounting; ``team=False``: each drone's own
    reward even under ``team_reward`` (a hindsight search ranks one drone's requests)."""
    if nbytes is None:
        nbytes = account(plan.granted, plan.delivered, plan.sizes, rule.key_message_bytes,
                         rule.request_bytes)
    reward = compute_reward(rule.reward, fused.frame, fused.region, local.frame,
                            local.region, nbytes.received, team=team)
    return StepResult(plan, fused, local, nbytes, reward)
