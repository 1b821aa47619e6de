"""``guarded``: the strongest hand-written rule we know for whom to ask, the bar a learned
policy must clear in the scenarios (``env/scenarios.py``).

It is ``poseoverlap`` (``geometric.py``) with everything a rule can read on board that a
learned policy may read too:

1. **Whether and where it is dirty**: the drone's own need map (``obs["need"]``, a
   learned need map with ``need_map="learned"``), else the noise detector. A drone whose
   dirty share of cells is at most ``min_dirt`` asks nobody (under a shared reply
   budget, a small need is better left to the drones that need more).
2. **Whom it trusts**: with ``observe_feedback``, a peer whose reply arrived but whose
   alignment MAIN's features confirmed on fewer than ``min_confirm`` of their windowed
   matches, or which the refinement refused, is not asked again this episode (a stale
   or badly posed sender).
3. **Which links work**: a peer whose reply did not arrive (lost, or not granted under a
   swarm budget) is skipped for the next ``backoff`` steps, then tried again (a bad spell
   of a bursty link lasts several steps).
4. **Whom it asks**: the ``k`` peers whose cameras, by their broadcast poses, see most
   of the ground under its dirty cells (share above ``min_share``) among those it still
   trusts and is not backing off from; when all are backed off, the best of those.

Its parameters (``guarded[K]:min_confirm=C,backoff=B,min_share=S,min_dirt=D`` by name) are tuned on
the training split, as the learned policies are trained there
(experiments/results/scenarios.md).
"""

from __future__ import annotations

import numpy as np

from main_env.errors import ConfigError
from main_env.wrappers.views import check_geometry, need_map, peer_shares
from policies.base import Policy


class Guarded(Policy):
    """The rule of the module docstring (registered swarms with ``observe_poses``)."""

    def __init__(self, k: int = 1, min_confirm: float = 0.3, backoff: int = 3,
                 min_share: float = 0.0, min_dirt: float = 0.0) -> None:
        if k < 1:
            raise ConfigError(f"guarded needs k >= 1 peers to ask, got {k}")
        if (not 0.0 <= min_confirm <= 1.0 or not 0.0 <= min_share < 1.0
                or not 0.0 <= min_dirt < 1.0):
            raise ConfigError(f"guarded's min_confirm must be in [0, 1], and min_share and "
                              f"min_dirt in [0, 1), got {min_confirm}, {min_share}, "
                              f"{min_dirt}")
        if backoff < 0:
            raise ConfigError(f"guarded's backoff must be >= 0 steps, got {backoff}")
        self.k, self.min_confirm, self.backoff = k, min_confirm, backoff
        self.min_share, self.min_dirt = min_share, min_dirt
        self.name = "guarded" if k == 1 else f"guarded{k}"

    def reset(self, env, seed=None):
        super().reset(env, seed)
        check_geometry(env, "guarded")
        m = env.n - 1
        self.distrust = {a: np.zeros(m, bool) for a in env.possible_agents}
        self.wait = {a: np.zeros(m, np.int64) for a in env.possible_agents}

    def remember(self, agent: str, feedback: np.ndarray) -> None:
        """Update ``agent``'s memory from its last step's ``feedback`` (N-1, 6)."""
        asked, arrived = feedback[:, 0] > 0.5, feedback[:, 1] > 0.5
        confirmed, refused = feedback[:, 4], feedback[:, 5] > 0.5
        unconfirmed = arrived & (confirmed >= 0) & (confirmed < self.min_confirm)
        self.distrust[agent] |= unconfirmed | (arrived & refused)
        wait = np.maximum(self.wait[agent] - 1, 0)
        wait[asked & ~arrived] = self.backoff
        self.wait[agent] = wait

    def act(self, agent, obs, info=None):
        if "feedback" in obs:
            self.remember(agent, np.asarray(obs["feedback"]))
        view = self.env
        i = view.possible_agents.index(agent)
        K = view.intrinsics
        dirty = need_map(obs, view.cell_stride)
        share = peer_shares(obs["image"], obs["own_pose"], obs["peer_poses"], K[i],
                            K[view.peer_order(agent)], view.cell_stride, dirty)[0]
        bits = np.zeros(len(share), np.int64)
        if dirty.mean() <= self.min_dirt:
            return bits
        ok = share > self.min_share
        trusted = ok & ~self.distrust[agent]
        ready = trusted & (self.wait[agent] == 0)
        pool = ready if ready.any() else trusted
        score = np.where(pool, share, -np.inf)
        top = np.argsort(-score, kind="stable")[:self.k]
        bits[top[np.isfinite(score[top])]] = 1
        return bits
