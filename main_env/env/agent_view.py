"""What a deployed drone knows of the swarm it flies in before it flies: ``AgentView``,
all a deployable policy's ``reset`` receives (``policies.base.reset_policy``), and what the
per-drone runtime builds from its own configuration."""

from __future__ import annotations

import numpy as np

from main_env.models.registration import cell_stride


class AgentView:
    """What a deployed drone knows of the swarm it flies in, and all a deployable policy's
    ``reset`` receives: N, the key size, each agent's peer order, the spaces, whether
    actions are single requests, the key source, the message sizes and the per-agent
    budget; the swarm's camera models (``intrinsics`` float64 (N, 3, 3), calibrated
    before flight) and feature cell size (``cell_stride`` pixels); whether the keys carry
    the drones' pose estimates (``observe_poses``), and how replies are aligned
    (``alignment``)."""

    def __init__(self, env) -> None:
        self.n = env.n
        self.key_dim = env.key_dim
        self.key_source = env.key_source  # pooled or learned
        self.key_model_id = env.key_model_id  # the learned key model's fingerprint, or None
        self.possible_agents = list(env.possible_agents)
        self.single_request = bool(env.config.single_request)
        self.message_bytes = env.message_bytes
        self.key_message_bytes = env.key_message_bytes
        self.bandwidth_budget = env.config.bandwidth_budget
        self.observe_poses = bool(env.config.observe_poses)
        self.alignment = env.config.aligner.name  # how its replies are aligned
        ep = env.world.episode  # None before the first reset
        self.intrinsics = None if ep is None else np.array(ep.intrinsics, np.float64)
        self.cell_stride = cell_stride(env.h, env.model.grid)
        a = self.possible_agents[0]
        self._spaces = (env.observation_space(a), env.action_space(a))
        self._peers = {a: list(env.peer_order(a)) for a in self.possible_agents}

    def peer_order(self, agent: str) -> list[int]:
        return list(self._peers[agent])

    def observation_space(self, agent: str):
        return self._spaces[0]

    def action_space(self, agent: str):
        return self._spaces[1]
