"""The environment's configuration: every key with its type and default, the checks made
before anything is opened, the dataset and MAIN a config names, and the reward formula.

The table of keys with their meaning is the docstring of ``swarm_env.py`` (checked against
``EnvConfig`` by a test); this module is what the table describes.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np

from main_env.data.degrade import DegradationConfig
from main_env.data.store import Dataset
from main_env.errors import ConfigError

if TYPE_CHECKING:
    from main_env.models.main import MAIN

REWARDS = ("iou_gain", "iou")
REGIONS = ("degraded", "frame")
FAULT_KINDS = ("nan", "zero")
KEY_SOURCES = ("pooled", "learned")


@dataclass(frozen=True)
class EnvConfig:
    """Every configuration key of the environment (see docs/environment.md)."""

    data: str | os.PathLike | Dataset | None = None  # None: the cached `demo` preset
    model: str | os.PathLike | MAIN | None = None  # None: the shipped lite MAIN
    num_drones: int | None = None
    split: str = "train"
    max_cycles: int | None = None
    random_start: bool = True
    # A count, a probability in (0, 1), or a list of drone indices.
    degraded_agents: int | float | tuple[int, ...] | list[int] = 1
    degradation: str = "noise"
    degradation_size: tuple[float, float] = (0.3, 0.6)
    degradation_drift: float = 0.0  # pixels per step (random walk of the rectangle)
    degradation_pool: int = 8  # variants per (episode, drone), so caches warm up; 0: fresh
    reward: str = "iou_gain"
    reward_region: str = "degraded"
    lambda_bytes: float = 0.0  # reward penalty per megabyte received
    team_reward: bool = False
    single_request: bool = False
    codec: str = "fp32"
    key_codec: str = "fp16"
    key_grid: int = 1
    key_source: str = "pooled"  # pooled (encoder features averaged) or learned (a KeyNet)
    key_model: str | os.PathLike | None = None  # the KeyNet for learned (none ships yet)
    bandwidth_budget: float | None = None
    swarm_budget: float | None = None
    drop_prob: float = 0.0
    latency_steps: int = 0
    faulty_drones: tuple[int, ...] = ()
    fault_kind: str = "nan"
    cache_mb: float = 256.0
    precomputed: str | os.PathLike | None = None  # an alignment store (`env precompute`)
    outcomes: str | os.PathLike | None = None  # an outcome table (`env precompute --outcomes`)
    render_mode: str | None = None

    def degradation_config(self) -> DegradationConfig:
        return DegradationConfig(kind=self.degradation, size=tuple(self.degradation_size))


def config_keys() -> list[str]:
    return [f.name for f in fields(EnvConfig)]


def check(cfg: EnvConfig) -> None:
    """Reject a config whose values cannot work, before the dataset or MAIN is opened
    (the link's and the world's own fields are checked where they are used)."""
    if cfg.reward not in REWARDS:
        raise ConfigError(f"reward must be one of {REWARDS}, got {cfg.reward!r}")
    if cfg.reward_region not in REGIONS:
        raise ConfigError(f"reward_region must be one of {REGIONS}, got {cfg.reward_region!r}")
    if cfg.render_mode not in (None, "rgb_array"):
        raise ConfigError(f"render_mode must be None or 'rgb_array', got {cfg.render_mode!r}")
    if cfg.max_cycles is not None and (not isinstance(cfg.max_cycles, (int, np.integer))
                                       or cfg.max_cycles < 1):
        raise ConfigError(f"max_cycles must be a positive integer, got {cfg.max_cycles!r}")
    if cfg.fault_kind not in FAULT_KINDS:
        raise ConfigError(f"fault_kind must be one of {FAULT_KINDS}, got {cfg.fault_kind!r}")
    if cfg.key_grid < 1:
        raise ConfigError(f"key_grid must be >= 1, got {cfg.key_grid}")
    if cfg.key_source not in KEY_SOURCES:
        raise ConfigError(f"key_source must be one of {KEY_SOURCES}, got {cfg.key_source!r}")
    if cfg.key_source == "learned" and cfg.key_grid != 1:
        raise ConfigError(f"key_grid {cfg.key_grid} pools the encoder's features; learned "
                          f"keys have their own size (the key model's key_dim): use "
                          f"key_grid=1 with key_source='learned'")
    if cfg.key_model is not None and cfg.key_source != "learned":
        raise ConfigError("key_model names a learned key model; set key_source='learned' "
                          "to use it")
    if cfg.cache_mb <= 0:
        raise ConfigError(f"cache_mb must be positive, got {cfg.cache_mb}")
    cfg.degradation_config()  # raises on an unknown kind or a bad size range


def open_data(data: str | os.PathLike | Dataset | None) -> Dataset:
    """The dataset a config names (None: the demo preset, generated once and cached)."""
    if data is None:
        from main_env.data.generate import ensure_preset

        return Dataset(ensure_preset("demo"))
    return data if isinstance(data, Dataset) else Dataset(data)


def open_model(model: str | os.PathLike | MAIN | None) -> MAIN:
    """The MAIN a config names: a module (put in eval mode), a checkpoint stem, or None for
    the shipped one. Any other model is refused: the environment fuses with MAIN."""
    import torch

    from main_env.models.main import MAIN

    if isinstance(model, MAIN):
        return model.eval()
    if isinstance(model, torch.nn.Module):
        raise ConfigError(f"model is a {type(model).__name__}; the environment fuses with "
                          f"MAIN (pass a MAIN module or a MAIN checkpoint)")
    from main_env.models.checkpoint import load_checkpoint, shipped_checkpoint

    stem = shipped_checkpoint("main") if model is None else model
    loaded, _ = load_checkpoint(stem)
    if not isinstance(loaded, MAIN):
        raise ConfigError(f"model {stem} is a {loaded.variant} checkpoint; the environment "
                          f"fuses with MAIN")
    return loaded


def compute_reward(cfg: EnvConfig, frame, region, frame_local, region_local,
                   received) -> np.ndarray:
    """The reward formula (``step`` and ``subset_rewards`` both use it): the fused output's
    mIoU over ``reward_region``, less the local-only output's for ``iou_gain``, less
    ``lambda_bytes`` per megabyte (10^6 bytes) received. Arrays broadcast together."""
    if cfg.reward_region == "degraded":
        value, base = region, region_local
    else:
        value, base = frame, frame_local
    score = value - base if cfg.reward == "iou_gain" else value
    return score - cfg.lambda_bytes * received / 1e6
