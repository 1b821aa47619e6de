"""Handshake (Who2com / When2com style): score each peer's broadcast key against the
agent's own query, ask the peers whose score passes a threshold (or only the best one).

The scorer is two small MLPs, a query from the agent's own key and a key embedding per
peer; score_j = <q, k_j> / sqrt(d) + b. It is trained by supervised learning against the
oracle labels on the training episodes (label 1 for the peers covering most of the
agent's degraded cells, 0 for every other peer and for every peer of a clean agent), so
it has to learn both *when* (is my own view degraded, from my own key) and *whom* (which
peer sees what I miss). Checkpoints are safetensors + JSON.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from main_env.data.store import atomic_write_json
from main_env.errors import CheckpointError
from main_env.policies.base import NoComm, Policy

FORMAT = "main-env-handshake"


class HandshakeScorer(nn.Module):
    def __init__(self, key_dim: int, hidden: int = 64) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(key_dim)
        self.query = nn.Sequential(nn.Linear(key_dim, hidden), nn.ReLU(),
                                   nn.Linear(hidden, hidden))
        self.key = nn.Sequential(nn.Linear(key_dim, hidden), nn.ReLU(),
                                 nn.Linear(hidden, hidden))
        self.bias = nn.Parameter(torch.tensor(-2.0))
        self.hidden = hidden

    def forward(self, own: torch.Tensor, peers: torch.Tensor) -> torch.Tensor:
        """own (B, D), peers (B, P, D) -> logits (B, P) that each peer should be asked."""
        q = self.query(self.norm(own))
        k = self.key(self.norm(peers))
        return torch.einsum("bd,bpd->bp", q, k) / self.hidden ** 0.5 + self.bias


@dataclass(frozen=True)
class HandshakeConfig:
    episodes: int = 60  # training episodes visited (seeded resets of the train split)
    epochs: int = 200
    lr: float = 3e-3
    hidden: int = 64
    seed: int = 0


def collect(env, episodes: int, seed: int, progress: bool = True):
    """(own keys (S, D), peer keys (S, P, D), labels (S, P)) from NoComm rollouts."""
    own, peers, labels = [], [], []
    policy = NoComm()
    bar = tqdm(total=episodes, desc="handshake data", unit="episode", disable=not progress)
    for e in range(episodes):
        obs, infos = env.reset(seed=seed * 100_000 + e)
        policy.reset(env)
        while env.agents:
            acts = policy.act_all(obs)
            before = obs
            obs, _, _, _, infos = env.step(acts)
            for a, info in infos.items():
                lab = np.zeros(env.n - 1, np.float32)
                lab[info["oracle_peers"]] = 1.0
                own.append(before[a]["own_key"])
                peers.append(before[a]["peer_keys"])
                labels.append(lab)
        bar.update(1)
    bar.close()
    return np.stack(own), np.stack(peers), np.stack(labels)


def train_handshake(env, cfg: HandshakeConfig, out: str | os.PathLike,
                    progress: bool = True) -> dict:
    """Fit a scorer on ``env``'s episodes; write ``out``/handshake.{safetensors,json}."""
    from safetensors.torch import save_model

    own, peers, labels = collect(env, cfg.episodes, cfg.seed, progress)
    torch.manual_seed(cfg.seed)
    model = HandshakeScorer(own.shape[1], cfg.hidden)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    x_own, x_peers = torch.from_numpy(own), torch.from_numpy(peers)
    y = torch.from_numpy(labels)
    pos = max(1.0, float((1 - y).sum() / y.sum().clamp_min(1)))
    loss_fn = nn.BCEWithLogitsLoss(pos_weight=torch.tensor(pos))
    for _ in tqdm(range(cfg.epochs), desc="handshake fit", disable=not progress):
        opt.zero_grad()
        loss = loss_fn(model(x_own, x_peers), y)
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        pred = model(x_own, x_peers) > 0
    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    tmp = d / ".handshake.tmp.safetensors"
    save_model(model, str(tmp))
    os.replace(tmp, d / "handshake.safetensors")
    fit = {"samples": int(len(y)), "positives": int(y.sum()), "train_loss": float(loss.detach()),
           "train_accuracy": float((pred == y.bool()).float().mean())}
    atomic_write_json(d / "handshake.json", {
        "format": FORMAT, "version": 1, "key_dim": int(own.shape[1]),
        "num_drones": env.n, "config": asdict(cfg), "fit": fit})
    return fit


class HandshakePolicy(Policy):
    """``handshake:DIR``: ask every peer whose score passes ``threshold`` (probability),
    or with ``best_only`` only the best peer if it passes."""

    def __init__(self, directory: str | os.PathLike, threshold: float = 0.5,
                 best_only: bool = True) -> None:
        from safetensors.torch import load_model

        self.directory = Path(directory)
        self.name = f"handshake:{self.directory}"
        info = self.directory / "handshake.json"
        if not info.exists():
            raise CheckpointError(f"{self.directory} holds no handshake scorer (expected "
                                  f"handshake.json and handshake.safetensors)")
        self.meta = json.loads(info.read_text())
        if self.meta.get("format") != FORMAT:
            raise CheckpointError(f"{info} is not a handshake checkpoint")
        self.model = HandshakeScorer(self.meta["key_dim"], self.meta["config"]["hidden"])
        try:
            load_model(self.model, str(self.directory / "handshake.safetensors"))
        except Exception as e:
            raise CheckpointError(f"cannot load {self.directory}: {e}") from None
        self.model.eval()
        self.threshold = threshold
        self.best_only = best_only

    def reset(self, env, seed=None):
        super().reset(env, seed)
        if env.n != self.meta["num_drones"] or env.key_dim != self.meta["key_dim"]:
            raise CheckpointError(
                f"handshake scorer {self.directory} was trained for N={self.meta['num_drones']}"
                f", key_dim={self.meta['key_dim']}; this environment has N={env.n}, "
                f"key_dim={env.key_dim}")

    def act_all(self, obs, infos=None):
        agents = list(obs)
        own = torch.from_numpy(np.stack([obs[a]["own_key"] for a in agents]))
        peers = torch.from_numpy(np.stack([obs[a]["peer_keys"] for a in agents]))
        with torch.no_grad():
            p = torch.sigmoid(self.model(own, peers)).numpy()
        out = {}
        for i, a in enumerate(agents):
            bits = np.zeros(self.n - 1, np.int64)
            if self.best_only:
                j = int(np.argmax(p[i]))
                bits[j] = int(p[i, j] > self.threshold)
            else:
                bits[p[i] > self.threshold] = 1
            out[a] = bits
        return out
