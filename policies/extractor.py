"""The features extractor every learned who-to-ask policy shares (SB3's PPO in
``sb3.py``, RLlib's in ``rllib.py``): a small CNN on the agent's image, a shared MLP per
peer key, and optionally a frozen handshake scorer's per-peer logit."""

from __future__ import annotations

import os

import gymnasium
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from main_env.errors import CheckpointError


class SwarmExtractor(BaseFeaturesExtractor):
    """Features of the Dict observation: a small CNN on ``image`` (is my camera degraded,
    and where), a shared MLP on each key (LayerNorm first: pooled features have no fixed
    scale) with its product with the agent's own key (which peer looks like my view),
    and the budget.

    ``prior_hidden`` > 0 adds a frozen handshake scorer (``HandshakeScorer`` of that
    width, its weights loaded by ``load_prior``): its logit for each peer joins that
    peer's input to the shared MLP, so PPO learns when and how many to ask on top of a
    who-score fit to the oracle's labels. The scorer is part of the policy's weights.
    ``prior_geometry``: the scorer reads the geometric shares too (a handshake fit with
    ``geometry``; the extractor must then have ``geometry``).

    ``geometry`` (a registered swarm with ``observe_poses``): the observation also holds
    ``peer_overlap`` (N-1,), the geometric rule's share per peer, which joins that peer's
    input, and ``dirt`` (1,), the share of its cells the drone judges dirty
    (``geometric.geometry_features``)."""

    def __init__(self, observation_space: gymnasium.spaces.Dict, cnn: int = 16,
                 key_hidden: int = 32, prior_hidden: int = 0, geometry: bool = False,
                 prior_geometry: bool = False) -> None:
        img = observation_space["image"].shape
        self.channels_last = img[-1] == 3
        side = img[0] if self.channels_last else img[1]
        peers, key_dim = observation_space["peer_keys"].shape
        c = 3
        self.geometry = geometry
        features = 2 * cnn + peers * key_hidden + key_hidden + 1 + geometry
        super().__init__(observation_space, features)
        # The first layer's stride: 4 on full 128 x 128 images (as the first policies had),
        # 2 on images the VecEnv pooled to 32 x 32 (16 x 16 after it); the same weights.
        self.cnn = nn.Sequential(
            nn.Conv2d(c, cnn, 5, stride=4 if side >= 128 else max(1, side // 16),
                      padding=2), nn.ReLU(),
            nn.Conv2d(cnn, 2 * cnn, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(2 * cnn, 2 * cnn, 3, stride=2, padding=1), nn.ReLU(),
            nn.AdaptiveMaxPool2d(1), nn.Flatten())
        self.norm = nn.LayerNorm(key_dim)
        self.own = nn.Sequential(nn.Linear(key_dim, key_hidden), nn.ReLU())
        self.prior = None
        if prior_geometry and not (prior_hidden and geometry):
            raise CheckpointError("a geometric handshake prior reads the geometric shares: "
                                  "it needs prior_hidden > 0 and geometry=True")
        if prior_hidden:
            from policies.handshake import HandshakeScorer

            self.prior = HandshakeScorer(key_dim, prior_hidden,
                                         prior_geometry).requires_grad_(False)
        self.peer = nn.Sequential(nn.Linear(2 * key_dim + (self.prior is not None)
                                            + geometry, key_hidden), nn.ReLU())

    def load_prior(self, directory: str | os.PathLike) -> None:
        """Load (and freeze) the handshake scorer of ``directory`` into ``prior``."""
        from policies.handshake import HandshakePolicy

        scorer = HandshakePolicy(directory).model
        mine = ((self.prior.hidden, self.prior.norm.normalized_shape, self.prior.geometry)
                if self.prior else None)
        if (scorer.hidden, scorer.norm.normalized_shape, scorer.geometry) != mine:
            raise CheckpointError(f"{directory}: a scorer of width {scorer.hidden} on keys of "
                                  f"{scorer.norm.normalized_shape[0]} numbers (geometric: "
                                  f"{scorer.geometry}) does not fit this extractor (prior "
                                  f"width, key shape, geometric: {mine})")
        self.prior.load_state_dict(scorer.state_dict())

    def forward(self, obs: dict) -> torch.Tensor:
        img = obs["image"].float()
        if self.channels_last:  # SB3 has already scaled image spaces to [0, 1]
            img = img.permute(0, 3, 1, 2)
        own = self.norm(obs["own_key"])
        peers = self.norm(obs["peer_keys"])
        pair = [peers, peers * own[:, None]]
        if self.prior is not None:
            geo = ((obs["peer_overlap"], obs["dirt"]) if self.prior.geometry
                   else (None, None))
            pair.append(self.prior(obs["own_key"], obs["peer_keys"], *geo)[..., None])
        if self.geometry:
            pair.append(obs["peer_overlap"][..., None])
        pair = torch.cat(pair, -1)
        out = [self.cnn(img), self.peer(pair).flatten(1), self.own(own), obs["budget"]]
        if self.geometry:
            out.append(obs["dirt"])
        return torch.cat(out, 1)
