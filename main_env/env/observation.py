"""The agents' observation, built in one place for the ParallelEnv, ``BatchedSwarm`` and
the per-drone runtime (docs/environment.md, "Spaces")."""

from __future__ import annotations

import numpy as np


def build_observation(image: np.ndarray, peer_keys: np.ndarray, own_key: np.ndarray,
                      budget: float, own_pose: np.ndarray | None = None,
                      peer_poses: np.ndarray | None = None,
                      copy: bool = True) -> dict[str, np.ndarray]:
    """The observation of one agent, or of many at once (any leading axes ``...``):
    ``image`` uint8 (..., H, W, 3) its own camera, ``peer_keys`` (..., N-1, D) the keys
    heard from its peers in peer order, ``own_key`` (..., D) what it compares them
    against, ``budget`` this step's per-agent budget over the bytes of asking every peer
    (1 = unlimited), and with ``observe_poses`` the broadcast pose estimates ``own_pose``
    (..., 12) and ``peer_poses`` (..., N-1, 12). Every entry has the space's dtype and is
    a fresh array (``copy=False``: the inputs themselves where they have that dtype, for
    callers that built them fresh)."""
    lead = np.shape(own_key)[:-1]
    arr = np.array if copy else np.asarray
    out = {"image": arr(image, np.uint8),
           "peer_keys": arr(peer_keys, np.float32),
           "own_key": arr(own_key, np.float32),
           "budget": np.full(lead + (1,), budget, np.float32)}
    if own_pose is not None:
        out["own_pose"] = arr(own_pose, np.float32)
        out["peer_poses"] = arr(peer_poses, np.float32)
    return out


def budget_level(bandwidth_budget: float | None, max_step_bytes: int) -> float:
    """The observation's budget entry: the per-agent budget over the bytes of asking
    every peer, at most 1 (1 without a budget)."""
    return 1.0 if bandwidth_budget is None else min(1.0, bandwidth_budget / max_step_bytes)
