"""BenchMARL's trainers on swarm_perception_v0's tasks (``main_env.wrappers.benchmarl``),
and the policy they learn (``benchmarl:DIR``): MAPPO or IPPO for a few lines of config,
run from ``main-env policy benchmarl`` or ``train(...)``, and evaluated beside the other
policies (docs/policies.md, "BenchMARL and TorchRL").
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from benchmarl.experiment import Callback

from main_env.errors import ConfigError
from main_env.files import (
    load_checkpoint_weights,
    read_checkpoint_record,
    save_checkpoint_files,
)
from main_env.wrappers.benchmarl import (
    flat_observations,
    flat_space,
    request_bits,
    task,
    view_options,
)
from policies.base import Policy

ALGORITHMS = ("mappo", "ippo")
RUN_FILE = "run.json"
#: The trained policy's checkpoint, ``DIR/policy.{safetensors,json}``
#: (``files.save_checkpoint_files``): its weights, and what rebuilds the module.
POLICY = "policy"
FORMAT = "main-env-benchmarl"


class _TimeUp(BaseException):
    """Stops a BenchMARL experiment at its time limit from inside a callback. A
    BaseException: BenchMARL's run() reports any Exception as a failure."""


class Progress(Callback):
    """Records each iteration's env steps, seconds and mean return (``log``ged as a JSON
    line where given), and stops the run at ``deadline`` (``time.monotonic``)."""

    def __init__(self, deadline: float | None = None, log=None) -> None:
        super().__init__()
        self.deadline, self.log = deadline, log
        self.rows: list[dict] = []

    def begin(self, n_agents: int) -> None:
        self.n_agents, self._last = n_agents, time.perf_counter()

    def on_batch_collected(self, batch) -> None:
        self._frames = batch.numel()
        ret = self.experiment.mean_return
        self._return = None if ret is None else float(ret)

    def on_train_end(self, training_td, group) -> None:
        now = time.perf_counter()
        seconds, self._last = now - self._last, now
        row = {"iteration": len(self.rows) + 1, "env_steps": int(self._frames),
               "seconds": seconds, "agent_steps_per_s": self.n_agents * self._frames / seconds,
               "episode_return_mean": self._return}
        self.rows.append(row)
        if self.log is not None:
            self.log(json.dumps(row))
        if self.deadline is not None and time.monotonic() >= self.deadline:
            raise _TimeUp


def _experiment(t, algo: str, out: Path, seed: int, frames: int, frames_per_batch: int,
                envs: int, lr: float, minibatch: int, epochs: int, callbacks: list):
    from benchmarl.algorithms import IppoConfig, MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig

    cfg = ExperimentConfig.get_from_yaml()
    cfg.prefer_continuous_actions = False
    cfg.max_n_frames = frames
    cfg.max_n_iters = None
    cfg.on_policy_collected_frames_per_batch = frames_per_batch
    cfg.on_policy_n_envs_per_worker = envs
    cfg.on_policy_minibatch_size = min(minibatch, frames_per_batch)
    cfg.on_policy_n_minibatch_iters = epochs
    cfg.lr = lr
    cfg.gamma = 0.9  # as the project's PPO routes
    cfg.evaluation = False  # evaluated with `policy eval`, beside the other policies
    cfg.render = False
    cfg.loggers = ["csv"]
    cfg.create_json = False
    cfg.save_folder = str(out)
    cfg.checkpoint_at_end = False
    algorithm = (MappoConfig if algo == "mappo" else IppoConfig).get_from_yaml()
    return Experiment(task=t, algorithm_config=algorithm, model_config=light_cnn(),
                      critic_model_config=light_cnn(), seed=seed, config=cfg,
                      callbacks=callbacks)


def light_cnn():
    """BenchMARL's CNN at the size of the SB3 route's image branch: two strided
    convolutions (16 5 x 5 / 2, 32 3 x 3 / 2, padded) and its 32-unit MLP; about 0.6M
    multiply-adds per 32 x 32 image, where its default (three 32-channel 3 x 3
    convolutions at stride 1) takes 14M, which on 2 cores makes each iteration minutes."""
    from benchmarl.models.cnn import CnnConfig

    cnn = CnnConfig.get_from_yaml()
    cnn.cnn_num_cells = [16, 32]
    cnn.cnn_kernel_sizes = [5, 3]
    cnn.cnn_strides = [2, 2]
    cnn.cnn_paddings = [2, 1]
    return cnn


def train(task_name: str, config: dict, out, algo: str = "mappo",
          minutes: float | None = None, frames: int = 1_000_000,
          frames_per_batch: int = 1200, envs: int = 4, seed: int = 0, lr: float = 3e-4,
          minibatch: int = 400, epochs: int = 10, log=print) -> dict:
    """Train BenchMARL's ``algo`` (mappo or ippo, ``light_cnn`` for actor and critic) on the
    task ``task_name`` with ``config`` until ``frames`` env steps or ``minutes`` pass.
    Writes ``out``/policy.safetensors and its record policy.json (the trained policy's
    weights, and what rebuilds its module: ``benchmarl:OUT``) and ``out``/run.json (what
    ran, and agent-steps/s per iteration); returns run.json's record. BenchMARL's
    defaults, except: batches of ``frames_per_batch`` env steps from ``envs``
    environments, ``epochs`` passes of ``minibatch``, ``lr``, gamma 0.9 (as the
    project's PPO), and no evaluation rollouts of its own."""
    from main_env.files import atomic_write_json

    if algo not in ALGORITHMS:
        raise ConfigError(f"unknown BenchMARL algorithm {algo!r}; expected one of "
                          f"{', '.join(ALGORITHMS)}")
    t = task(task_name, config)
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    deadline = None if minutes is None else time.monotonic() + 60 * minutes
    start = time.perf_counter()

    progress = Progress(deadline, log)
    experiment = _experiment(t, algo, out, seed, frames, frames_per_batch, envs, lr,
                             minibatch, epochs, [progress])
    n_agents = sum(len(v) for v in experiment.group_map.values())
    progress.begin(n_agents)
    try:
        experiment.run()
    except _TimeUp:
        experiment.close()
    seconds = time.perf_counter() - start
    _, view = view_options(dict(config))
    group = next(iter(experiment.group_map))
    build = {"task": task_name, "config": _jsonable(config), "algorithm": algo,
             "seed": seed, "frames_per_batch": frames_per_batch, "envs": envs,
             "minibatch": minibatch, "view": view, "group": group}
    save_checkpoint_files(out / POLICY, experiment.policy, FORMAT, build)
    rows = progress.rows
    steps = sum(r["env_steps"] for r in rows)
    record = {"task": task_name, "algorithm": algo, "seed": seed,
              "config": {k: str(v) for k, v in dict(config).items()},
              "view": view, "group": group, "agents": experiment.group_map[group],
              "env_steps": steps, "agent_steps": n_agents * steps, "seconds": seconds,
              "agent_steps_per_s": n_agents * steps / seconds if seconds else 0.0,
              "iterations": rows}
    atomic_write_json(out / RUN_FILE, record)
    return record


def _jsonable(config: dict) -> dict:
    """A task config as a record holds it: paths as strings, tuples as lists."""
    out = {}
    for k, v in dict(config).items():
        if isinstance(v, Path):
            v = str(v)
        elif isinstance(v, tuple):
            v = list(v)
        try:
            json.dumps(v)
        except TypeError:
            raise ConfigError(f"BenchMARL task option {k}={v!r} cannot be recorded in its "
                              f"checkpoint; give it as a string, number or list") from None
        out[k] = v
    return out


def rebuilt_policy(directory) -> tuple:
    """(the policy module of a run ``train`` wrote, in eval mode, its record): BenchMARL
    builds the module for the recorded task, algorithm and seed, then takes the saved
    weights (nothing is unpickled). The run's dataset must be where it was."""
    import tempfile

    d = Path(directory)
    doc = read_checkpoint_record(d / POLICY, FORMAT, "BenchMARL policy",
                                 "train one with `main-env policy benchmarl`")
    t = task(doc["task"], doc["config"])
    with tempfile.TemporaryDirectory() as tmp:
        experiment = _experiment(t, doc["algorithm"], Path(tmp), doc["seed"], 0,
                                 doc["frames_per_batch"], doc["envs"], 3e-4,
                                 doc["minibatch"], 1, [])
        module = load_checkpoint_weights(d / POLICY, experiment.policy, doc,
                                         "BenchMARL policy")
        experiment.close()
    return module, doc


class BenchmarlPolicy(Policy):
    """A policy ``train`` wrote (``benchmarl:DIR``), acting deterministically (the mode
    of its categorical) on the environment's own observations: each step they are viewed
    as in training (``flat_observation``, and the geometric entries with ``geometry``).
    Its module is rebuilt by BenchMARL and given the saved weights (``rebuilt_policy``)."""

    name = "benchmarl"

    def __init__(self, directory) -> None:
        d = Path(directory)
        self.module, self.record = rebuilt_policy(d)
        self.view = view_options(self.record["view"])[1]
        self.group = self.record["group"]
        self.name = f"benchmarl:{d}"
        self._cache: dict = {}

    def reset(self, env, seed=None) -> None:
        from main_env.wrappers.views import geometry_space

        self.env = env
        self.n = env.n
        space = env.observation_space(env.possible_agents[0])
        if self.view["geometry"]:
            from main_env.wrappers.views import check_geometry

            check_geometry(env, self.name)
            space = geometry_space(space)
        single = self.view["action_mode"] == "single"
        if single != bool(env.single_request):
            raise ConfigError(f"{self.name} was trained with action_mode "
                              f"{self.view['action_mode']!r}; this swarm has "
                              f"single_request={env.single_request}")
        self._space = space
        width = flat_space(space, self.view["image_downsample"])["vector"].shape[0]
        want = self._vector_width()
        if want is not None and want != width:
            raise ConfigError(f"{self.name} was trained on task {self.record['task']!r} with "
                              f"{self.record['config']}: its observations hold {want} numbers "
                              f"beside the image, this swarm's {width}")

    def _vector_width(self) -> int | None:
        """The width of the ``vector`` its network was built for (BenchMARL's models keep
        their input spec), or None where no module says."""
        for m in self.module.modules():
            spec = getattr(m, "input_spec", None)
            if spec is not None and (self.group, "observation", "vector") in spec.keys(True):
                return int(spec[self.group, "observation", "vector"].shape[-1])
        return None

    def act_all(self, obs: dict, infos: dict | None = None) -> dict:
        import torch
        from tensordict import TensorDict
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        agents = list(self.env.possible_agents)
        rows = {a: obs[a] for a in agents if a in obs}
        if self.view["geometry"]:
            from main_env.wrappers.views import with_geometry

            rows = with_geometry(self.env, rows, self._cache)
        gate = None
        if self.view.get("gate"):
            gate = 2 ** (self.n - 1) if self.view["action_mode"] == "joint" else self.n
        flat = flat_observations(rows, self._space, self.view["image_downsample"], gate,
                                 self.env.cell_stride)
        n = len(agents)
        blank = {k: np.zeros_like(v) for k, v in next(iter(flat.values())).items()}
        if "action_mask" in blank:
            blank["action_mask"][0] = 1  # an absent drone may only ask nobody
        batch = {k: torch.as_tensor(np.stack([flat.get(a, blank)[k] for a in agents]))
                 for k in blank}
        mask = batch.pop("action_mask", None)
        group = {"observation": TensorDict(batch, [n])}
        if mask is not None:
            group["action_mask"] = mask.bool()
        td = TensorDict({self.group: TensorDict(group, [n])}, [])
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            choice = self.module(td)[self.group, "action"].numpy().reshape(n)
        peers = self.n - 1
        if self.view["action_mode"] == "single":
            return {a: np.int64(choice[i]) for i, a in enumerate(agents) if a in obs}
        return {a: request_bits(choice[i], peers) for i, a in enumerate(agents) if a in obs}
