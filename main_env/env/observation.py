"""The agents' observation, built in one place for the ParallelEnv, ``BatchedSwarm`` and
the per-drone runtime (docs/environment.md, "Spaces")."""

from __future__ import annotations

import gymnasium
import numpy as np

from main_env.env.comm import POSE_DIM
from main_env.env.feedback import FEEDBACK_DIM


def build_observation(image: np.ndarray, peer_keys: np.ndarray, own_key: np.ndarray,
                      budget: float, own_pose: np.ndarray | None = None,
                      peer_poses: np.ndarray | None = None,
                      copy: bool = True, feedback: np.ndarray | None = None,
                      need: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The observation of one agent, or of many at once (any leading axes ``...``):
    ``image`` uint8 (..., H, W, 3) its own camera, ``peer_keys`` (..., N-1, D) the keys
    heard from its peers in peer order, ``own_key`` (..., D) what it compares them
    against, ``budget`` this step's per-agent budget over the bytes of asking every peer
    (1 = unlimited), and with ``observe_poses`` the broadcast pose estimates ``own_pose``
    (..., 12) and ``peer_poses`` (..., N-1, 12), and with ``observe_feedback`` what its
    last step's replies did, ``feedback`` (..., N-1, 6) (``env/feedback.py``), and with
    a learned ``need_map`` the cells its own need map judges dirty, ``need`` (..., Hs,
    Ws) 0 or 1. Every
    entry has the space's dtype and is a fresh array (``copy=False``: the inputs
    themselves where they have that dtype, for callers that built them fresh)."""
    lead = np.shape(own_key)[:-1]
    arr = np.array if copy else np.asarray
    out = {"image": arr(image, np.uint8),
           "peer_keys": arr(peer_keys, np.float32),
           "own_key": arr(own_key, np.float32),
           "budget": np.full(lead + (1,), budget, np.float32)}
    if own_pose is not None:
        out["own_pose"] = arr(own_pose, np.float32)
        out["peer_poses"] = arr(peer_poses, np.float32)
    if feedback is not None:
        out["feedback"] = arr(feedback, np.float32)
    if need is not None:
        out["need"] = np.asarray(need, np.float32)
    return out


def budget_level(bandwidth_budget: float | None, max_step_bytes: int) -> float:
    """The observation's budget entry: the per-agent budget over the bytes of asking
    every peer, at most 1 (1 without a budget)."""
    return 1.0 if bandwidth_budget is None else min(1.0, bandwidth_budget / max_step_bytes)


def observation_space(n: int, h: int, w: int, key_dim: int,
                      observe_poses: bool = False,
                      observe_feedback: bool = False,
                      need_grid: tuple[int, int] | None = None) -> gymnasium.spaces.Dict:
    """The space ``build_observation``'s entries lie in, for a swarm of ``n`` drones with
    (h, w) images and keys of ``key_dim``."""
    def box(shape):
        return gymnasium.spaces.Box(-np.inf, np.inf, shape, np.float32)

    return gymnasium.spaces.Dict({
        "image": gymnasium.spaces.Box(0, 255, (h, w, 3), np.uint8),
        "peer_keys": box((n - 1, key_dim)),
        "own_key": box((key_dim,)),
        "budget": gymnasium.spaces.Box(0.0, 1.0, (1,), np.float32),
        **({"own_pose": box((POSE_DIM,)), "peer_poses": box((n - 1, POSE_DIM))}
           if observe_poses else {}),
        **({"feedback": gymnasium.spaces.Box(-1.0, 1.0, (n - 1, FEEDBACK_DIM), np.float32)}
           if observe_feedback else {}),
        **({"need": gymnasium.spaces.Box(0.0, 1.0, tuple(need_grid), np.float32)}
           if need_grid is not None else {}),
    })


def action_space(n: int, single_request: bool = False) -> gymnasium.spaces.Space:
    """``MultiDiscrete([2] * (n-1))``: bit k asks the agent's k-th peer; with
    ``single_request``, ``Discrete(n)``: 0 asks nobody, k asks peer k-1."""
    return (gymnasium.spaces.Discrete(n) if single_request
            else gymnasium.spaces.MultiDiscrete([2] * (n - 1)))
