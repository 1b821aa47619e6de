"""Ray RLlib's PPO on swarm_perception_v0: a shared policy trained by env runners in
their own processes, on this machine or on a Ray cluster.

RLlib's own PettingZoo wrapper carries the environment (``main_env.wrappers.rllib``); every
drone maps to one RLModule (parameter sharing, as in the SB3 route). The module reuses
the SB3 route's features extractor (``SwarmExtractor``: a small CNN on the image, an MLP
on the keys and their products with the agent's own key, the budget), so both engines
train the same network on the same observation. Ray is an optional extra:
``pip install main-env[rllib]``.

    from policies.rllib import train
    train({"data": "DATA"}, "runs/rllib", iterations=10, env_runners=2)

``address`` ("auto", or "ray://HOST:10001") runs the same on a cluster; each env runner
then needs the dataset at the same path (or the demo preset, recorded on first use).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import gymnasium
import torch
from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.core.columns import Columns
from ray.rllib.core.distribution.torch.torch_distribution import TorchMultiCategorical
from ray.rllib.core.rl_module.apis import ValueFunctionAPI
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.core.rl_module.torch import TorchRLModule
from torch import nn

from main_env.files import atomic_write_json
from main_env.wrappers.rllib import ENV_NAME
from policies.extractor import SwarmExtractor

POLICY = "shared"


class SwarmRLModule(TorchRLModule, ValueFunctionAPI):
    """The shared actor-critic: SwarmExtractor (with ``geometry`` where the observation
    holds the geometric rule's entries), then a 64-unit head each for the action logits
    and the value (SB3 route's ``net_arch``)."""

    def setup(self) -> None:
        cnn = int(self.model_config.get("cnn", 16))
        key_hidden = int(self.model_config.get("key_hidden", 32))
        self.extractor = SwarmExtractor(self.observation_space, cnn=cnn, key_hidden=key_hidden,
                                        geometry="peer_overlap" in self.observation_space)
        space = self.action_space
        if isinstance(space, gymnasium.spaces.MultiDiscrete):
            logits = int(sum(space.nvec))
            self.action_dist_cls = TorchMultiCategorical.get_partial_dist_cls(
                space=space, input_lens=[int(n) for n in space.nvec])
        elif isinstance(space, gymnasium.spaces.Discrete):
            logits = int(space.n)
        else:
            raise TypeError(f"SwarmRLModule: unsupported action space {space}; expected "
                            f"MultiDiscrete or Discrete")
        width = self.extractor.features_dim
        self.pi = nn.Sequential(nn.Linear(width, 64), nn.Tanh(), nn.Linear(64, logits))
        self.vf = nn.Sequential(nn.Linear(width, 64), nn.Tanh(), nn.Linear(64, 1))

    def _embed(self, batch: dict) -> torch.Tensor:
        obs = dict(batch[Columns.OBS])
        obs["image"] = obs["image"].float() / 255.0  # SB3 scales image spaces; RLlib not
        return self.extractor(obs)

    def _forward(self, batch: dict, **kwargs) -> dict:
        return {Columns.ACTION_DIST_INPUTS: self.pi(self._embed(batch))}

    def _forward_train(self, batch: dict, **kwargs) -> dict:
        emb = self._embed(batch)
        return {Columns.ACTION_DIST_INPUTS: self.pi(emb), Columns.EMBEDDINGS: emb}

    def compute_values(self, batch: dict, embeddings=None) -> torch.Tensor:
        if embeddings is None:
            embeddings = self._embed(batch)
        return self.vf(embeddings).squeeze(-1)


def build_config(env_config: dict, env_runners: int = 2, fragment: int = 32,
                 batch: int | None = None, seed: int = 0, lr: float = 3e-4,
                 num_epochs: int = 4, minibatch: int = 128) -> PPOConfig:
    """PPO with every drone on the shared module; ``env_runners`` sampling processes,
    each collecting ``fragment`` env steps (x N agents) per iteration."""
    batch = batch or max(1, env_runners) * fragment
    return (
        PPOConfig()
        .environment(ENV_NAME, env_config=dict(env_config))
        .multi_agent(policies={POLICY},
                     policy_mapping_fn=lambda agent_id, *args, **kwargs: POLICY)
        .rl_module(rl_module_spec=MultiRLModuleSpec(
            rl_module_specs={POLICY: RLModuleSpec(module_class=SwarmRLModule)}))
        .env_runners(num_env_runners=env_runners, rollout_fragment_length=fragment,
                     num_cpus_per_env_runner=1,
                     # A cold step runs MAIN for every request (seconds, not ms).
                     sample_timeout_s=1800)
        .training(train_batch_size_per_learner=batch, minibatch_size=min(minibatch, batch),
                  num_epochs=num_epochs, lr=lr, gamma=0.9, lambda_=0.9, entropy_coeff=0.01)
        .debugging(seed=seed)
    )


def train(env_config: dict, out: str | os.PathLike, iterations: int = 1,
          env_runners: int = 2, address: str | None = None, fragment: int = 32,
          seed: int = 0, log=print) -> dict:
    """Train ``iterations`` PPO iterations; resume from ``out`` if it holds a checkpoint.
    Writes the RLlib checkpoint and ``out``/run.json (samples/s per iteration)."""
    import ray

    out = Path(out).resolve()
    if not ray.is_initialized():
        # Locally, reserve a logical CPU per env runner plus the driver even on 2 cores
        # (RLlib schedules by logical CPUs; the OS shares the real ones).
        ray.init(address=address, include_dashboard=False, log_to_driver=False,
                 num_cpus=None if address else env_runners + 1)
    algo = build_config(env_config, env_runners, fragment, seed=seed).build_algo()
    run_path = out / "run.json"
    history = []
    if (out / "rllib_checkpoint.json").exists():
        algo.restore_from_path(str(out))
        if run_path.exists():
            history = json.loads(run_path.read_text()).get("iterations", [])
    try:
        for _ in range(iterations):
            t0 = time.perf_counter()
            result = algo.train()
            seconds = time.perf_counter() - t0
            runners = result.get("env_runners", {})
            steps = runners.get("num_env_steps_sampled", 0)
            per_agent = runners.get("num_agent_steps_sampled")
            agent_steps = sum(per_agent.values()) if isinstance(per_agent, dict) else steps
            row = {"iteration": len(history) + 1, "seconds": seconds,
                   "env_steps": int(steps), "agent_steps": int(agent_steps),
                   "agent_steps_per_s": agent_steps / seconds if seconds else 0.0,
                   "episode_return_mean": runners.get("episode_return_mean")}
            history.append(row)
            log(json.dumps(row))
        out.mkdir(parents=True, exist_ok=True)
        algo.save_to_path(str(out))
        doc = {"env_config": {k: str(v) for k, v in dict(env_config).items()},
               "env_runners": env_runners, "fragment": fragment, "seed": seed,
               "iterations": history}
        atomic_write_json(run_path, doc)
    finally:
        algo.stop()
    return doc
