"""Learned keys and queries: what a drone broadcasts about its view, and what a receiver
compares its peers' keys against (Who2com's key/query split, learned here for MAIN).

The pooled key the environment sends by default is the encoder's feature map averaged to
one vector: a class histogram that says little about *where* a drone looks. A ``KeyNet``
has two small heads on the same feature map (K x H/4 x W/4): the **key head** (run by the
sender; its ``key_dim`` numbers are the key message) and the **query head** (run by the
receiver on its own, possibly degraded, features; never sent). Each head pools the map
``pool`` x ``pool``, runs two 3x3 convolutions and keeps the channel-wise mean and max, so
it sees the layout of the view, not only its average. ``score(q, k)`` =
<q, k> / sqrt(key_dim) + b predicts MAIN's gain from fusing that one peer, in units of
10 mIoU points over the reward region.

It is trained with MAIN fixed, on the training split's outcome table (``main-env model
keys``): per (timestep, degraded configuration, receiver, peer) the table holds the exact
region mIoU with that peer's features and without any, so the target is MAIN's own gain,
not a proxy. Clean receivers are in the data too (their gain is about 0), so the query also
learns *when* asking pays. A checkpoint records the MAIN it was trained for (fingerprint),
and an environment with another MAIN refuses it.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from main_env.errors import CheckpointError
from main_env.files import (
    load_checkpoint_weights,
    read_checkpoint_record,
    save_checkpoint_files,
)

FORMAT = "main-env-keys"
VERSION = 1
WEIGHTS_DIR = Path(__file__).with_name("weights")
GAIN_SCALE = 10.0  # the score's unit, in mIoU points


@dataclass(frozen=True)
class KeyConfig:
    channels: int  # MAIN's feature channels (the heads' input)
    key_dim: int = 16  # numbers per key (and per query)
    hidden: int = 64
    pool: int = 4  # the feature map is average-pooled pool x pool first
    pooled_path: bool = False  # the output layers also read the map's mean (the pooled key)


def _head(cfg: KeyConfig) -> nn.Sequential:
    h = cfg.hidden
    return nn.Sequential(
        nn.BatchNorm2d(cfg.channels),
        nn.Conv2d(cfg.channels, h, 3, padding=1), nn.ReLU(),
        nn.Conv2d(h, h, 3, stride=2, padding=1), nn.ReLU())


class KeyNet(nn.Module):
    def __init__(self, cfg: KeyConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.key_head, self.query_head = _head(cfg), _head(cfg)
        width = 2 * cfg.hidden + (cfg.channels if cfg.pooled_path else 0)
        self.key_out = nn.Linear(width, cfg.key_dim)
        self.query_out = nn.Linear(width, cfg.key_dim)
        self.bias = nn.Parameter(torch.zeros(()))

    def _summary(self, head: nn.Module, x: torch.Tensor) -> torch.Tensor:
        """The head's channel-wise mean and max over space (and, with ``pooled_path``, the
        input map's own mean: what the pooled key is)."""
        y = head(x)
        parts = [y.mean((2, 3)), y.amax((2, 3))]
        if self.cfg.pooled_path:
            parts.append(x.mean((2, 3)))
        return torch.cat(parts, 1)

    def pool(self, f: torch.Tensor) -> torch.Tensor:
        """Feature maps (B, K, h, w) as both heads read them: float32, pooled."""
        return nn.functional.avg_pool2d(f.float(), self.cfg.pool)

    def keys(self, f: torch.Tensor, pooled: bool = False) -> torch.Tensor:
        """Feature maps (B, K, h, w) (already ``pool``-ed with ``pooled``) -> keys float32
        (B, key_dim)."""
        x = f.float() if pooled else self.pool(f)
        return self.key_out(self._summary(self.key_head, x))

    def queries(self, f: torch.Tensor, pooled: bool = False) -> torch.Tensor:
        """Feature maps (B, K, h, w) -> queries float32 (B, key_dim), as ``keys``."""
        x = f.float() if pooled else self.pool(f)
        return self.query_out(self._summary(self.query_head, x))

    def score(self, q: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """Queries (B, D) and keys (B, P, D) -> predicted gains (B, P), in GAIN_SCALE
        points."""
        return torch.einsum("bd,bpd->bp", q, k) / self.cfg.key_dim ** 0.5 + self.bias


def save_keys(stem: str | os.PathLike, net: KeyNet, main_fingerprint: str,
              meta: dict | None = None, half: bool = False) -> Path:
    """Write the weights (float16 with ``half``) and a record naming the config, the MAIN
    it was trained for and ``meta``."""
    return save_checkpoint_files(stem, net, FORMAT, {
        "config": dataclasses.asdict(net.cfg), "main": main_fingerprint, **(meta or {})},
        VERSION, half)


def load_keys(stem: str | os.PathLike, main_fingerprint: str | None = None,
              channels: int | None = None) -> tuple[KeyNet, dict]:
    """(KeyNet in eval mode, its record). Refuses a torn pair, another format, and (when
    given) another MAIN or feature width, naming the field."""
    doc = read_checkpoint_record(stem, FORMAT, "key model",
                                 "make one with `main-env model keys`", VERSION)
    cfg = KeyConfig(**doc["config"])
    if channels is not None and cfg.channels != channels:
        raise CheckpointError(f"key model {stem} reads channels={cfg.channels} feature "
                              f"maps; this MAIN makes {channels}")
    if main_fingerprint is not None and doc.get("main") != main_fingerprint:
        raise CheckpointError(f"key model {stem} was trained for the MAIN with fingerprint "
                              f"main={str(doc.get('main'))[:12]}; this environment's MAIN is "
                              f"{main_fingerprint[:12]} (train keys for it with `main-env "
                              f"model keys`)")
    return load_checkpoint_weights(stem, KeyNet(cfg), doc, "KeyNet"), doc


def shipped_keys(size: str = "lite") -> Path:
    return WEIGHTS_DIR / f"keys-{size}"
