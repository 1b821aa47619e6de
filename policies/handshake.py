"""Handshake (Who2com / When2com style): score each peer's broadcast key against the
agent's own query, ask the peers whose score passes a threshold (or only the best one).

The scorer is two small MLPs, a query from the agent's own key and a key embedding per
peer; score_j = <q, k_j> / sqrt(d) + b. It is trained by supervised learning against the
oracle labels on the training episodes (label 1 for the peers covering most of the
agent's degraded cells, 0 for every other peer and for every peer of a clean agent), so
it has to learn both *when* (is my own view degraded, from my own key) and *whom* (which
peer sees what I miss). With ``labels="reward"`` the label is the reward's own instead:
1 for the single peer whose request this step would reward most, where that reward is
positive (``env.subset_rewards``: with an outcome table a lookup).

Which peers to ask given the scores is one rule with two numbers: ask peer j iff
p_j > ``threshold`` and p_j >= ``relative`` x max_k p_k. ``relative`` 1 is When2com's
argmax (the best peer, if it passes; ties go to the first), 0 its "every peer above the
threshold", and values between ask the best peer and those scored nearly as well. After
fitting, the rule is chosen by mean reward on resets of the training split with other
seeds than the fit's (other starts, degraded drones and rectangles, but the same recorded
episodes, so this is a choice on training data; never the test split), and stored with
the scorer. Checkpoints are safetensors + JSON.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from main_env.errors import CheckpointError, ConfigError
from main_env.files import (
    load_checkpoint_weights,
    read_checkpoint_record,
    save_checkpoint_files,
)
from policies.base import AgentView, NoComm, Policy, policy_actions, reset_policy

FORMAT = "main-env-handshake"
VERSION = 2  # 2: the calibrated rule


class HandshakeScorer(nn.Module):
    """score_j = <q, k_j> / sqrt(hidden) + b; with ``geometry`` (a registered swarm whose
    keys carry poses) plus g(overlap_j, overlap_j - max_k overlap_k, dirt), a small MLP
    on the geometric rule's share of this drone's dirty ground that peer j's camera sees
    (``geometric.geometry_features``) and the drone's own dirt share."""

    def __init__(self, key_dim: int, hidden: int = 64, geometry: bool = False) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(key_dim)
        self.query = nn.Sequential(nn.Linear(key_dim, hidden), nn.ReLU(),
                                   nn.Linear(hidden, hidden))
        self.key = nn.Sequential(nn.Linear(key_dim, hidden), nn.ReLU(),
                                 nn.Linear(hidden, hidden))
        self.bias = nn.Parameter(torch.tensor(-2.0))
        self.hidden = hidden
        self.geometry = geometry
        if geometry:
            self.shares = nn.Sequential(nn.Linear(3, 16), nn.ReLU(), nn.Linear(16, 1))

    def forward(self, own: torch.Tensor, peers: torch.Tensor,
                overlap: torch.Tensor | None = None,
                dirt: torch.Tensor | None = None) -> torch.Tensor:
        """own (B, D), peers (B, P, D), with ``geometry`` overlap (B, P) and dirt (B, 1)
        -> logits (B, P) that each peer should be asked."""
        q = self.query(self.norm(own))
        k = self.key(self.norm(peers))
        logits = torch.einsum("bd,bpd->bp", q, k) / self.hidden ** 0.5 + self.bias
        if self.geometry:
            if overlap is None or dirt is None:
                raise ConfigError("a geometric handshake scorer needs the peers' overlap "
                                  "shares and the drone's dirt share")
            g = torch.stack([overlap, overlap - overlap.max(1, keepdim=True).values,
                             dirt.expand_as(overlap)], -1)
            logits = logits + self.shares(g)[..., 0]
        return logits


@dataclass(frozen=True)
class HandshakeConfig:
    episodes: int = 60  # training episodes visited (seeded resets of the train split)
    epochs: int = 200
    lr: float = 3e-3
    hidden: int = 64
    seed: int = 0
    calibrate_episodes: int = 12  # held-out training episodes that choose the rule; 0: none
    labels: str = "oracle"  # oracle: the coverage oracle's peers; reward: the best single
    # peer by this step's reward, where asking it pays (env.subset_rewards; a table makes
    # that a lookup)
    geometry: bool = False  # the geometric rule's shares as inputs (observe_poses swarms)


LABELS = ("oracle", "reward")


THRESHOLDS = (0.3, 0.5, 0.7)
RELATIVES = (0.0, 0.3, 0.5, 0.7, 1.0)
DEFAULT_RULE = {"threshold": 0.5, "relative": 1.0}  # argmax, as before calibration existed
CALIBRATION_SEED = 50_000  # offset of the calibration resets' seeds from the fit's


def choose(p: np.ndarray, threshold: float, relative: float) -> np.ndarray:
    """Request bits int64 (B, P) from scores p (B, P) under the rule above."""
    top = p.max(1, keepdims=True)
    if relative >= 1:  # exactly one peer: saturated float32 scores can tie at 1.0
        best = np.zeros(p.shape, bool)
        best[np.arange(len(p)), p.argmax(1)] = True
        return (best & (top > threshold)).astype(np.int64)
    return ((p > threshold) & (p >= relative * top)).astype(np.int64)


def scorer_inputs(view, obs: dict, agents: list[str], geometry: bool = False
                  ) -> dict[str, np.ndarray]:
    """The scorer's inputs for ``agents`` from their observations: {"own" (B, D), "peers"
    (B, P, D)}, with ``geometry`` also {"overlap" (B, P), "dirt" (B, 1)}, the geometric
    rule's shares computed from the full images and ``view``'s cameras."""
    out = {"own": np.stack([obs[a]["own_key"] for a in agents]),
           "peers": np.stack([obs[a]["peer_keys"] for a in agents])}
    if geometry:
        from main_env.wrappers.views import geometry_features

        batch = {k: np.stack([obs[a][k] for a in agents])
                 for k in ("image", "own_pose", "peer_poses")}
        g = geometry_features(view, np.array([view.possible_agents.index(a)
                                              for a in agents]), batch)
        out.update(overlap=g["peer_overlap"], dirt=g["dirt"])
    return out


def _logits(model: HandshakeScorer, x: dict[str, np.ndarray]) -> torch.Tensor:
    t = {k: torch.from_numpy(v) for k, v in x.items()}
    return model(t["own"], t["peers"], t.get("overlap"), t.get("dirt"))


def collect(env, episodes: int, seed: int, progress: bool = True, labels_from: str = "oracle",
            geometry: bool = False) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """(the scorer's inputs, ``scorer_inputs``, stacked over every agent-step (S, ...);
    labels (S, P)) from NoComm rollouts: the oracle's peers, or (``labels_from="reward"``)
    the single peer whose request this step would reward most, if that reward is
    positive."""
    if labels_from not in LABELS:
        raise ConfigError(f"labels must be one of {LABELS}, got {labels_from!r}")
    if geometry:
        from main_env.wrappers.views import check_geometry

        check_geometry(env, "a geometric handshake")
    inputs, labels = [], []
    singles = [(k,) for k in range(env.n - 1)]
    policy = NoComm()
    bar = tqdm(total=episodes, desc="handshake data", unit="episode", disable=not progress)
    for e in range(episodes):
        obs, infos = env.reset(seed=seed * 100_000 + e)
        view = AgentView(env)
        reset_policy(policy, env)
        while env.agents:
            acts = policy_actions(policy, obs)
            agents = list(env.agents)
            inputs.append(scorer_inputs(view, obs, agents, geometry))
            paid = (env.subset_rewards(agents, singles)
                    if labels_from == "reward" else None)
            obs, _, _, _, infos = env.step(acts)
            for a in agents:
                lab = np.zeros(env.n - 1, np.float32)
                if paid is None:
                    lab[env.privileged(a)["oracle_peers"]] = 1.0
                elif paid[a].max() > 0:
                    lab[int(paid[a].argmax())] = 1.0
                labels.append(lab)
        bar.update(1)
    bar.close()
    return ({k: np.concatenate([x[k] for x in inputs]) for k in inputs[0]},
            np.stack(labels))


def probabilities(model: HandshakeScorer, obs: dict, agents: list[str], view=None
                  ) -> np.ndarray:
    """float32 (len(agents), P): the scorer's probability that each agent should ask each
    peer, from their observations (and, for a geometric scorer, the swarm ``view``)."""
    with torch.no_grad():
        return torch.sigmoid(_logits(model, scorer_inputs(view, obs, agents,
                                                          model.geometry))).numpy()


def calibrate(env, model: HandshakeScorer, episodes: int, seed: int,
              progress: bool = True) -> dict:
    """Mean reward per agent-step of every (threshold, relative) rule on ``episodes``
    seeded resets of ``env`` that the fit did not see; each rule's requests are scored
    with ``env.subset_rewards`` on the same steps, so rules are compared like for like.
    Returns {"rule": the best, "table": [{threshold, relative, reward, links}, ...]}."""
    if env.config.swarm_budget is not None:
        raise ConfigError("handshake calibration scores each agent's request on its own, "
                          "which a swarm_budget shared by all agents would not; calibrate "
                          "without swarm_budget (or with calibrate_episodes=0)")
    rules = [(t, r) for t in THRESHOLDS for r in RELATIVES]
    total = np.zeros(len(rules))
    links = np.zeros(len(rules))
    steps = 0
    bar = tqdm(total=episodes, desc="handshake rule", unit="episode", disable=not progress)
    for e in range(episodes):
        obs, _ = env.reset(seed=seed * 100_000 + CALIBRATION_SEED + e)
        view = AgentView(env)
        while env.agents:
            agents = list(env.agents)
            p = probabilities(model, obs, agents, view)
            bits = np.stack([choose(p, t, r) for t, r in rules], 1)  # (A, rules, P)
            for i, a in enumerate(agents):
                subsets = list(dict.fromkeys(tuple(np.flatnonzero(b)) for b in bits[i]))
                rewards = env.subset_rewards([a], subsets)[a]
                for k, b in enumerate(bits[i]):
                    total[k] += rewards[subsets.index(tuple(np.flatnonzero(b)))]
                    links[k] += b.sum()
            steps += len(agents)
            obs, *_ = env.step({a: np.zeros(env.n - 1, np.int64) for a in agents})
        bar.update(1)
    bar.close()
    table = [{"threshold": t, "relative": r, "reward": float(total[k] / steps),
              "links_per_agent_step": float(links[k] / steps)}
             for k, (t, r) in enumerate(rules)]
    best = max(table, key=lambda row: (row["reward"], -row["links_per_agent_step"]))
    return {"rule": {"threshold": best["threshold"], "relative": best["relative"]},
            "agent_steps": steps, "table": table}


def train_handshake(env, cfg: HandshakeConfig, out: str | os.PathLike,
                    progress: bool = True) -> dict:
    """Fit a scorer on ``env``'s episodes, choose its rule on held-out ones (unless
    ``calibrate_episodes`` is 0); write ``out``/handshake.{safetensors,json}."""
    x, labels = collect(env, cfg.episodes, cfg.seed, progress, cfg.labels, cfg.geometry)
    torch.manual_seed(cfg.seed)
    key_dim = x["own"].shape[1]
    model = HandshakeScorer(key_dim, cfg.hidden, cfg.geometry)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    y = torch.from_numpy(labels)
    pos = max(1.0, float((1 - y).sum() / y.sum().clamp_min(1)))
    loss_fn = nn.BCEWithLogitsLoss(pos_weight=torch.tensor(pos))
    for _ in tqdm(range(cfg.epochs), desc="handshake fit", disable=not progress):
        opt.zero_grad()
        loss = loss_fn(_logits(model, x), y)
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        pred = _logits(model, x) > 0
    fit = {"samples": int(len(y)), "positives": int(y.sum()), "train_loss": float(loss.detach()),
           "train_accuracy": float((pred == y.bool()).float().mean())}
    cal = (calibrate(env, model, cfg.calibrate_episodes, cfg.seed, progress)
           if cfg.calibrate_episodes > 0 else {"rule": DEFAULT_RULE, "table": []})
    fit["rule"] = cal["rule"]
    save_checkpoint_files(Path(out) / "handshake", model, FORMAT, {
        "key_dim": int(key_dim), "key_source": env.key_source, "key_model": env.key_model_id,
        "num_drones": env.n, "config": asdict(cfg), "fit": fit, "rule": cal["rule"],
        "calibration": cal}, VERSION)
    return fit


class HandshakePolicy(Policy):
    """``handshake:DIR``: ask the peers the checkpoint's rule picks from the scorer's
    probabilities (``threshold``/``relative`` override it)."""

    def __init__(self, directory: str | os.PathLike, threshold: float | None = None,
                 relative: float | None = None) -> None:
        self.directory = Path(directory)
        self.name = f"handshake:{self.directory}"
        where = self.directory / "handshake"
        self.meta = read_checkpoint_record(
            where, FORMAT, "handshake scorer",
            "fit one with `main-env policy train --algo handshake`", VERSION)
        self.geometry = bool(self.meta["config"].get("geometry", False))
        self.model = load_checkpoint_weights(
            where, HandshakeScorer(self.meta["key_dim"], self.meta["config"]["hidden"],
                                   self.geometry), self.meta, "handshake scorer")
        rule = self.meta["rule"]
        self.threshold = rule["threshold"] if threshold is None else threshold
        self.relative = rule["relative"] if relative is None else relative

    def reset(self, env, seed=None):
        super().reset(env, seed)
        have = {"N": self.meta["num_drones"], "key_dim": self.meta["key_dim"],
                "key_source": self.meta.get("key_source", "pooled"),
                "key_model": self.meta.get("key_model")}
        want = {"N": env.n, "key_dim": env.key_dim, "key_source": env.key_source,
                "key_model": env.key_model_id}
        diff = [k for k in have if have[k] != want[k]]
        if diff:
            raise CheckpointError(
                f"handshake scorer {self.directory} was trained for "
                + ", ".join(f"{k}={have[k]}" for k in diff) + "; this environment has "
                + ", ".join(f"{k}={want[k]}" for k in diff))
        if self.geometry:
            from main_env.wrappers.views import check_geometry

            check_geometry(env, f"the geometric handshake scorer {self.directory}")

    def act_all(self, obs, infos=None):
        agents = list(obs)
        bits = choose(probabilities(self.model, obs, agents, self.env), self.threshold,
                      self.relative)
        return {a: bits[i] for i, a in enumerate(agents)}
