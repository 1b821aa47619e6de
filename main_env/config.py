"""Helpers shared by every component's frozen-dataclass configuration.

``build_config`` is the one place that turns keyword arguments into a config and rejects
unknown keys with the list of valid ones (as VMAS checks every kwarg was consumed).
"""

from __future__ import annotations

import dataclasses
import hashlib
from typing import Any, TypeVar

import numpy as np

from main_env.errors import ConfigError

T = TypeVar("T")


def build_config(cls: type[T], values: dict[str, Any] | None = None, **kwargs: Any) -> T:
    """Build the frozen dataclass ``cls`` from ``values`` and ``kwargs``.

    Raises ConfigError naming each unknown key and listing the valid ones.
    """
    merged = dict(values or {})
    merged.update(kwargs)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(merged) - set(names))
    if unknown:
        raise ConfigError(
            f"unknown {cls.__name__} key(s) {unknown}; valid keys are {sorted(names)}"
        )
    return cls(**merged)


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """A JSON-friendly dict of a (possibly nested) config dataclass; tuples become lists."""
    return json_friendly(dataclasses.asdict(cfg))


def json_friendly(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): json_friendly(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_friendly(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def stable_hash(obj: Any) -> int:
    """A 31-bit hash of ``repr(obj)`` that is the same in every process (``hash()`` of a
    string is salted per process, so it must never seed anything)."""
    digest = hashlib.sha256(repr(obj).encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


def derive_rng(seed: int, *keys: int) -> np.random.Generator:
    """An independent Generator for ``(seed, *keys)``.

    SeedSequence spawn keys give statistically independent streams, so episode 3 of seed 7
    is the same whatever order (or process) the episodes are generated in.
    """
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=tuple(keys)))
