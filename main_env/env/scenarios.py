"""Scenarios: compositions of the environment's plug-ins and options in which the drones'
poses do not tell them whom to ask.

A scenario is a set of ``EnvConfig`` options (plug-ins among them: a ``link_model``), the
option it exists for (``hides``: the variable a drone cannot observe, which a keyword
may not change) and what a drone cannot see there. ``parallel_env(scenario=
"unseen-dirt")`` builds a named one; ``scenario=`` also takes a ``Scenario`` a user's
script defines, or its module path (``"my_pkg.scenarios:MINE"`` or
``"path/to/file.py:MINE"``, as the CLI's ``--scenario`` does; docs/extending.md).
Keyword arguments override its other options (with a ``ScenarioOverrideWarning``: the
keyword wins), and ``main-env env scenarios`` lists the named ones. The default
``parallel_env()`` is no scenario: the paper's unregistered swarm, unchanged.

Every scenario is a registered swarm at 0.2 m / 0.2 degrees of pose noise unless it says
otherwise, whose drones broadcast their pose estimates with their keys
(``observe_poses``), judge their dirty cells with the shipped learned need map
(``need_map="learned"``) and observe what their last replies did (``observe_feedback``),
with ``lambda_bytes=0.01`` and pools of 8 degradation variants and 8 pose draws per
episode. docs/environment.md ("Scenarios") says what each hides and why
a rule on poses and the noise detector cannot see it.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from main_env.errors import ConfigError


class ScenarioOverrideWarning(UserWarning):
    """A keyword argument replaced one of a scenario's options (the keyword wins)."""


#: What every scenario shares (each may replace any of it).
BASE = {"alignment": "pose", "pose_noise": (0.2, 0.2), "observe_poses": True,
        "observe_feedback": True, "need_map": "learned", "lambda_bytes": 0.01,
        "degradation_pool": 8, "pose_noise_pool": 8}

#: The degradation kinds ``unseen-dirt`` draws among.
ALL_KINDS = ("noise", "blur", "fog", "blackout", "smudge")


@dataclass(frozen=True)
class Scenario:
    """A named configuration: its ``options`` (on top of ``BASE``; plug-ins such as a
    ``link_model`` among them), the option it exists for (``hides``; None: it hides
    nothing) and what a drone cannot see there (``hidden``)."""

    name: str
    summary: str
    hides: str | None
    hidden: str
    options: dict = field(default_factory=dict)

    @property
    def simulated_link(self) -> bool:
        """Whether its link is one only the environment simulates (the swarm runtime
        cannot fly it: ``config.simulated_parts``)."""
        from main_env.env.config import EnvConfig, simulated_parts

        return bool(simulated_parts(EnvConfig(**self.config)))

    @property
    def config(self) -> dict:
        """Every option the scenario sets (``BASE`` and its own)."""
        return {**BASE, **self.options}

    @property
    def alignment(self) -> str:
        """The name of the scenario's aligner (its ``alignment``, a name or an
        ``Aligner``)."""
        a = self.config["alignment"]
        return a if isinstance(a, str) else a.name

    @property
    def send(self) -> str:
        return self.config.get("send", "all")


SCENARIOS: dict[str, Scenario] = {s.name: s for s in (
    Scenario("registered", "the registered swarm: one drone with noise on its lens",
             None, "nothing a pose does not carry: the geometric rule reaches the Oracle "
             "here (the reference point)"),
    Scenario("unseen-dirt", "one drone's lens dirty with a kind drawn per drone and pool "
             "variant among noise, blur, fog, blackout and smudge, of varying size",
             "degradation", "which kind of dirt the drone has and where: the noise "
             "detector finds only noise, and a pose says nothing of a lens",
             {"degradation": ALL_KINDS, "degradation_size": (0.2, 0.6), "send": "needed"}),
    Scenario("bad-gps", "one or two drones per pose draw with a bad pose estimate "
             "(3-5 m and 3-5 degrees), not announced", "bad_pose_drones",
             "whose broadcast pose is wrong: every pose looks alike on the wire, and a "
             "wrong one puts a peer's cells in the wrong place",
             {"alignment": "pose+learned", "bad_pose_drones": (1, 2),
              "bad_pose_noise": (3.0, 5.0)}),
    Scenario("contention", "three dirty drones share a swarm budget of two replies a "
             "step, served in an order drawn each step", "swarm_replies",
             "what the other drones ask for: greedy requests collide on the shared "
             "channel, and the best joint allocation needs what each reply would "
             "bring each drone",
             {"degraded_agents": 3, "swarm_replies": 2, "grant_order": "random",
              "send": "needed"}),
    Scenario("flaky-links", "every link loses messages in bursts (Gilbert-Elliott: a "
             "third of the links bad at a time, bursts of 10 steps on average)",
             "gilbert_elliott", "which links are in a bad spell: only a drone's own "
             "replies (and their absence) tell it, step after step",
             {"gilbert_elliott": (0.05, 0.1, 0.02, 0.95), "send": "needed"}),
    Scenario("faulty-peer", "one clean peer per episode sends its own real features from "
             "8-16 steps away behind a valid header and its current geometry",
             "faulty_drones", "which peer's features are stale: its key, pose and "
             "geometry are right, only what its cells show is not",
             {"faulty_drones": 1, "fault_kind": "stale"}),
)}


def scenario(spec) -> Scenario:
    """The scenario ``spec`` names: a ``Scenario`` itself, the name of a registered one
    (``SCENARIOS``), or a module path to a user's own, ``"package.module:NAME"`` or
    ``"path/to/file.py:NAME"`` (the file is imported once per process). ConfigError
    names the registered ones, or what the path lacks."""
    if isinstance(spec, Scenario):
        return spec
    if not isinstance(spec, str):
        raise ConfigError(f"scenario must be a Scenario, a scenario's name (one of "
                          f"{sorted(SCENARIOS)}) or a module path MODULE:NAME, got {spec!r}")
    if spec in SCENARIOS:
        return SCENARIOS[spec]
    if ":" not in spec:
        raise ConfigError(f"unknown scenario {spec!r}; expected one of {sorted(SCENARIOS)} "
                          f"or a module path (package.module:NAME, path/to/file.py:NAME)")
    where, _, attr = spec.rpartition(":")
    found = getattr(_import(where, spec), attr, None)
    if not isinstance(found, Scenario):
        raise ConfigError(f"scenario {spec!r}: {where} holds no Scenario called {attr!r} "
                          f"(found {type(found).__name__})")
    return found


def _import(where: str, spec: str):
    """The module of a scenario's module path: a file (``*.py``, imported under a name
    made from its resolved path, once) or an importable module."""
    if where.endswith(".py"):
        path = Path(where).resolve()
        if not path.is_file():
            raise ConfigError(f"scenario {spec!r}: no file {path}")
        name = "main_env_user_" + hashlib.sha1(str(path).encode()).hexdigest()[:12]
        if name not in sys.modules:
            loader = importlib.util.spec_from_file_location(name, path)
            module = importlib.util.module_from_spec(loader)
            sys.modules[name] = module  # (dataclasses resolve their module while built)
            try:
                loader.loader.exec_module(module)
            except BaseException:
                del sys.modules[name]
                raise
        return sys.modules[name]
    try:
        return importlib.import_module(where)
    except ImportError as e:
        raise ConfigError(f"scenario {spec!r}: cannot import {where} ({e})") from None


def scenario_name(spec) -> str | None:
    """A scenario's name as messages and results files give it (None: no scenario): the
    spec itself where it is a string (a registered name or a module path), else the
    ``Scenario``'s own name."""
    if spec is None or isinstance(spec, str):
        return spec
    return scenario(spec).name


def _same(a, b) -> bool:
    """Whether two option values are one (tuples and lists alike, and a value as a
    results file writes it, a string)."""
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b or (isinstance(a, str) != isinstance(b, str) and str(a) == str(b))


def apply_scenario(kwargs: dict) -> dict:
    """The environment's keyword arguments with their ``scenario``'s options filled in
    (unchanged without one). A keyword that sets the option the scenario hides to
    another value raises ConfigError naming it; one that replaces another option wins,
    with a ``ScenarioOverrideWarning`` saying which."""
    spec = kwargs.get("scenario")
    if spec is None:
        return dict(kwargs)
    s = scenario(spec)
    name = s.name
    merged = dict(s.config)
    for key, value in kwargs.items():
        if key in merged and _same(value, merged[key]):
            continue  # the scenario's own value (a results file's string form alike)
        if key in merged and key == s.hides:
            raise ConfigError(f"scenario {name!r} exists to hide {key} (its value is "
                              f"{merged[key]!r}); {key}={value!r} would change what it "
                              f"hides: drop the keyword, or build the environment without "
                              f"scenario=")
        if key in merged:
            warnings.warn(f"{key}={value!r} replaces {key}={merged[key]!r} of scenario "
                          f"{name!r} (the keyword wins)", ScenarioOverrideWarning,
                          stacklevel=3)
        merged[key] = value
    return merged


def describe() -> list[dict]:
    """One row per scenario: its name, alignment, send mode, what it hides and its
    summary (``main-env env scenarios``)."""
    return [{"name": s.name, "alignment": s.alignment, "send": s.send,
             "hides": s.hides or "-", "runtime": "no (simulated link)" if s.simulated_link
             else "without feedback", "summary": s.summary, "hidden": s.hidden}
            for s in SCENARIOS.values()]
