"""Views of a drone's observation that every engine shares: what a learned policy sees
beside the environment's own entries, computed from that drone's observation alone.

- ``downsample_image``: the one image downsampler (k x k block means, uint8, rounded half
  up), for the SB3 VecEnv, the BenchMARL task and every trained policy's inference;
- ``need_map``: the cells a drone judges dirty (its learned need map, else the noise
  detector);
- the geometric rule's entries (``geometry_features``: per peer the share of the drone's
  dirty ground its broadcast pose sees, and the drone's dirt share), as a space
  (``geometry_space``) and as a ParallelEnv wrapper (``GeometryObservations``) for the
  engines that step a ParallelEnv themselves (RLlib, BenchMARL).
"""

from __future__ import annotations

import hashlib

import gymnasium
import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper

from main_env.data.sensors import dirt_estimate
from main_env.env.agent_view import AgentView
from main_env.errors import ConfigError
from main_env.models.registration import project


def _pooled_side(h: int, w: int, k: int) -> tuple[int, int]:
    if h % k or w % k:
        raise ConfigError(f"image_downsample {k} does not divide the {h} x {w} image")
    return h // k, w // k


def downsample_image(image: np.ndarray, k: int) -> np.ndarray:
    """uint8 (..., H, W, C) -> uint8 (..., H/k, W/k, C), each k x k block's mean rounded
    half up (``k`` = 1: the image itself)."""
    if k == 1:
        return image
    *lead, h, w, c = image.shape
    ph, pw = _pooled_side(h, w, k)
    import torch  # (lazily: building the CLI's parser imports this module)

    x = torch.from_numpy(np.ascontiguousarray(image).reshape(-1, h, w, c)).permute(0, 3, 1, 2)
    sums = torch.nn.functional.avg_pool2d(x.float(), k, divisor_override=1)  # exact
    out = torch.div(sums + (k * k) // 2, k * k, rounding_mode="floor").to(torch.uint8)
    return out.permute(0, 2, 3, 1).numpy().reshape(*lead, ph, pw, c)


def downsampled_space(space: gymnasium.spaces.Dict, k: int) -> gymnasium.spaces.Dict:
    """The observation space with its image pooled ``k`` x ``k``."""
    if k == 1:
        return space
    h, w, c = space["image"].shape
    return gymnasium.spaces.Dict({**space.spaces, "image": gymnasium.spaces.Box(
        0, 255, (*_pooled_side(h, w, k), c), np.uint8)})


def geometry_space(space: gymnasium.spaces.Dict) -> gymnasium.spaces.Dict:
    """The observation space with the geometric rule's entries (``geometry``):
    ``peer_overlap`` float32 (N-1,) and ``dirt`` float32 (1,), both in [0, 1]."""
    peers = space["peer_keys"].shape[0]
    return gymnasium.spaces.Dict({
        **space.spaces, "peer_overlap": gymnasium.spaces.Box(0.0, 1.0, (peers,), np.float32),
        "dirt": gymnasium.spaces.Box(0.0, 1.0, (1,), np.float32)})


def policy_space(space: gymnasium.spaces.Dict, image_downsample: int = 1,
                 geometry: bool = False) -> gymnasium.spaces.Dict:
    """What a learned policy observes: the environment's space, its image pooled, and
    with ``geometry`` the geometric rule's entries."""
    out = downsampled_space(space, image_downsample)
    return geometry_space(out) if geometry else out


def need_map(obs: dict, stride: int = 4) -> np.ndarray:
    """bool (H/stride, W/stride): the feature cells a drone judges dirty from its own
    camera alone (``obs["image"]`` uint8 (H, W, 3); ``stride``: the view's
    ``cell_stride``): what a ``send="needed"`` request asks for. The learned need map's
    estimate where the observation holds it (``obs["need"]``, with ``need_map``), else
    the noise detector of ``data/sensors.py``, which sees colour noise and misses blur,
    fog, blackout and smudges."""
    if "need" in obs:
        return np.asarray(obs["need"]) > 0.5
    return dirt_estimate(np.asarray(obs["image"]), stride)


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
    if dirty is None:
        dirty = dirt_estimate(np.asarray(image), stride)
    dirty = np.asarray(dirty, bool)
    out = np.zeros(len(peer_poses))
    if not dirty.any():
        return out, 0.0
    from main_env.env.comm import pose_matrix  # (imports torch: lazily, as above)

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
        obs, infos = self.env.reset(seed=seed, options=options)
        self._view = AgentView(self.unwrapped)  # this episode's cameras
        return self._extend(obs), infos

    def step(self, actions):
        obs, rewards, terms, truncs, infos = self.env.step(actions)
        return self._extend(obs), rewards, terms, truncs, infos
