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

import hashlib

import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper

from main_env.env.comm import pose_matrix
from main_env.errors import ConfigError
from main_env.policies.base import Policy, need_map


def ground_points(cells: np.ndarray, stride: int, pose: np.ndarray, K: np.ndarray
                  ) -> np.ndarray:
    """float64 (M, 3): where the centres of the cells ``cells`` bool (Hs, Ws) of a camera
    at ``pose`` (world-from-camera, 4 x 4) with intrinsics ``K`` meet the ground plane
    z = 0 (rays that do not go down are left out)."""
    rows, cols = np.nonzero(cells)
    pix = np.stack([(cols + 0.5) * stride, (rows + 0.5) * stride, np.ones(len(rows))], 1)
    rays = pix @ np.linalg.inv(K).T @ pose[:3, :3].T  # world directions
    origin = pose[:3, 3]
    down = rays[:, 2] < -1e-9
    s = -origin[2] / rays[down, 2]
    return origin + s[:, None] * rays[down]


def seen_share(points: np.ndarray, pose: np.ndarray, K: np.ndarray,
               shape: tuple[int, int]) -> float:
    """The share of ``points`` (P, 3) that a camera at ``pose`` with ``K`` and an image
    of ``shape`` (H, W) sees in front of it (no occlusion)."""
    from main_env.models.registration import project

    if not len(points):
        return 0.0
    u, v, z = project(points, pose, K)
    with np.errstate(invalid="ignore"):
        inside = (z > 1e-3) & (u >= 0) & (u < shape[1]) & (v >= 0) & (v < shape[0])
    return float(inside.mean())


def peer_shares(image: np.ndarray, own_pose: np.ndarray, peer_poses: np.ndarray,
                own_K: np.ndarray, peer_K: np.ndarray, stride: int,
                dirty: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """(float64 (N-1,) per peer the share of the drone's dirty cells' ground points its
    camera sees, the share of the drone's cells it judges dirty) from its ``image`` uint8
    (H, W, 3), its broadcast ``own_pose`` (12,) and its peers' ``peer_poses`` (N-1, 12),
    its camera ``own_K`` and theirs ``peer_K`` (N-1, 3, 3), cells of ``stride`` pixels.
    Shares are zeros when it looks clean. ``dirty`` bool (H/stride, W/stride): its own
    estimate of its dirty cells where it has one (a learned need map's), else the noise
    detector's of ``image``."""
    from main_env.data.sensors import dirt_estimate

    if dirty is None:
        dirty = dirt_estimate(np.asarray(image), stride)
    dirty = np.asarray(dirty, bool)
    out = np.zeros(len(peer_poses))
    if not dirty.any():
        return out, 0.0
    shape = np.shape(image)[:2]
    points = ground_points(dirty, stride, pose_matrix(own_pose), own_K)
    for k in range(len(peer_poses)):
        out[k] = seen_share(points, pose_matrix(peer_poses[k]), peer_K[k], shape)
    return out, float(dirty.mean())


def geometry_features(view, agent_index: np.ndarray, obs: dict[str, np.ndarray],
                      cache: dict | None = None) -> dict[str, np.ndarray]:
    """The geometric rule's per-peer shares and dirt share as observation entries, for a
    batch: ``obs`` arrays with a leading axis (B, ...) of the agents ``agent_index`` (B,)
    of the swarm ``view`` (an ``AgentView``) describes. {"peer_overlap" float32
    (B, N-1), "dirt" float32 (B, 1)}: what a learned policy gets beside its keys when it
    is trained with ``geometry`` (``sb3.py``). ``cache``, a dict the caller keeps, holds
    each result by a digest of everything it is computed from (image, poses, cameras),
    so the frames an outcome table repeats are computed once (cleared at CACHE_ENTRIES)."""
    b = len(agent_index)
    share = np.zeros((b, view.n - 1), np.float32)
    dirt = np.zeros((b, 1), np.float32)
    K = view.intrinsics
    for r, i in enumerate(np.asarray(agent_index)):
        peers = view.peer_order(view.possible_agents[i])
        args = (obs["image"][r], obs["own_pose"][r], obs["peer_poses"][r], K[i], K[peers],
                view.cell_stride, obs["need"][r] > 0.5 if "need" in obs else None)
        key = None
        if cache is not None:
            h = hashlib.blake2b(digest_size=16)
            for a in args:
                h.update(np.ascontiguousarray(a if a is not None else 0).tobytes())
            key = h.digest()
            hit = cache.get(key)
            if hit is not None:
                share[r], dirt[r, 0] = hit
                continue
        share[r], dirt[r, 0] = got = peer_shares(*args)
        if cache is not None:
            if len(cache) >= CACHE_ENTRIES:
                cache.clear()
            cache[key] = got
    return {"peer_overlap": share, "dirt": dirt}


CACHE_ENTRIES = 200_000  # a few hundred bytes each


def check_geometry(view, who: str) -> None:
    """Refuse a swarm (an environment or its ``AgentView``) whose keys do not carry
    poses, for ``who`` (a policy or trainer that reads them)."""
    poses = view.observe_poses if hasattr(view, "observe_poses") else view.config.observe_poses
    if not poses:
        raise ConfigError(f"{who} reads the peers' broadcast poses: it needs a registered "
                          f"swarm with observe_poses=True (the CLI's --observe-poses)")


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


def with_geometry(view, obs: dict, cache: dict | None = None) -> dict:
    """Each agent's observation of ``obs`` ({agent: {key: array}}) with the geometric
    rule's entries added (``geometry_features``, all agents at once; ``view`` the
    swarm's ``AgentView`` for this episode)."""
    if not obs:
        return {}
    live = list(obs)
    index = np.array([view.possible_agents.index(a) for a in live])
    stacked = {k: np.stack([obs[a][k] for a in live]) for k in obs[live[0]]}
    extra = geometry_features(view, index, stacked, cache)
    return {a: {**obs[a], **{k: v[r] for k, v in extra.items()}} for r, a in enumerate(live)}


class GeometryObservations(BaseParallelWrapper):
    """A ParallelEnv whose observations also hold the geometric rule's entries
    (``peer_overlap`` float32 (N-1,), ``dirt`` float32 (1,); ``geometry_features``): what
    the SB3 route's ``geometry`` adds inside its VecEnv, for engines that step a
    ParallelEnv themselves (RLlib, BenchMARL). ``env`` is a registered swarm with
    ``observe_poses=True``; everything else passes through to it."""

    def __init__(self, env) -> None:
        from main_env.policies.base import AgentView
        from main_env.policies.sb3 import geometry_space

        super().__init__(env)
        check_geometry(AgentView(self.unwrapped), "geometry")
        self._spaces = {a: geometry_space(env.observation_space(a))
                        for a in env.possible_agents}
        self._view = None
        self._cache: dict = {}  # a table repeats its frames

    def observation_space(self, agent: str):
        return self._spaces[agent]

    def _extend(self, obs: dict) -> dict:
        return with_geometry(self._view, obs, self._cache)

    def reset(self, seed=None, options=None):
        from main_env.policies.base import AgentView

        obs, infos = self.env.reset(seed=seed, options=options)
        self._view = AgentView(self.unwrapped)  # this episode's cameras
        return self._extend(obs), infos

    def step(self, actions):
        obs, rewards, terms, truncs, infos = self.env.step(actions)
        return self._extend(obs), rewards, terms, truncs, infos
