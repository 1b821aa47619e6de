"""BenchMARL's tasks over swarm_perception_v0: the paper's swarm and every scenario, for
BenchMARL's algorithms (MAPPO, IPPO, MASAC, QMIX, ...) and models.

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from main_env.wrappers.benchmarl import SwarmTask
    from policies.benchmarl import light_cnn

    task = SwarmTask.REGISTERED.get_task({"data": "DATA", "outcomes": "TABLE"})
    config = ExperimentConfig.get_from_yaml()
    config.loggers = ["csv"]  # its default also asks for wandb
    Experiment(task=task, algorithm_config=MappoConfig.get_from_yaml(),
               model_config=light_cnn(), critic_model_config=light_cnn(),
               seed=0, config=config).run()

``main-env policy benchmarl`` runs the same from the command line, and ``benchmarl:DIR``
evaluates what it learnt beside the other policies (docs/policies.md, "BenchMARL and
TorchRL").

A task's config is the environment's keywords (``EnvConfig``: ``data``, ``outcomes``,
``max_cycles``, ...; a scenario task adds its scenario's) and four of the view's:

- ``action_mode``: ``"joint"`` (the default) makes each drone's request one categorical
  choice among the 2^(N-1) subsets of its peers (``Discrete(32)`` for six drones; bit k
  of the choice asks peer k, in peer order). It is as expressive as the environment's
  ``MultiDiscrete([2] * (N-1))``, which BenchMARL's discrete algorithms do not take, but
  the 32 choices share nothing: asking {0, 1} is learnt apart from asking {0}.
  ``"single"`` is the environment's ``single_request``: ``Discrete(N)``, 0 asks nobody and
  k asks peer k-1; at most one peer a step, so a drone that needs two peers cannot get
  them.
- ``image_downsample`` (default 4): the image averaged over blocks of
  ``image_downsample`` x ``image_downsample`` pixels (32 x 32 from 128 x 128), and
  scaled to [0, 1] float32, channels last, as BenchMARL's CNN reads it (BenchMARL casts
  images without scaling them).
- ``geometry``: the geometric rule's per-peer shares and dirt share join the observation
  (``main_env.wrappers.views.GeometryObservations``; a registered swarm with ``observe_poses``).
- ``gate``: a drone whose own need map (``main_env.wrappers.views.need_map``) finds no dirty cell
  may only ask nobody (an ``action_mask``, which BenchMARL's algorithms apply). It reads
  nothing but the drone's own image, and it is what an outcome table of
  ``askers="needing"`` (the scenario tables) can answer: such a table holds every request
  only of the drones that judge themselves dirty.

Each drone observes ``{"image": float32 (H/p, W/p, 3), "vector": float32 (D,)}``:
``vector`` is every other entry of its observation (keys, poses, budget, feedback, need
map, shares) flattened and concatenated in the space's key order, the shape BenchMARL's
MLPs and the CNN's extra inputs take. There is no global state: the environment's
(N, H, W, 4) state is not a shape BenchMARL's critics take, so MAPPO's critic reads every
drone's observation instead.
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import gymnasium
import numpy as np
from benchmarl.environments.common import Task, TaskClass
from pettingzoo.utils.wrappers import BaseParallelWrapper
from torchrl.envs.libs.pettingzoo import PettingZooWrapper

from main_env import swarm_perception_v0
from main_env.env.scenarios import SCENARIOS
from main_env.errors import ConfigError
from main_env.models.registration import cell_stride
from main_env.wrappers.views import GeometryObservations, downsample_image, need_map

ACTION_MODES = ("joint", "single")
VIEW_KEYS = ("action_mode", "image_downsample", "geometry", "gate")
MIN_IMAGE_SIDE = 8  # BenchMARL's CNN (three 3 x 3 convolutions, no padding) needs > 6


def view_options(config: dict) -> tuple[dict, dict]:
    """(the environment's keywords, the view's options) of a task config, the view's
    checked: ConfigError naming a bad action mode or image downsampling (a run that
    )."""
    env = {k: v for k, v in config.items() if k not in VIEW_KEYS}
    view = {"action_mode": config.get("action_mode", "joint"),
            "image_downsample": config.get("image_downsample", 4),
            "geometry": bool(config.get("geometry", False)),
            "gate": bool(config.get("gate", False))}
    if view["action_mode"] not in ACTION_MODES:
        raise ConfigError(f"action_mode {view['action_mode']!r}: BenchMARL's algorithms take "
                          f"one of {', '.join(ACTION_MODES)} (a joint categorical over peer "
                          f"subsets, or a single request)")
    pool = view["image_downsample"]
    if isinstance(pool, bool) or not isinstance(pool, (int, np.integer)) or pool < 1:
        raise ConfigError(f"image_downsample must be a positive integer, got {pool!r}")
    if view["action_mode"] == "single":
        if env.get("single_request") is False:
            raise ConfigError("action_mode 'single' is the environment's single_request; "
                              "it contradicts single_request=False")
        env["single_request"] = True
    elif env.get("single_request"):
        raise ConfigError("action_mode 'joint' needs single_request=False (the default); "
                          "use action_mode='single' for single requests")
    return env, view


def flat_space(space: gymnasium.spaces.Dict, image_downsample: int) -> gymnasium.spaces.Dict:
    """The space of ``flat_observation``'s result; ConfigError for an image BenchMARL's
    CNN cannot take at this pool."""
    h, w, c = space["image"].shape
    if h % image_downsample or w % image_downsample:
        raise ConfigError(f"image_downsample {image_downsample} does not divide the {h} x {w} "
                          f"image; "
                          f"choose a divisor of {np.gcd(h, w)}")
    if min(h, w) // image_downsample < MIN_IMAGE_SIDE:
        raise ConfigError(f"image_downsample {image_downsample} leaves a {h // image_downsample} x "
                          f"{w // image_downsample} image; BenchMARL's CNN needs at least "
                          f"{MIN_IMAGE_SIDE} x {MIN_IMAGE_SIDE}")
    width = sum(int(np.prod(s.shape)) for k, s in space.spaces.items() if k != "image")
    return gymnasium.spaces.Dict({
        "image": gymnasium.spaces.Box(0.0, 1.0, (h // image_downsample, w // image_downsample, c),
                                      np.float32),
        "vector": gymnasium.spaces.Box(-np.inf, np.inf, (width,), np.float32)})


def flat_observation(obs: dict, space: gymnasium.spaces.Dict, image_downsample: int) -> dict:
    """One drone's observation as BenchMARL's models take it (the module docstring): the
    image downsampled as every view does it (``views.downsample_image``), in [0, 1]."""
    img = downsample_image(np.asarray(obs["image"]), image_downsample)
    vector = [np.asarray(obs[k], np.float32).ravel() for k in space.spaces if k != "image"]
    return {"image": img.astype(np.float32) * np.float32(1.0 / 255.0),
            "vector": np.concatenate(vector) if vector else np.zeros(0, np.float32)}


def gate_mask(obs: dict, choices: int, stride: int) -> np.ndarray:
    """int8 (choices,): every choice where the drone's own need map finds a dirty cell,
    else only 0 (ask nobody)."""
    mask = np.zeros(choices, np.int8)
    mask[0] = 1
    if need_map(obs, stride).any():
        mask[:] = 1
    return mask


def flat_observations(obs: dict, space: gymnasium.spaces.Dict, image_downsample: int,
                      gate_choices: int | None, stride: int) -> dict:
    """Every agent's ``flat_observation`` of ``obs`` ({agent: observation}); with
    ``gate_choices`` (the action count) also its ``action_mask`` (``gate_mask``)."""
    out = {a: flat_observation(o, space, image_downsample) for a, o in obs.items()}
    if gate_choices is not None:
        for a, o in obs.items():
            out[a]["action_mask"] = gate_mask(o, gate_choices, stride)
    return out


def request_bits(choice: int, peers: int) -> np.ndarray:
    """The environment's request (int8 (peers,)) for a joint choice: bit k asks peer k."""
    return ((int(choice) >> np.arange(peers)) & 1).astype(np.int8)


class FlatView(BaseParallelWrapper):
    """The environment as BenchMARL takes it: flat observations and, with
    ``action_mode="joint"``, one categorical request per drone (the module docstring)."""

    def __init__(self, env, action_mode: str = "joint", image_downsample: int = 4,
                 gate: bool = False) -> None:
        super().__init__(env)
        self.gate = gate
        if action_mode not in ACTION_MODES:
            raise ConfigError(f"action_mode {action_mode!r}: expected one of "
                              f"{', '.join(ACTION_MODES)}")
        self.action_mode = action_mode
        self.image_downsample = image_downsample
        a = env.possible_agents[0]
        self._inner = env.observation_space(a)
        self._obs_space = flat_space(self._inner, image_downsample)
        inner_action = env.action_space(a)
        self.peers = env.unwrapped.n - 1
        if action_mode == "joint":
            if not isinstance(inner_action, gymnasium.spaces.MultiDiscrete):
                raise ConfigError("action_mode 'joint' needs the environment's MultiDiscrete "
                                  "requests (single_request=False)")
            self._act_space = gymnasium.spaces.Discrete(2 ** self.peers)
        else:
            self._act_space = inner_action
        if gate:
            self._obs_space = gymnasium.spaces.Dict({
                **self._obs_space.spaces, "action_mask": gymnasium.spaces.Box(
                    0, 1, (int(self._act_space.n),), np.int8)})
        base = env.unwrapped
        self._stride = cell_stride(base.h, base.model.grid)

    def observation_space(self, agent: str):
        return self._obs_space

    def action_space(self, agent: str):
        return self._act_space

    def _flat(self, obs: dict) -> dict:
        return flat_observations(obs, self._inner, self.image_downsample,
                                 int(self._act_space.n) if self.gate else None, self._stride)

    def reset(self, seed=None, options=None):
        obs, infos = self.env.reset(seed=seed, options=options)
        return self._flat(obs), infos

    def step(self, actions):
        if self.action_mode == "joint":
            actions = {a: request_bits(np.asarray(c).item(), self.peers)
                       for a, c in actions.items()}
        obs, rewards, terms, truncs, infos = self.env.step(actions)
        return self._flat(obs), rewards, terms, truncs, infos


def make_view(config: dict, scenario: str | None = None) -> FlatView:
    """The FlatView of the environment a task config describes (``scenario``: the task's
    scenario, None for the paper's swarm)."""
    env_kw, view = view_options(config)
    if scenario is not None:
        env_kw["scenario"] = scenario
    env = swarm_perception_v0.parallel_env(**env_kw)
    if view["geometry"]:
        env = GeometryObservations(env)
    return FlatView(env, view["action_mode"], view["image_downsample"], view["gate"])


TASK_NAMES = {"DEFAULT": None, **{s.upper().replace("-", "_"): s for s in SCENARIOS}}


class SwarmTaskClass(TaskClass):
    """A swarm_perception_v0 task: ``DEFAULT`` (the paper's swarm) or a scenario."""

    @property
    def scenario(self) -> str | None:
        return TASK_NAMES[self.name]

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed, device
                    ) -> Callable:
        if continuous_actions:
            raise ConfigError("swarm_perception_v0's requests are discrete; set "
                              "prefer_continuous_actions=False or use a discrete "
                              "algorithm")
        config, scenario = copy.deepcopy(self.config), self.scenario
        make_view(config, scenario).close()  # a bad config fails here, not in a worker
        return lambda: PettingZooWrapper(env=make_view(config, scenario),
                                         categorical_actions=True, device=device,
                                         seed=seed, return_state=False)

    def supports_continuous_actions(self) -> bool:
        return False

    def supports_discrete_actions(self) -> bool:
        return True

    def has_render(self, env) -> bool:
        return False

    def max_steps(self, env) -> int:
        return int(env.env.unwrapped.config.max_cycles)

    def group_map(self, env) -> dict:
        return env.group_map

    def state_spec(self, env):
        return None

    def action_mask_spec(self, env):
        spec = self._only(env, "action_mask")
        return spec if any(len(spec[g].keys()) for g in self.group_map(env)) else None

    def _only(self, env, key: str):
        spec = env.observation_spec.clone()
        for group in self.group_map(env):
            for k in list(spec[group].keys()):
                if k != key:
                    del spec[group][k]
        return spec

    def observation_spec(self, env):
        return self._only(env, "observation")

    def info_spec(self, env):
        return self._only(env, "info")

    def action_spec(self, env):
        return env.full_action_spec

    @staticmethod
    def env_name() -> str:
        return "swarm_perception"


SwarmTask = Task("SwarmTask", list(TASK_NAMES), module=__name__)
SwarmTask.associated_class = staticmethod(lambda: SwarmTaskClass)
SwarmTask.__doc__ = """swarm_perception_v0's tasks: DEFAULT (the paper's swarm) and one per scenario
(REGISTERED, UNSEEN_DIRT, BAD_GPS, CONTENTION, FLAKY_LINKS, FAULTY_PEER)."""


def task(name: str, config: dict | None = None):
    """The BenchMARL task (a ``SwarmTaskClass``) for ``name``: ``default`` (the paper's
    swarm) or a scenario's name (``main-env env scenarios``); ConfigError naming the
    choices for any other."""
    key = name.upper().replace("-", "_")
    if key not in TASK_NAMES:
        raise ConfigError(f"unknown BenchMARL task {name!r}; expected one of "
                          f"{', '.join(['default', *SCENARIOS])}")
    view_options(dict(config or {}))  # refuse a bad view option before anything is built
    return SwarmTask[key].get_task(config=dict(config or {}))
