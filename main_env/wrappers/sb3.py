"""Stable-Baselines3's VecEnv over swarm_perception_v0.

``SwarmVecEnv`` turns ``copies`` environments of N drones into one SB3 ``VecEnv`` of
``copies * N`` slots (slot ``k * N + i`` is drone i of copy k; one shared policy, as in
parameter sharing), on ``env.batched.BatchedSwarm``. It does what SuperSuit's
``concat_vec_envs_v1`` does not: each copy has its own seed (``seed + k``), so copies
walk different episodes; truncation sets ``TimeLimit.truncated`` and keeps
``terminal_observation`` so values bootstrap; ``has_attr``/``env_method("action_masks")``
serve sb3-contrib's MaskablePPO; and every segmentation a step of all copies needs is
computed in one batch, or, with an outcome table (``outcomes=`` in the config), looked
up.

``image_downsample=k`` hands the policy each image averaged over k x k blocks (uint8,
``views.downsample_image``), computed once when a step is collected: SB3 stores,
converts and convolves every observation again in every epoch, and at 128 x 128 that,
not the environment, bounded training on an outcome table. ``geometry`` adds the
geometric rule's entries (``views.geometry_features``).
"""

from __future__ import annotations

from functools import partial
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from main_env.env.agent_view import AgentView
from main_env.env.batched import BatchedSwarm
from main_env.env.comm import after_keys
from main_env.errors import ConfigError
from main_env.wrappers.views import (
    check_geometry,
    downsample_image,
    geometry_features,
    policy_space,
)


def _slot(info: dict, k: int, i: int) -> dict:
    """Copy k's agent i of BatchedSwarm's info arrays (copies, N, ...), nested dicts (the
    warned ``privileged_infos``) likewise."""
    return {name: _slot(v, k, i) if isinstance(v, dict) else v[k, i]
            for name, v in info.items()}


class SwarmVecEnv(VecEnv):
    """``copies`` environments x N drones as one VecEnv (see the module docstring), over
    a ``BatchedSwarm`` (arrays in and out; with ``outcomes=`` in the config, steps are
    table lookups); images pooled ``image_downsample`` x ``image_downsample``."""

    def __init__(self, config: dict | None = None, copies: int = 2, seed: int = 0,
                 image_downsample: int = 1, geometry: bool = False) -> None:
        config = dict(config or {})
        if copies < 1:
            raise ConfigError(f"copies must be >= 1, got {copies}")
        if image_downsample < 1:
            raise ConfigError(f"image_downsample must be >= 1, got {image_downsample}")
        self.batched = BatchedSwarm(copies, seed=seed, **config)
        self.envs = self.batched.envs
        self.n = self.batched.n
        self.copies = copies
        self.base_seed = seed
        self.image_downsample = image_downsample
        self.geometry = geometry
        if geometry:
            check_geometry(AgentView(self.envs[0]), "geometry")
        self._views: list = [None] * copies  # each copy's AgentView (its episode's cameras)
        self._geometry: dict = {}  # geometry_features' cache: a table repeats its frames
        super().__init__(copies * self.n,
                         policy_space(self.batched.observation_space, image_downsample, geometry),
                         self.batched.action_space)
        self._actions: np.ndarray | None = None
        self._started = False

    # -------------------------------------------------------------- stepping
    def _views_of(self, copies) -> None:
        """Each of ``copies``' view as its current episode gives it (``geometry``)."""
        if self.geometry:
            for k in copies:
                self._views[k] = AgentView(self.envs[k])

    def _policy_obs(self, obs: dict[str, np.ndarray], copies) -> dict[str, np.ndarray]:
        """Observations (len(copies), N, ...) of ``copies`` as the policy sees them: the
        image pooled, and with ``geometry`` the geometric rule's entries (from the full
        image, each copy's cameras)."""
        out = {**obs, "image": downsample_image(obs["image"], self.image_downsample)}
        if self.geometry:
            rows = [geometry_features(self._views[k], np.arange(self.n),
                                      {key: v[r] for key, v in obs.items()}, self._geometry)
                    for r, k in enumerate(copies)]
            for key in ("peer_overlap", "dirt"):
                out[key] = np.stack([f[key] for f in rows])
        return out

    def _flat(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        obs = self._policy_obs(obs, range(self.copies))
        return {k: v.reshape(self.num_envs, *v.shape[2:]) for k, v in obs.items()}

    def reset(self):
        n = self.n
        seeds = [self._seeds[k * n] for k in range(self.copies)]
        if not self._started:  # the first reset seeds copy k with seed + k
            seeds = [self.base_seed + k if s is None else s for k, s in enumerate(seeds)]
        obs = self.batched.reset(seeds=seeds, options=[self._options[k * n] or None
                                                       for k in range(self.copies)])
        self._views_of(range(self.copies))
        start = self.batched.reset_infos  # every step's fields, nothing measured yet
        for k in range(self.copies):
            for i in range(n):
                self.reset_infos[k * n + i] = _slot(start, k, i)
        self._started = True
        self._reset_seeds()
        self._reset_options()
        return self._flat(obs)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        n, b = self.n, self.copies
        act = self._actions.astype(np.int64)
        act = act.reshape(b, n) if self.envs[0].config.single_request else act.reshape(b, n, -1)
        obs, rew, term, trunc, info = self.batched.step(act)
        final = info.pop("final_obs")
        done = info.pop("done")
        # One dict per slot, as SB3 expects (array rows and numbers; bits as bool rows).
        infos: list[dict[str, Any]] = [_slot(info, k, i) for k in range(b) for i in range(n)]
        if done.any():  # the ended episodes' last observations, with their own cameras
            ended = np.flatnonzero(done)
            last = self._policy_obs({key: v[ended] for key, v in final.items()}, ended)
            final = {key: np.zeros((b, *v.shape[1:]), v.dtype) for key, v in last.items()}
            for key, v in last.items():
                final[key][ended] = v
            self._views_of(ended)  # the new episodes' cameras, for the observations below
        for k in np.flatnonzero(done):
            for i in range(n):
                s = k * n + i
                infos[s]["terminal_observation"] = {key: v[k, i] for key, v in final.items()}
                infos[s]["TimeLimit.truncated"] = bool(trunc[k, i] and not term[k, i])
        dones = (term | trunc).reshape(-1)
        return self._flat(obs), rew.reshape(-1).astype(np.float32), dones, infos

    # -------------------------------------------------------------- masks
    def action_masks_of(self, slot: int) -> np.ndarray:
        """Per-choice masks (MaskablePPO's format): a request choice is masked where the
        agent's per-step budget, once its keys are paid, cannot carry the largest reply
        its request can bring (a whole feature message; with ``send="needed"`` the cells
        its own dirt estimate asks for, ``largest_reply_bytes``). A per-choice mask cannot
        express 'at most k peers'; the budget rule then refuses the rest, in peer order."""
        e = self.envs[slot // self.n]
        left = after_keys(e.link.bandwidth_budget, e.n, e.key_message_bytes)
        can = bool(np.isinf(left) or left >= e.largest_reply_bytes(slot % self.n))
        if e.config.single_request:
            return np.array([True] + [can] * (self.n - 1))
        return np.array([True, can] * (self.n - 1))

    # -------------------------------------------------------------- VecEnv plumbing
    def _slot_env(self, slot: int):
        return self.envs[slot // self.n]

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        slots = list(self._get_indices(indices))
        if attr_name == "action_masks":
            return [partial(self.action_masks_of, s) for s in slots]
        return [getattr(self._slot_env(s), attr_name) for s in slots]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        for s in self._get_indices(indices):
            setattr(self._slot_env(s), attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs):
        slots = list(self._get_indices(indices))
        if method_name == "action_masks":
            return [self.action_masks_of(s) for s in slots]
        return [getattr(self._slot_env(s), method_name)(*method_args, **method_kwargs)
                for s in slots]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self):
        # the copies are BatchedSwarm's, stepped as arrays: no copy keeps a step to draw
        # (a ParallelEnv with render_mode="rgb_array" renders one)
        return [None for _ in self.envs]

    def close(self) -> None:
        for e in self.envs:
            e.close()
