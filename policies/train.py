"""PPO (stable-baselines3) with parameter sharing across drones, resumable.

Reads top to bottom: the config, the vectorised environment (``SwarmVecEnv``: ``copies``
environments x N drones as one VecEnv), the loop in chunks of ``save_every`` timesteps
with a checkpoint after each (and, with ``select_split``, its score on that held-out split,
the best kept in ``OUT/best``: table-speed PPO fits a small training split, so the last
checkpoint need not be the best one). ``OUT/ppo.zip`` is SB3's own resumable format (it holds
pickled objects: only ever load your own runs); ``OUT/policy.safetensors`` + ``.json``
is the safe export that evaluation, the demo and the shipped weights use.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from main_env.config import config_to_dict
from main_env.errors import CheckpointError, ConfigError
from main_env.files import atomic_write_json


@dataclass(frozen=True)
class PPOConfig:
    timesteps: int = 100_000  # agent-steps (one per drone per environment step)
    copies: int = 2
    n_steps: int = 64  # per slot per rollout: 64 x copies x N agent-steps
    batch_size: int = 256
    n_epochs: int = 4
    lr: float = 3e-4
    gamma: float = 0.9  # who to ask now barely depends on later steps
    gae_lambda: float = 0.9
    ent_coef: float = 0.01
    seed: int = 0
    save_every: int = 10_000
    prior: str | None = None  # a handshake scorer's folder: frozen who-scores as features
    image_downsample: int = 4  # the policy sees images pooled 4 x 4 (32 x 32), pooled once
    # A registered swarm with observe_poses: the geometric rule's per-peer shares and the
    # drone's dirt share join the observation (``geometric.geometry_features``).
    geometry: bool = False
    env: dict = field(default_factory=dict)  # swarm_perception_v0 config
    # Held-out checkpoint selection: after each checkpoint the policy is run on this split
    # (deterministic, seeds 0..select_seeds-1, select_episodes each; through
    # select_outcomes, else the training env's table) and the best by mean reward per
    # agent-step is kept in OUT/best. None: no selection (OUT holds the last checkpoint).
    select_split: str | None = None
    select_outcomes: str | None = None
    select_seeds: int = 16
    select_episodes: int = 2

    def __post_init__(self) -> None:
        if self.timesteps < 1 or self.copies < 1 or self.n_steps < 2:
            raise ConfigError("timesteps, copies must be >= 1 and n_steps >= 2")
        if self.image_downsample < 1:
            raise ConfigError(f"image_downsample must be >= 1, got {self.image_downsample}")
        if self.select_split is not None and self.select_split == self.env.get("split", "train"):
            raise ConfigError(f"select_split {self.select_split!r} is the training split; "
                              f"select on a held-out one (val)")
        if self.select_seeds < 1 or self.select_episodes < 1:
            raise ConfigError(f"select_seeds and select_episodes must be >= 1, got "
                              f"{self.select_seeds} and {self.select_episodes}")
        if not 0.0 <= self.gamma <= 1.0 or not self.ent_coef >= 0:
            raise ConfigError(f"gamma must be in [0, 1] and ent_coef >= 0, got gamma="
                              f"{self.gamma}, ent_coef={self.ent_coef}")


def _describe(value):
    """A JSON-able stand-in for an environment config value (a Dataset by its folder, a
    model module by its fingerprint)."""
    if isinstance(value, (str, int, float, bool, type(None))):
        return value
    if isinstance(value, (list, tuple)):
        return [_describe(v) for v in value]
    if hasattr(value, "root") and hasattr(value, "manifest"):
        return str(value.root)
    if hasattr(value, "state_dict"):
        from main_env.env.precompute import model_fingerprint

        return f"module:{model_fingerprint(value)}"
    return repr(value)


def _doc(cfg: PPOConfig) -> dict:
    doc = config_to_dict(PPOConfig(**{**cfg.__dict__, "env": {}}))
    doc["env"] = {k: _describe(v) for k, v in cfg.env.items()}
    if doc.get("prior") is not None:
        doc["prior"] = _portable_prior(doc["prior"])
    return doc


def _portable_prior(path: str) -> str:
    """A shipped scorer by its name (``--prior handshake`` or ``handshake-pose``), not by
    the absolute path of the machine that trained the policy; any other folder as given."""
    from policies.registry import shipped

    for name in ("handshake", "handshake-pose"):
        mine = shipped(name)
        if mine is not None and Path(path).resolve() == mine.resolve():
            return name
    return path


def _identity(cfg: PPOConfig) -> dict:
    doc = _doc(cfg)
    doc.pop("timesteps")  # a run may be extended
    doc.pop("save_every")
    if doc.get("prior") is None:  # runs from before priors existed resume as they were
        doc.pop("prior", None)
    if doc.get("image_downsample") == 1:  # likewise runs from before pooled images
        doc.pop("image_downsample")
    if not doc.get("geometry"):  # and runs from before geometric features
        doc.pop("geometry", None)
    if doc.get("select_split") is None:  # and runs from before held-out selection
        for k in ("select_split", "select_outcomes", "select_seeds", "select_episodes"):
            doc.pop(k, None)
    return doc


def _selection_env(cfg: PPOConfig):
    """The held-out environment checkpoints are scored on; refuses a table that lacks
    the split (every step would run MAIN live)."""
    from main_env import swarm_perception_v0

    env_cfg = {**cfg.env, "split": cfg.select_split}
    if cfg.select_outcomes is not None:
        env_cfg["outcomes"] = cfg.select_outcomes
    env = swarm_perception_v0.parallel_env(**env_cfg)
    try:
        check_covered(env, f"the {cfg.select_split} split", "or pass select_outcomes")
    except ConfigError:
        env.close()
        raise
    return env


def check_covered(env, what: str, other: str = "") -> None:
    """Refuse an environment with an outcome table that cannot answer all its steps (the
    rest would run MAIN live, hundreds of times slower)."""
    table = env.outcomes
    if table is None:
        return
    lacking = table.uncovered(env)
    if lacking:
        split = env.config.split
        raise ConfigError(f"outcome table {table.root} cannot answer every step of {what}: "
                          f"{', '.join(lacking)}; build them with `main-env env precompute "
                          f"--outcomes --split {split} --out {table.root}` (same options; "
                          f"a table of first steps needs max_cycles <= its steps and "
                          f"random_start=False){' ' + other if other else ''}")


def _score_checkpoint(cfg: PPOConfig, out: Path, env) -> dict:
    """The checkpoint in ``out`` on the held-out split: mean reward per agent-step (what
    PPO maximises, the selection score) and the degraded drones' gain, over seeds."""
    from policies.evaluate import run_episodes
    from policies.sb3 import PPOPolicy

    policy = PPOPolicy(out)
    runs = [run_episodes(policy, env, cfg.select_episodes, s) for s in range(cfg.select_seeds)]
    reward = np.array([r["reward_per_agent_step"] for r in runs])
    return {"reward": float(reward.mean()),
            "reward_se": float(reward.std(ddof=1) / np.sqrt(len(reward)))
            if len(reward) > 1 else None,
            "gain_degraded": float(np.nanmean([r["gain_degraded"] for r in runs])),
            "links_per_agent_step": float(np.mean([r["links_per_agent_step"] for r in runs])),
            "clean_ask_rate": float(np.nanmean([r["clean_ask_rate"] for r in runs]))}


def train_ppo(cfg: PPOConfig, out: str | os.PathLike, progress: bool = True,
              tensorboard: bool = False, max_seconds: float | None = None) -> Path:
    """Train (or resume) into ``out``; returns the folder. ``max_seconds`` stops the
    rollout that passes it, checkpoints (and scores, with selection) what was learnt, and
    returns (resumable later)."""
    from stable_baselines3 import PPO

    from main_env.wrappers.sb3 import SwarmVecEnv
    from policies.sb3 import policy_kwargs, save_policy

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run_doc = out / "run.json"
    _check_same_run(run_doc, cfg)
    select_env = _selection_env(cfg) if cfg.select_split is not None else None
    selection_doc = out / "selection.json"
    selection = (json.loads(selection_doc.read_text()) if select_env is not None
                 and selection_doc.exists() else {"history": [], "best": None})
    venv = SwarmVecEnv(cfg.env, copies=cfg.copies, seed=cfg.seed,
                       image_downsample=cfg.image_downsample, geometry=cfg.geometry)
    try:
        check_covered(venv.envs[0], "the training split")
        prior_hidden, prior_geometry = _prior_shape(cfg, venv.envs[0])
    except (CheckpointError, ConfigError):
        venv.close()
        raise
    zip_path = out / "ppo.zip"
    logdir = str(out / "tb") if tensorboard else None
    if zip_path.exists():
        model = PPO.load(zip_path, env=venv, device="cpu", tensorboard_log=logdir)
    else:
        model = PPO("MultiInputPolicy", venv, learning_rate=cfg.lr, n_steps=cfg.n_steps,
                    batch_size=cfg.batch_size, n_epochs=cfg.n_epochs, gamma=cfg.gamma,
                    gae_lambda=cfg.gae_lambda, ent_coef=cfg.ent_coef, seed=cfg.seed,
                    policy_kwargs=policy_kwargs(prior_hidden=prior_hidden,
                                                geometry=cfg.geometry,
                                                prior_geometry=prior_geometry), device="cpu",
                    verbose=0, tensorboard_log=logdir)
        if cfg.prior is not None:
            model.policy.features_extractor.load_prior(cfg.prior)
    if logdir is None:
        # SB3's default logger makes an empty tempdir/SB3-<timestamp> folder at every
        # learn() call even when it logs nothing; a logger with no outputs makes none.
        from stable_baselines3.common.logger import Logger

        model.set_logger(Logger(folder=None, output_formats=[]))
    t0 = time.perf_counter()
    resumed_from = int(model.num_timesteps)
    bar = _progress(cfg.timesteps, model.num_timesteps, progress,
                    deadline=None if max_seconds is None else t0 + max_seconds)
    while model.num_timesteps < cfg.timesteps:
        chunk = min(cfg.save_every, cfg.timesteps - model.num_timesteps)
        model.learn(chunk, reset_num_timesteps=False, callback=bar)
        tmp = out / ".ppo.tmp.zip"
        model.save(tmp)
        os.replace(tmp, zip_path)
        save_policy(out, model, venv.envs[0], {"timesteps": int(model.num_timesteps),
                                               "train_config": _doc(cfg)},
                    image_downsample=cfg.image_downsample)
        if select_env is not None:
            _select(cfg, out, model, venv.envs[0], select_env, selection)
        atomic_write_json(run_doc, {"identity": _identity(cfg),
                                    "timesteps": int(model.num_timesteps),
                                    "resumed_from": resumed_from,
                                    "seconds_this_run": time.perf_counter() - t0})
        if max_seconds is not None and time.perf_counter() - t0 > max_seconds:
            break
    bar.bar.close()
    venv.close()
    if select_env is not None:
        select_env.close()
    _warn_if_constant(model)
    return out


class DegenerateTrainingWarning(UserWarning):
    """A trained policy asks no peer, or every peer, on the observations it last saw."""


def _warn_if_constant(model) -> None:
    """Warn where the deterministic policy asks no peer (it learnt what NoComm does) or
    every peer (AllComm) on its last rollout's observations."""
    import warnings

    buf = model.rollout_buffer
    if not buf.full:  # nothing collected in this run (already trained)
        return
    # (steps, copies, ...) while collected, (steps * copies, ...) once trained on
    spaces = model.observation_space.spaces
    obs = {k: v.reshape(-1, *spaces[k].shape) for k, v in buf.observations.items()}
    actions, _ = model.predict(obs, deterministic=True)
    actions = np.asarray(actions)
    asks = actions > 0 if actions.ndim == 1 else actions.astype(bool)
    rate = float(asks.mean())
    if rate in (0.0, 1.0):
        what = ("asks no peer (what nocomm does: a gain of 0)" if rate == 0.0
                else "asks every peer (what allcomm does, at its bytes)")
        warnings.warn(f"the trained policy {what} on all {len(actions)} observations of its "
                      f"last rollout: train longer, change --lambda-bytes, or start from a "
                      f"--prior", DegenerateTrainingWarning, stacklevel=3)


def _check_same_run(run_doc: Path, cfg: PPOConfig) -> None:
    """Refuse to resume a run folder that holds a run of another config."""
    if not run_doc.exists():
        return
    have, want = json.loads(run_doc.read_text()).get("identity") or {}, _identity(cfg)
    if have != want:
        diff = sorted(k for k in set(have) | set(want) if have.get(k) != want.get(k))
        raise CheckpointError(f"{run_doc.parent} holds a run with another config (differs "
                              f"in {', '.join(diff)}); choose another --out or delete it")


def _prior_shape(cfg: PPOConfig, env) -> tuple[int, bool]:
    """(hidden width, geometry) of the handshake prior, checked against ``env`` (its N
    and key size) before any work; (0, False) without one."""
    if cfg.prior is None:
        return 0, False
    from policies.handshake import HandshakePolicy

    scorer = HandshakePolicy(cfg.prior)
    scorer.reset(env)
    if scorer.geometry and not cfg.geometry:
        raise ConfigError(f"the prior {cfg.prior} is a geometric handshake scorer: it reads "
                          f"the geometric shares, so train with geometry (--geometry)")
    return scorer.model.hidden, scorer.geometry


def _select(cfg: PPOConfig, out: Path, model, env, select_env, selection: dict) -> None:
    """Score the checkpoint on the selection split; keep it in ``out``/best when it is
    the best so far, and record the history in ``out``/selection.json."""
    from policies.sb3 import save_policy

    score = {"timesteps": int(model.num_timesteps), **_score_checkpoint(cfg, out, select_env)}
    selection["history"].append(score)
    if selection["best"] is None or score["reward"] > selection["best"]["reward"]:
        selection["best"] = score
        save_policy(out / "best", model, env, {"timesteps": int(model.num_timesteps),
                                               "train_config": _doc(cfg),
                                               "selected_on": dict(score)},
                    image_downsample=cfg.image_downsample)
    atomic_write_json(out / "selection.json", {"split": cfg.select_split,
                                               "seeds": cfg.select_seeds,
                                               "episodes": cfg.select_episodes, **selection})


def _progress(total: int, start: int, enabled: bool, deadline: float | None = None):
    """A tqdm bar over agent-steps with the recent mean reward (SB3's own bar needs rich);
    past ``deadline`` (``time.perf_counter``) it stops ``learn`` at the next step."""
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm.auto import tqdm

    class Progress(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.bar = tqdm(total=total, initial=start, desc="train ppo", unit="step",
                            disable=not enabled)

        def _on_step(self) -> bool:
            self.bar.n = min(total, self.num_timesteps)
            rewards = self.locals.get("rewards")
            if rewards is not None:
                self.bar.set_postfix(reward=f"{float(rewards.mean()):+.4f}", refresh=False)
            self.bar.refresh()
            return deadline is None or time.perf_counter() < deadline

    return Progress()
