"""The agents' infos: one structure at reset and at every step, built in one place for
the ParallelEnv and ``BatchedSwarm``, and the privileged record kept apart from them.

Every agent's infos hold the keys of ``INFO_FIELDS``: what that drone knows of its own
step (its mIoU figures, bytes and links), each always of the same type and shape: scalars
as Python ``float``/``int``/``bool``, per-peer entries as numpy arrays of length N-1 in
the agent's peer order (``env.peer_order(agent)``: the other drones, ascending). At reset
nothing has happened yet: the mIoU figures are NaN, the byte counts 0, the link records
all False and ``t`` is -1. ``BatchedSwarm`` gives the same fields as arrays with leading
axes (copies, N).

``PRIVILEGED_FIELDS`` are what only the simulator knows (the true degraded drones, the
ground-truth coverage and the oracle's answer, the whole link's bytes): never in an
agent's infos by default, they come from ``env.privileged(agent)``, or with the env's
``privileged_infos=True`` also as ``infos[agent]["privileged"]``.
"""

from __future__ import annotations

import math

import numpy as np

#: name -> (numpy dtype, per agent: "scalar" or "peers" (N-1,), what it is)
INFO_FIELDS = {
    "miou": (np.float64, "scalar", "mIoU of the agent's fused output over its frame"),
    "miou_local": (np.float64, "scalar", "the same, of its own camera alone"),
    "miou_degraded_region": (np.float64, "scalar",
                             "fused mIoU in its degraded rectangle (a clean agent: the "
                             "whole frame)"),
    "miou_degraded_region_local": (np.float64, "scalar",
                                   "the same, of its own camera alone"),
    "bytes_sent": (np.int64, "scalar", "features granted to peers, keys, requests"),
    "bytes_received": (np.int64, "scalar", "delivered features and the peers' keys"),
    "feature_bytes_received": (np.int64, "scalar", "delivered features only"),
    "bytes_lost": (np.int64, "scalar", "granted features the link dropped"),
    "log2_bytes_received": (np.float64, "scalar", "log2(max(1, bytes_received))"),
    "requested": (np.bool_, "peers", "the peers the agent asked"),
    "granted": (np.bool_, "peers", "the requests the link admitted (budgets)"),
    "delivered": (np.bool_, "peers", "the granted messages that arrived (drops)"),
    "t": (np.int64, "scalar", "the frame index of the step described; -1 at reset"),
}


class PrivilegedInfoWarning(UserWarning):
    """An environment was made with ``privileged_infos=True``: ground truth in infos."""


PRIVILEGED_WARNING = ("privileged_infos=True puts ground truth (the true degraded drones, "
                      "the peers' coverage, the oracle's answer) into every agent's "
                      "infos['privileged']: for analysis only; a policy or wrapper that "
                      "reads it trains on the answer")

#: What only the simulator knows, per agent (same conventions; NaN/False/0 at reset).
PRIVILEGED_FIELDS = {
    "degraded": (np.bool_, "scalar", "whether its camera is truly degraded this episode"),
    "peer_coverage": (np.float32, "peers",
                      "share of its degraded cells each peer's frame covers (ground "
                      "truth; 0 for a clean agent)"),
    "oracle_peers": (np.bool_, "peers", "the peers of largest positive coverage"),
    "step_bytes_total": (np.int64, "scalar", "every byte on the whole link this step"),
}
ALL_FIELDS = {**INFO_FIELDS, **PRIVILEGED_FIELDS}


def step_info_arrays(fused: np.ndarray, local: np.ndarray, nbytes, req: np.ndarray,
                     granted: np.ndarray, delivered: np.ndarray, degraded: np.ndarray,
                     coverage: np.ndarray, t) -> dict[str, np.ndarray]:
    """Every field of ``ALL_FIELDS`` as arrays of leading shape ``(..., N)`` (``...``:
    independent swarms, none for one): ``fused``/``local`` (..., N, 2) frame and region
    mIoU, ``nbytes`` the step's ``StepBytes``, ``req``/``granted``/``delivered`` bool
    (..., N, N) (row: receiver), ``degraded`` bool (..., N), ``coverage`` (..., N, N-1)
    and ``t`` the step's frame index (one per swarm)."""
    n = req.shape[-1]
    lead = req.shape[:-2]
    off = ~np.eye(n, dtype=bool)

    def peers(m):  # (..., N, N) -> (..., N, N-1), each row in peer order
        return np.asarray(m, bool)[..., off].reshape(*lead, n, n - 1)

    coverage = np.asarray(coverage, np.float32)
    top = coverage.max(-1, keepdims=True)
    received = np.asarray(nbytes.received, np.int64)
    every = np.ones(lead + (n,), np.int64)
    return {
        "miou": fused[..., 0], "miou_local": local[..., 0],
        "miou_degraded_region": fused[..., 1], "miou_degraded_region_local": local[..., 1],
        "bytes_sent": nbytes.sent, "bytes_received": received,
        "feature_bytes_received": nbytes.feature_received, "bytes_lost": nbytes.lost,
        # math.log2 per entry: numpy's may differ in the last bit
        "log2_bytes_received": np.array([math.log2(max(1, int(r))) for r in received.flat]
                                        ).reshape(received.shape),
        "requested": peers(req), "granted": peers(granted), "delivered": peers(delivered),
        "degraded": np.asarray(degraded, bool), "peer_coverage": coverage,
        "oracle_peers": (coverage > 0) & (coverage == top),
        "step_bytes_total": every * np.asarray(nbytes.total, np.int64)[..., None],
        "t": every * np.asarray(t, np.int64)[..., None],
    }


def reset_info_arrays(degraded: np.ndarray) -> dict[str, np.ndarray]:
    """Every field at reset, for ``degraded`` bool (..., N): nothing measured yet."""
    degraded = np.asarray(degraded, bool)
    n = degraded.shape[-1]
    out = {}
    for name, (dtype, kind, _) in ALL_FIELDS.items():
        shape = degraded.shape + ((n - 1,) if kind == "peers" else ())
        fill = {np.float64: np.nan, np.float32: np.nan, np.int64: 0, np.bool_: False}[dtype]
        out[name] = np.full(shape, fill, dtype)
    out["degraded"] = degraded.copy()
    out["t"][...] = -1
    return out


def agent_infos(arrays: dict[str, np.ndarray], agents: list[str],
                fields: dict = INFO_FIELDS) -> dict[str, dict]:
    """One swarm's arrays (leading axis N) -> each agent's dict of ``fields``, with the
    types they name (Python scalars, numpy arrays of the field's dtype)."""
    # per field one conversion (Python scalars, or one fresh array whose rows the agents
    # get), then per agent its entry
    columns = {name: (np.asarray(arrays[name], dtype).tolist() if kind == "scalar"
                      else np.array(arrays[name], dtype=dtype))
               for name, (dtype, kind, _) in fields.items()}
    return {a: {name: col[i] for name, col in columns.items()} for i, a in enumerate(agents)}


def batched_infos(arrays: dict[str, np.ndarray],
                  fields: dict = INFO_FIELDS) -> dict[str, np.ndarray]:
    """The arrays (copies, N, ...) of ``fields`` with each one's dtype, as
    ``BatchedSwarm`` gives them."""
    return {name: np.asarray(arrays[name], dtype) for name, (dtype, _, _)
            in fields.items()}

