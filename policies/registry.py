"""The policy registry: every policy by name, and the weights the package ships.

The one place that knows every policy class, so ``base.py`` (the interface and the
baselines), ``handshake.py`` and ``sb3.py`` never import each other in a circle.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from main_env.errors import ConfigError
from policies.base import (
    AllComm,
    BestJoint,
    BestSubset,
    GroundTruth,
    NoComm,
    Oracle,
    Policy,
    RandomK,
)

_RANDOM = re.compile(r"^random(\d+)$")
_ORACLE = re.compile(r"^oracle(\d*)$")
_BEST = re.compile(r"^bestsubset(\d*)$")
_POSE = re.compile(r"^poseoverlap(\d*)$")
_JOINT = re.compile(r"^bestjoint$")
_GUARDED = re.compile(r"^guarded(\d*)(?::(.*))?$")
POLICIES = ("nocomm", "allcomm", "randomK", "poseoverlap[K]", "guarded[K][:OPTIONS]",
            "oracle[K]", "bestsubset[K]", "bestjoint", "handshake[:PATH]", "ppo[:PATH]",
            "suite:PATH", "subsetvalue:PATH", "benchmarl:PATH", "handshake-pose", "ppo-pose",
            "ppo-suite")
WEIGHTS_DIR = Path(__file__).parent / "weights"
# The shipped weights by name: the unregistered swarm's (the paper's learned alignment)
# and the registered swarm's (alignment "pose", broadcast poses, the geometric shares).
SHIPPED = {"ppo": ("ppo-lite", "policy.safetensors"),
           "handshake": ("handshake-lite", "handshake.safetensors"),
           "ppo-pose": ("ppo-pose", "policy.safetensors"),
           "handshake-pose": ("handshake-pose", "handshake.safetensors"),
           # the scenarios' learned policy (policies/suite.py), not told the scenario
           "ppo-suite": ("ppo-suite", "suite.safetensors")}


def shipped(kind: str) -> Path | None:
    """The folder of the ``kind`` (a name of ``SHIPPED``) policy shipped with the
    package, or None if the installed package has none."""
    folder, weights = SHIPPED[kind]
    d = WEIGHTS_DIR / folder
    return d if (d / weights).exists() else None


def make_policy(name: str, env: Any = None) -> Policy:
    """A policy by name: ``nocomm``, ``allcomm``, ``random1`` (any k), ``poseoverlap``
    (any k; a registered swarm's geometric rule, ``geometric.py``), ``oracle``,
    ``bestsubset``, ``handshake:PATH``, ``ppo:PATH``; bare ``handshake`` and ``ppo`` are
    the shipped ones, ``handshake-pose`` and ``ppo-pose`` the shipped registered ones.
    The privileged ``oracle[K]`` and ``bestsubset[K]`` need ``env``, whose ground truth
    they read (a ``GroundTruth`` handle of it)."""
    if name in SHIPPED:
        d = shipped(name)
        if d is None:
            raise ConfigError(f"policy {name!r}: this installation ships no {name} weights "
                              f"(expected {WEIGHTS_DIR / SHIPPED[name][0]}); give "
                              f"{name}:PATH")
        name = f"suite:{d}" if name == "ppo-suite" else f"{name.split('-')[0]}:{d}"
    if name == "nocomm":
        return NoComm()
    if name == "allcomm":
        return AllComm()
    if m := _RANDOM.match(name):
        return RandomK(int(m.group(1)))
    if m := _POSE.match(name):
        from policies.geometric import PoseOverlap

        return PoseOverlap(int(m.group(1) or 1))
    if m := _GUARDED.match(name):
        return _guarded(name, int(m.group(1) or 1), m.group(2))
    if m := _ORACLE.match(name) or _BEST.match(name) or _JOINT.match(name):
        if env is None:
            raise ConfigError(f"policy {name!r} reads ground truth (a bound, not a "
                              f"deployable policy): it is built only with its environment, "
                              f"make_policy({name!r}, env)")
        truth = GroundTruth(env)
        if m.re is _ORACLE:
            return Oracle(truth, int(m.group(1) or 1))
        if m.re is _JOINT:
            return BestJoint(truth)
        return BestSubset(truth, int(m.group(1)) if m.group(1) else None)
    if name.startswith("ppo:"):
        from policies.sb3 import PPOPolicy

        return PPOPolicy(name[4:])
    if name.startswith("suite:"):
        from policies.suite import SuitePolicy

        return SuitePolicy(name[len("suite:"):])
    if name.startswith("subsetvalue:"):
        from policies.subsetvalue import SubsetValuePolicy

        return SubsetValuePolicy(name[len("subsetvalue:"):])
    if name.startswith("benchmarl:"):
        from policies.benchmarl import BenchmarlPolicy

        return BenchmarlPolicy(name[len("benchmarl:"):])
    if name.startswith("handshake:"):
        from policies.handshake import HandshakePolicy

        return HandshakePolicy(name[len("handshake:"):])
    raise ConfigError(f"unknown policy {name!r}; known: {', '.join(POLICIES)}")


def _guarded(name: str, k: int, options: str | None) -> Policy:
    """``guarded[K][:min_confirm=C,backoff=B,min_share=S,min_dirt=D]`` (``guarded.py``)."""
    from policies.guarded import Guarded

    kinds = {"min_confirm": float, "backoff": int, "min_share": float, "min_dirt": float}
    kwargs = {}
    for item in filter(None, (options or "").split(",")):
        key, _, value = item.partition("=")
        if key not in kinds or not value:
            raise ConfigError(f"policy {name!r}: unknown option {item!r}; guarded takes "
                              f"{', '.join(f'{k}=VALUE' for k in kinds)}")
        try:
            kwargs[key] = kinds[key](value)
        except ValueError:
            raise ConfigError(f"policy {name!r}: {key} must be a number, got "
                              f"{value!r}") from None
    return Guarded(k, **kwargs)


_OPTION = re.compile(r"^[a-z_]+=")


def split_policies(text: str) -> list[str]:
    """The policy names of a comma-separated list, where a guarded rule's further options
    (``guarded:backoff=1,min_dirt=0.2``) stay with it: an item of the form ``key=value``
    after a ``guarded...:`` name is that name's option."""
    names: list[str] = []
    for item in text.split(","):
        if names and _OPTION.match(item) and _GUARDED.match(names[-1]) and ":" in names[-1]:
            names[-1] += "," + item
        else:
            names.append(item)
    return names


def check_policy(name: str) -> None:
    """Raise the ConfigError ``make_policy`` would for ``name``, without an environment
    (a privileged name is only parsed: it is built with its environment later)."""
    if not (_ORACLE.match(name) or _BEST.match(name) or _JOINT.match(name)):
        make_policy(name)
