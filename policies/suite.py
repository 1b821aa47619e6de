"""``suite``: a learned who-to-ask policy for the scenarios, per peer, permutation
equivariant and recurrent, trained from outcome tables.

What it reads is what ``guarded`` (``guarded.py``) reads, per peer in peer order
(``peer_features``, ``FEATURES``): the share of the ground under the drone's own dirty
cells the peer's broadcast pose sees (``poseoverlap``'s score, on the drone's own need
map) and that share over the best peer's, the drone's dirty share, how alike the peer's
key is to its own, how far apart their broadcast positions are, and the peer's feedback
of the last step (``env/feedback.py``). Nothing is ground truth.

``SuiteNet`` encodes each peer's features with one shared MLP, keeps a GRU state per
peer across the episode's steps (what the drone has learned of that peer and its link),
pools the states over peers (mean and max: deep sets) and scores each peer from its own
state beside the pooled one; a value head reads the pool. Permuting the peers permutes
the logits, and the same weights serve any swarm size.

``train`` is PPO over whole episodes of ``BatchedSwarm`` copies on outcome tables (fixed
starts, so every copy's episode has the same length): each iteration runs one episode
per copy of every configuration given (several scenarios for one policy that is not told
which), then clipped-ratio updates over the agents' whole sequences, the GRU unrolled
again; the reward it is trained on charges ``LINK_COST`` per peer asked. A checkpoint is
``DIR/suite.safetensors`` and ``DIR/suite.json``.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from main_env.env.feedback import FEEDBACK_FIELDS, initial_feedback
from main_env.errors import CheckpointError, ConfigError
from main_env.files import (
    load_checkpoint_weights,
    read_checkpoint_record,
    save_checkpoint_files,
)
from main_env.wrappers.views import check_geometry, geometry_features
from policies.base import Policy
from policies.ppo import clipped_surrogate, gae

FEATURES = ("share", "share_of_best", "dirt", "key_similarity", "distance_100m",
            *FEEDBACK_FIELDS)
DIRT = FEATURES.index("dirt")
#: What training charges per peer asked, beside the environment's reward: half a point
#: of mIoU. The scenarios' ``lambda_bytes`` prices a needed reply of a few kilobytes at a
#: thousandth of a point, so without it every peer that adds anything is asked.
LINK_COST = 0.005


def asks(x: torch.Tensor) -> torch.Tensor:
    """bool (B,): the agents that may ask anyone: those whose own need map marks a cell
    (a drone that looks clean to itself asks nobody, as ``poseoverlap`` and ``guarded``
    do; outcome tables of ``askers="needing"`` hold exactly their requests)."""
    return x[:, 0, DIRT] > 0


def peer_features(view, obs: dict, agent_index: np.ndarray, cache: dict | None = None
                  ) -> np.ndarray:
    """float32 (B, N-1, len(FEATURES)): each agent's per-peer inputs (module docstring)
    from a batch of observations ``obs`` (arrays with a leading axis B) of the agents
    ``agent_index`` in the swarm ``view`` describes."""
    geo = geometry_features(view, agent_index, obs, cache)
    share = geo["peer_overlap"]
    best = share.max(1, keepdims=True)
    of_best = np.where(best > 0, share / np.maximum(best, 1e-9), 0.0)
    m = share.shape[1]
    own, peers = np.asarray(obs["own_key"]), np.asarray(obs["peer_keys"])
    sim = (peers * own[:, None]).sum(-1) / (np.linalg.norm(peers, axis=-1)
                                           * np.linalg.norm(own, axis=-1)[:, None] + 1e-9)
    dist = np.linalg.norm(np.asarray(obs["peer_poses"])[..., 9:12]
                          - np.asarray(obs["own_pose"])[:, None, 9:12], axis=-1) / 100.0
    fb = obs.get("feedback")
    if fb is None:
        fb = np.broadcast_to(initial_feedback((), m + 1), (len(share), m, len(
            FEEDBACK_FIELDS)))
    return np.concatenate([share[..., None], of_best[..., None],
                           np.broadcast_to(geo["dirt"][:, None], (len(share), m, 1)),
                           sim[..., None], dist[..., None], np.asarray(fb)],
                          -1).astype(np.float32)


def observed_features(view, obs: dict, cache: dict | None = None
                      ) -> tuple[list[str], np.ndarray]:
    """(the agents of ``obs``, their ``peer_features``) from one step's observations
    ``obs`` (agent -> observation) in the swarm ``view`` describes."""
    agents = list(obs)
    batch = {k: np.stack([obs[a][k] for a in agents]) for k in obs[agents[0]]}
    index = np.array([view.possible_agents.index(a) for a in agents])
    return agents, peer_features(view, batch, index, cache)


def per_peer_memory(features: int, width: int) -> tuple[nn.Module, nn.GRUCell]:
    """The per-peer encoder (F -> W, two layers) and its recurrent memory (a GRU cell of
    W) that the suite's and the subset-value networks share."""
    encode = nn.Sequential(nn.Linear(features, width), nn.ReLU(), nn.Linear(width, width),
                           nn.ReLU())
    return encode, nn.GRUCell(width, width)


class SuiteNet(nn.Module):
    """Per-peer features (B, P, F) and GRU states (B, P, W) -> ask logits (B, P), a
    value (B,) and the next states (module docstring)."""

    def __init__(self, features: int = len(FEATURES), width: int = 64) -> None:
        super().__init__()
        self.features, self.width = features, width
        self.encode, self.memory = per_peer_memory(features, width)
        self.score = nn.Sequential(nn.Linear(3 * width, width), nn.ReLU(),
                                   nn.Linear(width, 1))
        self.value = nn.Sequential(nn.Linear(2 * width, width), nn.ReLU(),
                                   nn.Linear(width, 1))

    def initial(self, batch: int, peers: int) -> torch.Tensor:
        return torch.zeros(batch, peers, self.width)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> tuple:
        b, p, _ = x.shape
        h = self.memory(self.encode(x).reshape(b * p, -1), h.reshape(b * p, -1))
        h = h.reshape(b, p, -1)
        pooled = torch.cat([h.mean(1), h.max(1).values], -1)
        logits = self.score(torch.cat([h, pooled[:, None].expand(-1, p, -1)], -1))[..., 0]
        return logits, self.value(pooled)[:, 0], h


def save_policy_net(net: nn.Module, directory: str | os.PathLike, stem: str, fmt: str,
                    meta: dict) -> None:
    """``directory``/STEM.safetensors and its record STEM.json (format ``fmt``, the
    features, the net's width and ``meta``): a per-peer policy net's checkpoint (the
    suite and subsetvalue policies)."""
    save_checkpoint_files(Path(directory) / stem, net, fmt,
                          {"features": list(FEATURES), "width": net.width, **meta})


def load_policy_net(directory: str | os.PathLike, stem: str, fmt: str, build,
                    train_hint: str) -> tuple[nn.Module, dict]:
    """(the net ``build(features, width)`` with the weights of ``save_policy_net``'s
    checkpoint, its record), refused with a ``CheckpointError`` where the files are
    missing (``train_hint``: how to make them), of another format, fail their checksum or
    read other features."""
    where = Path(directory) / stem
    meta = read_checkpoint_record(where, fmt, f"{stem} policy", train_hint)
    if meta.get("features") != list(FEATURES):
        raise CheckpointError(f"{directory} reads features {meta.get('features')}; this "
                              f"version computes {list(FEATURES)}")
    net = build(len(FEATURES), int(meta["width"]))
    return load_checkpoint_weights(where, net, meta, f"{stem} policy"), meta


def save_suite(net: SuiteNet, directory: str | os.PathLike, meta: dict) -> None:
    """``directory``/suite.safetensors and suite.json (its sizes, features and ``meta``)."""
    save_policy_net(net, directory, "suite", "main-env-suite", meta)


def load_suite(directory: str | os.PathLike) -> tuple[SuiteNet, dict]:
    return load_policy_net(directory, "suite", "main-env-suite", SuiteNet,
                           "train one with `main-env policy suite`")


class SuitePolicy(Policy):
    """A trained suite policy (``suite:DIR``): asks each peer whose ask probability is
    over one half, all agents in one forward pass, its GRU state kept per agent over the
    episode (reset by ``reset``)."""

    def __init__(self, directory: str | os.PathLike) -> None:
        self.directory = Path(directory)
        self.name = f"suite:{self.directory}"
        self.net, self.meta = load_suite(directory)
        self.cache: dict = {}

    def reset(self, env, seed=None):
        super().reset(env, seed)
        check_geometry(env, "suite")
        self.h = {a: self.net.initial(1, env.n - 1)[0] for a in env.possible_agents}

    @torch.no_grad()
    def act_all(self, obs, infos=None):
        agents, x = observed_features(self.env, obs, self.cache)
        x = torch.from_numpy(x)
        logits, _, h = self.net(x, torch.stack([self.h[a] for a in agents]))
        for a, state in zip(agents, h, strict=True):
            self.h[a] = state
        bits = (logits > 0) & asks(x)[:, None]
        return {a: bits[i].numpy().astype(np.int64) for i, a in enumerate(agents)}


def _rollout(net: SuiteNet, venv, obs: dict, view, cache: dict, steps: int,
             rng: torch.Generator, link_cost: float) -> tuple[dict, dict]:
    """One episode of every copy of ``venv`` from ``obs`` (its first observations):
    features (T, C*N, P, F), actions, log-probabilities, values and rewards (T, C*N) less
    ``link_cost`` per peer asked, and the next episode's first observations."""
    c, n = venv.copies, venv.n
    index = np.tile(np.arange(n), c)
    h = net.initial(c * n, n - 1)
    out = {k: [] for k in ("x", "a", "logp", "v", "r", "g")}
    for _ in range(steps):
        flat = {k: np.asarray(v).reshape((c * n,) + np.shape(v)[2:]) for k, v in obs.items()}
        x = torch.from_numpy(peer_features(view, flat, index, cache))
        with torch.no_grad():
            logits, value, h = net(x, h)
            gate = asks(x)
            act = torch.bernoulli(torch.sigmoid(logits), generator=rng) * gate[:, None]
        logp = -nn.functional.binary_cross_entropy_with_logits(logits, act,
                                                               reduction="none").sum(-1)
        obs, reward, _, trunc, _ = venv.step(act.numpy().astype(np.int64).reshape(c, n, -1))
        r = torch.from_numpy(np.asarray(reward, np.float32).reshape(-1)) - link_cost * act.sum(-1)
        for k, v in zip(out, (x, act, logp, value, r, gate.float()), strict=True):
            out[k].append(v)
    if not np.asarray(trunc).all():
        raise ConfigError("suite training needs every copy's episode to end together: "
                          "fixed starts (random_start=False) and max_cycles steps")
    return {k: torch.stack(v) for k, v in out.items()}, obs


def _update(net: SuiteNet, opt, batch: dict, epochs: int, minibatch: int, clip: float,
            gen: torch.Generator) -> dict:
    """PPO's clipped updates over whole agent sequences (the GRU unrolled again)."""
    adv, ret = gae(batch["r"], batch["v"], 0.9, 0.9)
    g = batch["g"] > 0
    adv = (adv - adv[g].mean()) / (adv[g].std() + 1e-8) if g.sum() > 1 else adv
    steps, seqs = batch["r"].shape
    stats = {}
    for _ in range(epochs):
        for part in torch.randperm(seqs, generator=gen).split(minibatch):
            h = net.initial(len(part), batch["x"].shape[2])
            logp, value, ent = [], [], []
            for t in range(steps):
                logits, v, h = net(batch["x"][t, part], h)
                logp.append(-nn.functional.binary_cross_entropy_with_logits(
                    logits, batch["a"][t, part], reduction="none").sum(-1))
                value.append(v)
                p = torch.sigmoid(logits)
                ent.append(-(p * torch.log(p + 1e-9) + (1 - p) * torch.log(1 - p + 1e-9))
                           .sum(-1))
            logp, value, ent = torch.stack(logp), torch.stack(value), torch.stack(ent)
            ratio = torch.exp(logp - batch["logp"][:, part])
            a, g = adv[:, part], batch["g"][:, part]  # only the agents that could ask
            n = g.sum().clamp(min=1.0)
            policy = clipped_surrogate(ratio, a, clip, g)
            loss = (policy + 0.5 * ((value - ret[:, part]) ** 2).mean()
                    - 0.003 * (ent * g).sum() / n)
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(net.parameters(), 0.5)
            opt.step()
            stats = {"policy_loss": round(policy.detach().item(), 4),
                     "entropy": round(ent.mean().detach().item(), 3)}
    return stats


def train(configs: list[dict], out: str | os.PathLike, copies: int = 16,
          minutes: float = 30.0, seed: int = 0, lr: float = 1e-3, epochs: int = 4,
          minibatch: int = 64, clip: float = 0.2, link_cost: float = LINK_COST,
          log=print) -> dict:
    """Train one suite policy on the environments ``configs`` (each a BatchedSwarm
    config with an outcome table, fixed starts and ``max_cycles``), one episode per copy
    of each per iteration, for ``minutes``; saves it at ``out`` and returns its record.
    The policy is trained on the environment's reward less ``link_cost`` per peer asked
    (``LINK_COST``), so it asks a peer only for what that peer adds."""
    from main_env.env.agent_view import AgentView
    from main_env.env.batched import BatchedSwarm

    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    venvs = [BatchedSwarm(copies, seed + 1000 * k, **cfg) for k, cfg in enumerate(configs)]
    for v in venvs:
        check_geometry(v.envs[0], "suite training")
    obs = [v.reset() for v in venvs]
    views = [AgentView(v.envs[0]) for v in venvs]  # intrinsics of a started episode
    net = SuiteNet()
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    caches = [{} for _ in venvs]
    started, it, history = time.perf_counter(), 0, []
    while time.perf_counter() - started < 60 * minutes:
        parts = []
        for k, v in enumerate(venvs):
            got, obs[k] = _rollout(net, v, obs[k], views[k], caches[k],
                                   v.envs[0].config.max_cycles, gen, link_cost)
            parts.append(got)
        batch = {key: torch.cat([p[key] for p in parts], 1) for key in parts[0]}
        stats = _update(net, opt, batch, epochs, minibatch, clip, gen)
        it += 1
        mean_r = float(batch["r"].mean())
        history.append(round(mean_r, 5))
        if it % 5 == 1:
            log(f"iteration {it}: mean reward {mean_r:.4f}, {stats} "
                f"({time.perf_counter() - started:.0f} s)")
    record = {"configs": [{k: str(v) for k, v in c.items()} for c in configs],
              "copies": copies, "iterations": it, "seed": seed, "lr": lr,
              "link_cost": link_cost,
              "seconds": round(time.perf_counter() - started, 1),
              "agent_steps": int(it * copies * sum(v.n * v.envs[0].config.max_cycles
                                                    for v in venvs)),
              "mean_reward_history": history}
    save_suite(net, out, record)
    return record
