"""Stable-Baselines3's PPO for swarm_perception_v0: the policy network's settings, its
safe checkpoint format, and the trained policy (``ppo:DIR``).

Training runs on ``main_env.wrappers.sb3.SwarmVecEnv`` (``policies/train.py``). Policy
checkpoints are ``DIR/policy.safetensors`` (the SB3 policy's state dict) and
``DIR/policy.json`` (what it was trained on: N, spaces, extractor settings, its
``image_downsample``); loading builds the policy from the JSON and never unpickles
anything. ``PPOPolicy`` sees what training saw: the image downsampled
(``main_env.wrappers.views.downsample_image``) and, with ``geometry``, the geometric
rule's entries.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from main_env.errors import CheckpointError, ConfigError
from main_env.files import (
    load_checkpoint_weights,
    read_checkpoint_record,
    save_checkpoint_files,
)
from main_env.wrappers.views import downsample_image, policy_space
from policies.base import Policy
from policies.extractor import SwarmExtractor

FORMAT = "main-env-policy"
VERSION = 1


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
    """Write an SB3 model's policy as DIR/policy.safetensors and its record (no pickle)."""
    kw = model.policy_kwargs.get("features_extractor_kwargs", {})
    save_checkpoint_files(Path(directory) / "policy", model.policy, FORMAT, {
        "algo": "ppo", "layout": layout(env, image_downsample, kw.get("geometry", False)),
        "extractor": dict(kw), "image_downsample": image_downsample, **(meta or {})},
        VERSION)
    return Path(directory)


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
    from stable_baselines3.common.policies import MultiInputActorCriticPolicy

    d = Path(directory)
    doc = read_checkpoint_record(d / "policy", FORMAT, "main-env policy",
                                 "train one with `main-env policy train`", VERSION)
    pool = doc.get("image_downsample")
    if isinstance(pool, bool) or not isinstance(pool, int) or pool < 1:
        raise CheckpointError(f"{d}/policy.json: image_downsample must be a positive "
                              f"integer, got {pool!r}")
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
    a = env.possible_agents[0]
    kw = policy_kwargs(**doc.get("extractor", {}))
    policy = MultiInputActorCriticPolicy(policy_space(env.observation_space(a), pool,
                                                      geometry),
                                         env.action_space(a), lambda _: 0.0, **kw)
    policy = load_checkpoint_weights(d / "policy", policy, doc, "PPO policy")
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
            from main_env.wrappers.views import geometry_features

            batch.update(geometry_features(self.env, np.array(
                [self.env.possible_agents.index(a) for a in agents]), batch))
        batch["image"] = downsample_image(batch["image"], self.meta["image_downsample"])
        acts, _ = self.policy.predict(batch, deterministic=True)
        return {a: np.asarray(acts[i], np.int64) for i, a in enumerate(agents)}
