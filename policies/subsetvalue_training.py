"""Training the ``subsetvalue`` policy (``policies/subsetvalue.py``) from hindsight:
collection flown by a behaviour policy with exploration (``collect``), supervised
regression of every subset's marginal value (``fit``), in DAgger rounds (``train``);
the module docstring of ``policies/subsetvalue.py`` gives the labels and the network.
"""

from __future__ import annotations

import copy
import os
import time

import numpy as np
import torch
from torch import nn

from main_env import swarm_perception_v0
from main_env.errors import ConfigError
from policies.base import GroundTruth, Policy, policy_actions, reset_policy, to_env_action
from policies.registry import make_policy
from policies.subsetvalue import (
    SubsetValueNet,
    SubsetValuePolicy,
    save_subsetvalue,
    subset_masks,
)
from policies.suite import asks, observed_features


class _Explore(Policy):
    """A behaviour policy for collection: ``inner``'s requests, with ``explore`` of the
    needing agents' steps asking a uniformly drawn subset; it records the features."""

    def __init__(self, inner: Policy, explore: float, seed: int) -> None:
        self.inner, self.explore = inner, explore
        self.rng = np.random.default_rng(seed)
        self.name = inner.name

    def reset(self, env, seed=None):
        super().reset(env, seed)
        self.inner.reset(env, seed)
        self.masks = subset_masks(env.n - 1)
        self.cache: dict = {}

    def act_all(self, obs, infos=None):
        agents, x = observed_features(self.env, obs, self.cache)
        bits = self.inner.act_all(obs, infos)
        gate = asks(torch.from_numpy(x)).numpy()
        self.last_x = {a: x[i] for i, a in enumerate(agents)}
        self.needing = {a: bool(gate[i]) for i, a in enumerate(agents)}
        for i, a in enumerate(agents):
            if gate[i] and self.rng.random() < self.explore:
                bits[a] = self.masks[self.rng.integers(len(self.masks))].astype(np.int64)
        return bits


def collect(env, behaviour: Policy, seeds: range, episodes: int, explore: float,
            seed: int) -> dict:
    """Fly ``behaviour`` (with ``explore``) over ``episodes`` episodes of each seed of
    ``env`` (an environment with an outcome table), one sequence per episode and agent
    (E x N of them): the features x (E*N, T, P, F), whether it could ask (E*N, T) and
    every subset's label y (E*N, T, S) in points (module docstring), and the recorded
    episode's name."""
    truth = GroundTruth(env)
    pol = _Explore(behaviour, explore, seed)
    masks = subset_masks(env.n - 1)
    n, out = env.n, {"x": [], "y": [], "need": [], "episode": []}
    for s in seeds:
        for e in range(episodes):
            obs, infos = env.reset(seed=s * 1000 + e)
            reset_policy(pol, env, seed=s * 1000 + e)
            name = env.world.episode.name
            xs, ys, needs = [], [], []
            while env.agents:
                bits = policy_actions(pol, obs, infos)
                agents = env.possible_agents
                req = np.zeros((n, n), bool)
                for a, b in bits.items():
                    i = agents.index(a)
                    req[i, env.peer_order(a)] = np.asarray(b) > 0
                y = np.zeros((n, len(masks)))
                for i, a in enumerate(agents):
                    if not pol.needing[a]:
                        continue
                    joint = np.repeat(req[None], len(masks), 0)
                    joint[:, i] = False
                    joint[:, i, env.peer_order(a)] = masks
                    total = truth.allocation_rewards(joint).sum(1)
                    y[i] = 100 * (total - total[0])
                xs.append(np.stack([pol.last_x[a] for a in agents]))
                ys.append(y)
                needs.append([pol.needing[a] for a in agents])
                obs, _, _, _, infos = env.step({a: to_env_action(env, b)
                                                for a, b in bits.items()})
            out["x"].append(np.stack(xs, 1))  # (N, T, P, F)
            out["y"].append(np.stack(ys, 1))
            out["need"].append(np.array(needs).T)
            out["episode"] += [name] * n
    return {"x": np.concatenate(out["x"]).astype(np.float32),
            "y": np.concatenate(out["y"]).astype(np.float32),
            "need": np.concatenate(out["need"]), "episode": np.array(out["episode"])}


def _loss(net: SubsetValueNet, data: dict, part: torch.Tensor, masks: torch.Tensor
          ) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean squared error over the needing steps of the sequences ``part``, the mean
    label of the subset the net would pick there)."""
    x, y, need = data["x"][part], data["y"][part], data["need"][part]
    h = net.initial(len(part), x.shape[2])
    err, picked = [], []
    for t in range(x.shape[1]):
        v, h = net(x[:, t], h, masks)
        err.append(((v - y[:, t]) ** 2).mean(1))
        picked.append(y[:, t].gather(1, v.argmax(1, keepdim=True))[:, 0])
    err, picked = torch.stack(err, 1), torch.stack(picked, 1)
    n = need.sum().clamp(min=1)
    return (err * need).sum() / n, (picked.detach() * need).sum() / n


def fit(data: dict, epochs: int = 60, width: int = 64, lr: float = 1e-3,
        minibatch: int = 64, seed: int = 0, log=print) -> tuple[SubsetValueNet, dict]:
    """Regress a fresh net on ``data`` (``collect``'s, concatenated); every fourth
    recorded episode is held out, and the epoch whose net picks the best subsets there
    is kept. Returns (net, its record)."""
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    t = {"x": torch.from_numpy(data["x"]), "y": torch.from_numpy(data["y"]),
         "need": torch.from_numpy(data["need"]).float()}
    names = sorted(set(data["episode"]))
    held = np.isin(data["episode"], names[3::4])
    train_i = torch.from_numpy(np.nonzero(~held)[0])
    held_i = torch.from_numpy(np.nonzero(held)[0])
    if not len(held_i):  # fewer than four recorded episodes: chosen on its training set
        held_i = train_i
    masks = torch.from_numpy(subset_masks(data["x"].shape[2]))
    net = SubsetValueNet(data["x"].shape[3], width)
    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=1e-4)
    best, best_state, history = -np.inf, None, []
    for epoch in range(epochs):
        net.train()
        for part in train_i[torch.randperm(len(train_i), generator=gen)].split(minibatch):
            loss, _ = _loss(net, t, part, masks)
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()
        net.eval()
        with torch.no_grad():
            err, picked = _loss(net, t, held_i, masks)
        history.append(round(float(picked), 3))
        if picked > best:
            best, best_state = float(picked), copy.deepcopy(net.state_dict())
        if epoch % 10 == 0 or epoch == epochs - 1:
            log(f"epoch {epoch}: train mse {float(loss.detach()):.2f}, held-out mse "
                f"{float(err):.2f}, held-out value of the picked subset {float(picked):.3f} points")
    net.load_state_dict(best_state)
    hv = t["y"][held_i][t["need"][held_i] > 0]
    return net.eval(), {"held_out_episodes": len(names[3::4]),
                        "held_out_picked_value": round(best, 3),
                        "held_out_best_value": round(float(hv.max(1).values.mean()), 3)
                        if len(hv) else None,
                        "held_out_history": history}


def train(configs: list[dict], out: str | os.PathLike, seeds: int = 64, episodes: int = 4,
          rounds: int = 2, explore: float = 0.3, epochs: int = 60, link_cost: float = 0.0,
          seed: int = 0, behaviour: str = "guarded2", log=print) -> dict:
    """Train one subsetvalue policy on the environments ``configs`` (each an environment
    config with an outcome table: ``parallel_env(**config)``), ``rounds`` rounds of
    collection (``seeds`` x ``episodes`` episodes per config each; the first flown by
    ``behaviour``) and regression; saves it at ``out`` and returns its record."""
    if rounds < 1 or seeds < 1 or episodes < 1:
        raise ConfigError(f"subsetvalue training needs rounds, seeds and episodes >= 1, "
                          f"got {rounds}, {seeds}, {episodes}")
    if not 0.0 <= explore <= 1.0:
        raise ConfigError(f"explore must be a share in [0, 1], got {explore}")
    for cfg in configs:
        if not cfg.get("outcomes"):
            raise ConfigError("subsetvalue trains from outcome tables: every run needs "
                              "one (`main-env env precompute --outcomes`)")
    started = time.perf_counter()
    envs = [swarm_perception_v0.parallel_env(**cfg) for cfg in configs]
    data, net, record = [], None, {}
    for r in range(rounds):
        for k, env in enumerate(envs):
            pol = (make_policy(behaviour, env) if net is None
                   else SubsetValuePolicy(net=net, link_cost=link_cost))
            got = collect(env, pol, range(seed + r * seeds, seed + (r + 1) * seeds),
                          episodes, explore, seed + 7919 * r + k)
            got["episode"] = np.array([f"{k}/{e}" for e in got["episode"]])
            data.append(got)
            log(f"round {r}: collected {configs[k].get('scenario', k)} with {pol.name} "
                f"({time.perf_counter() - started:.0f} s)")
        merged = {key: np.concatenate([d[key] for d in data]) for key in data[0]}
        net, record = fit(merged, epochs=epochs, seed=seed + r, log=log)
        log(f"round {r}: held-out value of the picked subset "
            f"{record['held_out_picked_value']:.3f} (best {record['held_out_best_value']}) "
            f"({time.perf_counter() - started:.0f} s)")
    for env in envs:
        env.close()
    meta = {"configs": [{k: str(v) for k, v in c.items()} for c in configs],
            "rounds": rounds, "seeds": seeds, "episodes": episodes, "explore": explore,
            "epochs": epochs, "link_cost": link_cost, "seed": seed, "behaviour": behaviour,
            "sequences": int(len(merged["x"])),
            "needing_steps": int(merged["need"].sum()),
            "seconds": round(time.perf_counter() - started, 1), **record}
    save_subsetvalue(net, out, meta)
    return meta
