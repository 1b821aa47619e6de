"""``subsetvalue``: a learned who-to-ask policy distilled from hindsight.

An outcome table holds the score of every subset of peers a drone could be delivered,
so for every step of a recorded episode the reward of every request the drone could have
made is known exactly. ``subsetvalue`` learns to predict it: a net reads what the drone
observes (``suite.peer_features``: its per-peer pose overlap, dirt share, key
similarity, distance and feedback; nothing privileged) and outputs, per request subset,
how much that request adds to the swarm's reward over asking nobody. The drone asks the
subset of highest predicted value, or nobody when its own need map marks no cell.

The label of subset ``s`` for drone ``i`` is its marginal value to the whole swarm, with
the other drones' requests held at what they asked:
``sum_j r_j(requests with i's row = s) - sum_j r_j(requests with i's row empty)``
(``GroundTruth.allocation_rewards``: the budget, grant order, drops and latency of that
step, in forks of its link state). Where replies are not shared this is the drone's own
reward; under a swarm budget it charges a drone for the reply it takes from another.

``SubsetValueNet`` is permutation equivariant and recurrent: one shared MLP encodes each
peer's features, a GRU state per peer carries what the drone learned of that peer over
the episode (the feedback of its replies), a context pools the states over peers (mean,
max), and each subset's value is read from the mean and max of its members' states, the
context and its size (the empty subset is 0 by construction).

Training (``policies/subsetvalue_training.py``) is supervised regression over whole
episodes, in rounds (DAgger): the first round's episodes are flown by the ``guarded2``
rule, later rounds' by the net trained so far, each with ``explore`` of the needing
drones' steps asking a random subset instead, so that the feedback it learns from covers
what it would meet. A quarter of the episodes (by recorded episode) is held out to
choose the epoch. A checkpoint is ``DIR/subsetvalue.safetensors`` and
``DIR/subsetvalue.json``.
"""

from __future__ import annotations

import itertools
import os

import numpy as np
import torch
from torch import nn

from main_env.wrappers.views import check_geometry
from policies.base import Policy
from policies.suite import (
    FEATURES,
    asks,
    load_policy_net,
    observed_features,
    per_peer_memory,
    save_policy_net,
)

FORMAT = "main-env-subsetvalue"
#: The largest request a policy considers when a swarm has more peers than this (every
#: subset up to it is scored; six drones: all 32 subsets of five peers).
MAX_LINKS = 5


def subset_masks(peers: int, max_links: int = MAX_LINKS) -> np.ndarray:
    """bool (S, peers): every subset of at most ``max_links`` peers, by size then in
    ``itertools.combinations`` order; row 0 is the empty subset."""
    rows = [c for k in range(min(peers, max_links) + 1)
            for c in itertools.combinations(range(peers), k)]
    out = np.zeros((len(rows), peers), bool)
    for s, c in enumerate(rows):
        out[s, list(c)] = True
    return out


class SubsetValueNet(nn.Module):
    """Per-peer features (B, P, F), GRU states (B, P, W) and subset masks (S, P) ->
    predicted values (B, S) in mIoU points and the next states (module docstring)."""

    def __init__(self, features: int = len(FEATURES), width: int = 64) -> None:
        super().__init__()
        self.features, self.width = features, width
        self.encode, self.memory = per_peer_memory(features, width)
        self.context = nn.Sequential(nn.Linear(2 * width, width), nn.ReLU())
        self.value = nn.Sequential(nn.Linear(3 * width + 1, width), nn.ReLU(),
                                   nn.Linear(width, 1))

    def initial(self, batch: int, peers: int) -> torch.Tensor:
        return torch.zeros(batch, peers, self.width)

    def forward(self, x: torch.Tensor, h: torch.Tensor, masks: torch.Tensor) -> tuple:
        b, p, _ = x.shape
        h = self.memory(self.encode(x).reshape(b * p, -1), h.reshape(b * p, -1))
        h = h.reshape(b, p, -1)
        ctx = self.context(torch.cat([h.mean(1), h.max(1).values], -1))
        m = masks.float()
        size = m.sum(1)
        mean = torch.einsum("sp,bpw->bsw", m, h) / size.clamp(min=1)[None, :, None]
        # h >= 0 is not guaranteed (a GRU state is in (-1, 1)): the max over members
        # masks the others with -2, and the empty subset's row is zeroed below
        big = h[:, None] + (m[None, :, :, None] - 1) * 2.0
        most = big.max(2).values * (size > 0)[None, :, None]
        s = len(masks)
        v = self.value(torch.cat([mean, most, ctx[:, None].expand(-1, s, -1),
                                  (size / p)[None, :, None].expand(b, -1, -1)], -1))[..., 0]
        return v * (size > 0)[None], h


def save_subsetvalue(net: SubsetValueNet, directory: str | os.PathLike, meta: dict) -> None:
    """``directory``/subsetvalue.safetensors and subsetvalue.json (sizes, features,
    ``meta``), the weights first."""
    save_policy_net(net, directory, "subsetvalue", FORMAT, meta)


def load_subsetvalue(directory: str | os.PathLike) -> tuple[SubsetValueNet, dict]:
    return load_policy_net(directory, "subsetvalue", FORMAT, SubsetValueNet,
                           "train one with `main-env policy subsetvalue`")


class SubsetValuePolicy(Policy):
    """Asks, per agent, the subset of highest predicted value (less ``link_cost`` points
    per peer in it), all agents in one forward pass, the GRU state kept per agent over the
    episode; a drone whose need map marks nothing asks nobody. ``net``: a net in training
    instead of a checkpoint ``directory``."""

    def __init__(self, directory: str | os.PathLike | None = None, net=None,
                 link_cost: float | None = None) -> None:
        if net is None:
            self.net, self.meta = load_subsetvalue(directory)
            self.name = f"subsetvalue:{directory}"
        else:
            self.net, self.meta, self.name = net, {}, "subsetvalue"
        self.link_cost = float(self.meta.get("link_cost", 0.0) if link_cost is None
                               else link_cost)
        self.cache: dict = {}

    def reset(self, env, seed=None):
        super().reset(env, seed)
        check_geometry(env, "subsetvalue")
        self.masks = torch.from_numpy(subset_masks(env.n - 1))
        self.h = {a: self.net.initial(1, env.n - 1)[0] for a in env.possible_agents}

    @torch.no_grad()
    def act_all(self, obs, infos=None):
        agents, x = observed_features(self.env, obs, self.cache)
        x = torch.from_numpy(x)
        values, h = self.net(x, torch.stack([self.h[a] for a in agents]), self.masks)
        values = values - self.link_cost * self.masks.sum(1)[None]
        pick = values.argmax(1).numpy()
        gate = asks(x).numpy()
        out = {}
        for i, a in enumerate(agents):
            self.h[a] = h[i]
            bits = self.masks[pick[i]].numpy() if gate[i] else np.zeros(len(x[i]), bool)
            out[a] = bits.astype(np.int64)
        return out
