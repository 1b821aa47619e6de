"""``poseoverlap``: the obvious geometric rule for whom to ask in a registered swarm.

A deployable baseline: it reads only what the drone has on board (its own camera image
and pose estimate, its camera model) and what its peers broadcast (their pose estimates,
``observe_poses=True``), never ground truth. Per step:

1. Its dirt estimate (``data.sensors.dirt_estimate``, the same one a ``send="needed"``
   request asks with) says which of its feature cells are dirty; none: it asks nobody.
2. The centre of each dirty cell is cast from its estimated pose onto the ground plane
   (z = 0, the world's ground; a ray that never meets it, above the horizon, counts as
   seen by nobody). That is where the dirty part of its view lies if the scene were flat.
3. Each ground point is projected into each peer's camera at the pose that peer
   broadcast (with that peer's camera model): a peer's score is the share of the points
   that land in its image, in front of it.
4. It asks the ``k`` best-scoring peers whose share is above ``min_share``.

What it cannot know: buildings (they occlude the ground, and what a dirty cell shows may
stand above it), the peer's own dirt, and its pose error beyond what the poses carry.
Those are what a learned policy may improve on.
"""

from __future__ import annotations

import numpy as np

from main_env.errors import ConfigError
from main_env.wrappers.views import check_geometry, need_map, peer_shares
from policies.base import Policy


class PoseOverlap(Policy):
    """Ask the ``k`` peers whose cameras, by their broadcast poses, see most of the
    ground under this drone's dirty cells (see the module docstring); ask nobody when
    the drone's own image looks clean."""

    def __init__(self, k: int = 1, min_share: float = 0.0) -> None:
        if k < 1:
            raise ConfigError(f"poseoverlap needs k >= 1 peers to ask, got {k}")
        if not 0.0 <= min_share < 1.0:
            raise ConfigError(f"poseoverlap's min_share must be in [0, 1), got {min_share}")
        self.k, self.min_share = k, min_share
        self.name = "poseoverlap" if k == 1 else f"poseoverlap{k}"

    def reset(self, env, seed=None):
        super().reset(env, seed)
        check_geometry(env, "poseoverlap")

    def shares(self, agent: str, obs: dict) -> np.ndarray:
        """float64 (N-1,): per peer (in peer order), the share of this drone's dirty
        cells' ground points its camera sees; zeros when the drone looks clean."""
        view = self.env
        i = view.possible_agents.index(agent)
        K = view.intrinsics
        return peer_shares(obs["image"], obs["own_pose"], obs["peer_poses"], K[i],
                           K[view.peer_order(agent)], view.cell_stride,
                           need_map(obs, view.cell_stride) if "need" in obs else None)[0]

    def act(self, agent, obs, info=None):
        share = self.shares(agent, obs)
        bits = np.zeros(len(share), np.int64)
        top = np.argsort(-share, kind="stable")[:self.k]
        bits[top[share[top] > self.min_share]] = 1
        return bits


