"""Parsing a step's actions: every live agent's request bits (or single request) checked
and turned into the request matrix the link works on. The one parser: the ParallelEnv's
dict of per-agent actions (``parse_actions``) and ``BatchedSwarm``'s arrays
(``array_requests``) end in the same conversion."""

from __future__ import annotations

import numpy as np

from main_env.errors import ActionError


def peer_order(n: int, drone: int) -> tuple[int, ...]:
    """The drones that ``drone``'s per-peer entries (action bits, keys, infos) refer to,
    in order: the other drones of N, ascending (drone_2 of 6 -> (0, 1, 3, 4, 5))."""
    return tuple(b for b in range(n) if b != drone)


def peer_table(n: int) -> np.ndarray:
    """int (N, N-1): row a is ``peer_order(n, a)``."""
    return np.array([peer_order(n, a) for a in range(n)])


def parse_actions(actions: dict, agents: list[str], possible_agents: list[str],
                  peers: dict[str, tuple[int, ...]], single_request: bool) -> np.ndarray:
    """The request matrix bool (N, N) (row: asker, column: asked) of a step's ``actions``
    for the live ``agents``; ActionError names the agent and what is wrong with its
    action (a dict, every live agent and no other, numeric integers, the space's shape
    and range) before anything changes."""
    n = len(possible_agents)
    if not isinstance(actions, dict):
        raise ActionError(f"actions must be a dict agent -> action, got "
                          f"{type(actions).__name__}")
    unknown = [a for a in actions if a not in agents]
    if unknown:
        raise ActionError(f"actions for unknown or finished agent(s) {unknown}; live agents "
                          f"are {agents}")
    missing = [a for a in agents if a not in actions]
    if missing:
        raise ActionError(f"no action for agent(s) {missing}; every live agent must act")
    fast = _parse_fast(actions, agents, possible_agents, single_request)
    if fast is not None:
        return fast
    req = np.zeros((n, n), bool)
    for a, act in actions.items():
        i = possible_agents.index(a)
        order = peers[a]
        arr = np.asarray(act)
        if arr.dtype.kind not in "biuf":
            raise ActionError(f"{a}: action must be numeric, got dtype {arr.dtype}")
        if arr.dtype.kind == "f" and (not np.all(np.isfinite(arr))
                                      or not np.all(arr == np.round(arr))):
            raise ActionError(f"{a}: action must hold integers, got {arr.tolist()}")
        if single_request:
            if arr.size != 1 or arr.ndim > 1:
                raise ActionError(f"{a}: expected one integer in 0..{n - 1} "
                                  f"(Discrete({n})), got shape {arr.shape}")
            k = int(arr.reshape(()))
            if not 0 <= k < n:
                raise ActionError(f"{a}: action {k} outside 0..{n - 1}")
            if k > 0:
                req[i, order[k - 1]] = True
        else:
            if arr.shape != (n - 1,):
                raise ActionError(f"{a}: expected shape ({n - 1},) of 0/1 request bits "
                                  f"(MultiDiscrete), got shape {arr.shape}")
            if not np.all((arr == 0) | (arr == 1)):
                raise ActionError(f"{a}: request bits must be 0 or 1, got {arr.tolist()}")
            req[i, list(order)] = arr.astype(bool)
    return req


def array_requests(act: np.ndarray, n: int, single_request: bool,
                   lead: tuple[int, ...] = ()) -> np.ndarray:
    """bool (*lead, N, N) requests (row: asker, column: asked) of every drone's actions
    as one integer array: (*lead, N) choices in 0..N-1 (``single_request``: 0 asks
    nobody, k asks peer k-1) or (*lead, N, N-1) request bits in peer order (the other
    drones, ascending); ``lead`` are independent swarms (``BatchedSwarm``'s copies).
    ActionError names a wrong dtype, shape or value."""
    act = np.asarray(act)
    if act.dtype.kind not in "biu":
        raise ActionError(f"actions must be an integer array, got dtype {act.dtype}")
    want = tuple(lead) + ((n,) if single_request else (n, n - 1))
    if act.shape != want:
        raise ActionError(f"actions must have shape {want} ("
                          + ("copies, " if lead else "")
                          + (f"drones: Discrete({n}) choices" if single_request
                             else "drones, peers: 0/1 request bits") + f"), got {act.shape}")
    off = ~np.eye(n, dtype=bool)
    req = np.zeros((int(np.prod(lead, dtype=int)), n, n), bool)
    if single_request:
        flat = act.reshape(-1, n)
        if flat.size and (flat.min() < 0 or flat.max() >= n):
            raise ActionError(f"actions must lie in 0..{n - 1}, got {flat.min()}.."
                              f"{flat.max()}")
        peers = peer_table(n)
        c, a = np.nonzero(flat > 0)
        req[c, a, peers[a, flat[c, a] - 1]] = True
    else:
        if not ((act == 0) | (act == 1)).all():
            raise ActionError("request bits must be 0 or 1")
        req[:, off] = act.reshape(-1, n * (n - 1)).astype(bool)
    return req.reshape(*lead, n, n)


def _parse_fast(actions: dict, agents: list[str], possible_agents: list[str],
                single_request: bool) -> np.ndarray | None:
    """The request matrix in one vectorised check when every action is an integer
    array of the right shape holding 0/1 bits (the common case); None otherwise, and
    the per-agent checks then name what is wrong."""
    if single_request:
        return None
    n = len(possible_agents)
    rows = []
    for a in agents:
        arr = actions[a]
        if (type(arr) is not np.ndarray or arr.dtype.kind not in "iub"
                or arr.shape != (n - 1,)):
            return None
        rows.append(arr)
    bits = np.stack(rows)
    if bits.dtype.kind != "b" and not ((bits == 0) | (bits == 1)).all():
        return None
    full = np.zeros((n, n - 1), np.int64)  # finished agents ask nobody
    full[[possible_agents.index(a) for a in agents]] = bits
    return array_requests(full, n, False)
