"""Stable-Baselines3 for swarm_perception_v0: a VecEnv adapter, a features extractor, and
the PPO policy's safe checkpoint format.

``SwarmVecEnv`` turns ``copies`` environments of N drones into one SB3 ``VecEnv`` of
``copies * N`` slots (slot ``k * N + i`` is drone i of copy k; one shared policy, as in
parameter sharing), on ``env.batched.BatchedSwarm``. It does what SuperSuit's
``concat_vec_envs_v1`` does not: each copy has its own seed (``seed + k``), so copies
walk different episodes; truncation sets ``TimeLimit.truncated`` and keeps
``terminal_observation`` so values bootstrap; ``has_attr``/``env_method("action_masks")``
serve sb3-contrib's MaskablePPO; and every segmentation a step of all copies needs is
computed in one batch, or, with an outcome table (``outcomes=`` in the config), looked
up.

``image_downsample=k`` hands the policy each image averaged over k x k blocks (uint8),
computed once when a step is collected: SB3 stores, converts and convolves every
observation again in every epoch, and at 128 x 128 that, not the environment, bounded
training on an outcome table. A checkpoint records its ``image_downsample`` and
``PPOPolicy`` downsamples the same way.

Policy checkpoints are ``DIR/policy.safetensors`` (the SB3 policy's state dict) and
``DIR/policy.json`` (what it was trained on: N, spaces, extractor settings); loading
builds the policy from the JSON and never unpickles anything.
"""

from __future__ import annotations

import os
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from main_env.env.comm import after_keys
from main_env.errors import CheckpointError, ConfigError
from main_env.files import check_sha256, read_json
from main_env.policies.base import Policy
from main_env.policies.extractor import SwarmExtractor

FORMAT = "main-env-policy"
VERSION = 1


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
    import torch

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
        from main_env.env.batched import BatchedSwarm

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
            from main_env.policies.base import AgentView
            from main_env.policies.geometric import check_geometry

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
            from main_env.policies.base import AgentView

            for k in copies:
                self._views[k] = AgentView(self.envs[k])

    def _policy_obs(self, obs: dict[str, np.ndarray], copies) -> dict[str, np.ndarray]:
        """Observations (len(copies), N, ...) of ``copies`` as the policy sees them: the
        image pooled, and with ``geometry`` the geometric rule's entries (from the full
        image, each copy's cameras)."""
        out = {**obs, "image": downsample_image(obs["image"], self.image_downsample)}
        if self.geometry:
            from main_env.policies.geometric import geometry_features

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
        return [e.render() for e in self.envs]

    def close(self) -> None:
        for e in self.envs:
            e.close()


def policy_kwargs(cnn: int = 16, key_hidden: int = 32, prior_hidden: int = 0,
                  geometry: bool = False, prior_geometry: bool = False) -> dict:
    kw = {"cnn": cnn, "key_hidden": key_hidden}
    if prior_hidden:  # absent otherwise, so older checkpoints' extractor entries match
        kw["prior_hidden"] = prior_hidden
    if geometry:  # likewise
        kw["geometry"] = True
    if prior_geometry:  # likewise
        kw["prior_geometry"] = True
    return {"features_extractor_class": SwarmExtractor, "features_extractor_kwargs": kw,
            "net_arch": {"pi": [64], "vf": [64]}}


def layout(env, image_downsample: int = 1, geometry: bool = False) -> dict:
    """The observation/action layout a policy checkpoint must match (its image as the
    policy sees it, pooled ``image_downsample`` x ``image_downsample``; with ``geometry`` the
    geometric rule's entries too)."""
    a = env.possible_agents[0]
    obs = policy_space(env.observation_space(a), image_downsample, geometry)
    act = env.action_space(a)
    out = {"num_drones": env.n,
           "observation": {k: list(v.shape) for k, v in obs.spaces.items()},
           "action": {"type": type(act).__name__,
                      "n": int(act.n) if hasattr(act, "n") else [int(v) for v in act.nvec]}}
    if env.key_source != "pooled":  # absent for pooled keys, as layouts always were
        out["keys"] = {"source": env.key_source, "model": env.key_model_id}
    return out


def save_policy(directory: str | os.PathLike, model, env, meta: dict | None = None,
                image_downsample: int = 1) -> Path:
    """Write an SB3 model's policy as safetensors + JSON (no pickle)."""
    from safetensors.torch import save_model

    from main_env.files import atomic_write_json, sha256_file

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    tmp = d / ".policy.tmp.safetensors"
    save_model(model.policy, str(tmp))  # the extractor is shared by pi and vf: deduplicated
    digest = sha256_file(tmp)
    os.replace(tmp, d / "policy.safetensors")
    kw = model.policy_kwargs.get("features_extractor_kwargs", {})
    doc = {"format": FORMAT, "version": VERSION, "algo": "ppo",
           "layout": layout(env, image_downsample, kw.get("geometry", False)),
           "extractor": dict(kw),
           "weights_sha256": digest, **(meta or {})}
    if image_downsample != 1:  # absent otherwise, so older checkpoints read as they were
        doc["image_downsample"] = image_downsample
    atomic_write_json(d / "policy.json", doc)
    return d


#: Options of a swarm (``AgentView``'s) that shape what a policy sees, with their flags.
LAYOUT_OPTIONS = {"alignment": "--alignment", "observe_poses": "--observe-poses",
                  "key_source": "--key-source"}


def _trained_with(doc: dict, env) -> str:
    """Where the checkpoint records its training environment: the options of
    ``LAYOUT_OPTIONS`` in which it differs from ``env`` (an environment or an
    ``AgentView``), as the flags that set them."""
    trained = ((doc.get("train_config") or {}).get("env") or {})
    if not trained:
        return ""
    parts = []
    for key, flag in LAYOUT_OPTIONS.items():
        if key not in trained:
            continue
        theirs = trained[key]
        ours = getattr(env, key) if hasattr(env, key) else getattr(env.config, key)
        if theirs != ours:
            given = flag if theirs is True else f"{flag} {theirs}"
            parts.append(f"{given} (here {key}={ours!r})")
    return ("; it was trained with " + ", ".join(parts)) if parts else ""


def load_policy(directory: str | os.PathLike, env):
    """The SB3 ActorCriticPolicy of a saved policy, checked against ``env``'s layout."""
    from safetensors.torch import load_model
    from stable_baselines3.common.policies import MultiInputActorCriticPolicy

    d = Path(directory)
    info = d / "policy.json"
    if not info.exists():
        raise CheckpointError(f"{d} holds no policy (expected {info.name} and "
                              f"policy.safetensors)")
    doc = read_json(info, CheckpointError)
    if doc.get("format") != FORMAT:
        raise CheckpointError(f"{info} is not a main-env policy checkpoint")
    pool = doc.get("image_downsample", doc.get("image_pool", 1))  # or its earlier name
    if not isinstance(pool, int) or pool < 1:
        raise CheckpointError(f"{info}: image_downsample must be a positive integer, "
                              f"got {pool!r}")
    geometry = bool((doc.get("extractor") or {}).get("geometry", False))
    try:
        want = layout(env, pool, geometry)
    except ConfigError as e:
        raise CheckpointError(f"policy {d}: {e}") from None
    have = doc.get("layout") or {}
    if have != want:
        diff = sorted(k for k in set(have) | set(want) if have.get(k) != want.get(k))
        raise CheckpointError(
            f"policy {d} was trained for another environment: "
            + "; ".join(f"{k} {have.get(k, 'pooled' if k == 'keys' else None)} there, "
                        f"{want.get(k, 'pooled' if k == 'keys' else None)} here"
                        for k in diff) + _trained_with(doc, env))
    weights = d / "policy.safetensors"
    check_sha256(weights, doc.get("weights_sha256"), CheckpointError)
    a = env.possible_agents[0]
    kw = policy_kwargs(**doc.get("extractor", {}))
    policy = MultiInputActorCriticPolicy(policy_space(env.observation_space(a), pool,
                                                      geometry),
                                         env.action_space(a), lambda _: 0.0, **kw)
    try:
        load_model(policy, str(weights))
    except Exception as e:  # a torn file or another architecture
        raise CheckpointError(f"cannot load {weights} (not the network its policy.json "
                              f"describes, or torn: {e})") from None
    policy.set_training_mode(False)
    return policy, doc


class PPOPolicy(Policy):
    """A trained PPO policy (``ppo:DIR``), acting deterministically, all agents in one
    forward pass."""

    def __init__(self, directory: str | os.PathLike) -> None:
        self.directory = Path(directory)
        self.name = f"ppo:{self.directory}"
        self.policy = None

    def reset(self, env, seed=None):
        super().reset(env, seed)
        if self.policy is None:
            self.policy, self.meta = load_policy(self.directory, env)
        self.geometry = bool(self.meta.get("extractor", {}).get("geometry", False))

    def act_all(self, obs, infos=None):
        agents = list(obs)
        keys = list(obs[agents[0]])
        batch = {k: np.stack([obs[a][k] for a in agents]) for k in keys}
        if self.geometry:  # from the full image, before it is pooled
            from main_env.policies.geometric import geometry_features

            batch.update(geometry_features(self.env, np.array(
                [self.env.possible_agents.index(a) for a in agents]), batch))
        batch["image"] = downsample_image(batch["image"], self.meta.get("image_downsample", 1))
        acts, _ = self.policy.predict(batch, deterministic=True)
        return {a: np.asarray(acts[i], np.int64) for i, a in enumerate(agents)}
