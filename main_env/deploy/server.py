"""A drone's server side in a swarm run: what it has published for its peers to ask for
(``Outbox``), the keys its peers pushed (``Inbox``), and the thread that answers their
requests (``serve``), every message checked (``read_message``) and every refusal counted
(``serve_stats``). The drone's own loop is ``deploy/drone.py``.
"""

from __future__ import annotations

import threading

from main_env.deploy.links import peer_of
from main_env.env.comm import WireError

#: Timesteps a drone keeps published for late askers, and the most requests (or pushed
#: keys) its server holds for timesteps not reached yet (beyond it the oldest are
#: dropped, counted).
KEEP_STEPS = 4
MAX_PENDING = 256
REPLY = {"feature_request": "feature_reply", "cell_request": "cell_reply"}


class Outbox:
    """What a drone has published per timestep, for its server thread to answer from."""

    def __init__(self) -> None:
        self.items: dict[int, dict] = {}
        self.latest = -1  # the last timestep published
        self.lock = threading.Lock()

    def put(self, t: int, item: dict) -> None:
        with self.lock:
            self.items[t] = item
            self.latest = max(self.latest, t)
            for old in [s for s in self.items if s < t - KEEP_STEPS]:  # late askers
                del self.items[old]

    def get(self, t: int) -> dict | None:
        with self.lock:
            return self.items.get(t)

    def gone(self, t: int) -> bool:
        """Whether timestep ``t`` was published and evicted (or skipped): never answerable."""
        with self.lock:
            return t not in self.items and t <= self.latest


class Inbox:
    """The keys peers have pushed, per timestep, until the drone's main thread takes a
    timestep's (``take``); a key for a timestep already taken is late (refused)."""

    def __init__(self) -> None:
        self.keys: dict[int, dict[int, tuple[list[bytes], int]]] = {}
        self.floor = 0  # timesteps below it are taken
        self.cond = threading.Condition()

    def put(self, t: int, sender: int, payload: list[bytes], nbytes: int) -> bool:
        """Keep a key message (``nbytes`` on the wire); False if it came too late."""
        with self.cond:
            if t < self.floor:
                return False
            self.keys.setdefault(t, {})[sender] = (payload, nbytes)
            for old in sorted(self.keys)[:-MAX_PENDING]:  # a peer far ahead: oldest go
                del self.keys[old]
            self.cond.notify_all()
            return True

    def take(self, t: int, senders: list[int], timeout: float) -> dict:
        """{sender: (payload, bytes)} of the keys for ``t`` that arrive from ``senders``
        within ``timeout`` seconds; later ones for ``t`` are refused."""
        with self.cond:
            self.cond.wait_for(lambda: set(senders) <= set(self.keys.get(t, {})), timeout)
            got = self.keys.pop(t, {})
            self.floor = max(self.floor, t + 1)
            for old in [s for s in self.keys if s < self.floor]:
                del self.keys[old]
            return {b: got[b] for b in senders if b in got}


def read_message(frames: list[bytes], me: int, n: int, who: str | None = None):
    """(header, payload) of a message a drone ``me`` of ``n`` received (``frames``
    without the ROUTER's identity frame), checked: a header (``comm.Header.decode``)
    addressed to ``me`` from another drone of the swarm, and on a CURVE link (``who``,
    the authenticated drone) from the drone it names. WireError otherwise."""
    from main_env.env.comm import Header

    head, payload = Header.decode(frames)
    if head.receiver != me or not 0 <= head.sender < n or head.sender == me:
        raise WireError(f"message from drone {head.sender} to drone {head.receiver}; "
                        f"drone {me} of {n} takes only messages to itself from its peers")
    if who is not None and who != f"drone{head.sender}":
        raise WireError(f"{who} sent a message naming drone {head.sender} as its sender")
    return head, payload


def serve_stats() -> dict:
    """A server thread's counters (guarded by their "lock"): per timestep the bytes of
    its replies per receiver and of the keys it took in."""
    return {"lock": threading.Lock(), "answered": 0, "malformed": 0, "stale_requests": 0,
            "dropped_requests": 0, "late_keys": 0, "pending": 0, "asked_by": {},
            "replies_sent": {}, "key_bytes": {}}


def serve(sock, me: int, n: int, outbox: Outbox, inbox: Inbox, stop: threading.Event,
           stats: dict) -> None:
    """Drone ``me``'s server: keeps the keys peers push (``inbox``) and answers their
    feature and cell requests with what the outbox holds for the timestep (waiting for
    it, up to ``MAX_PENDING`` requests; one for a timestep already gone is dropped at
    once). Everything refused is counted in ``stats``."""
    import zmq

    from main_env.env.comm import Header

    def count(name: str, k: int = 1) -> None:
        with stats["lock"]:
            stats[name] += k

    pending: list = []
    while not stop.is_set():
        if sock.poll(10, zmq.POLLIN):
            while True:
                try:
                    frames = sock.recv_multipart(zmq.NOBLOCK, copy=False)
                except zmq.Again:
                    break
                who = peer_of(frames[0])  # the authenticated drone (CURVE), or None
                try:
                    head, payload = read_message([f.bytes for f in frames[1:]], me, n, who)
                except WireError:
                    count("malformed")
                    continue
                with stats["lock"]:
                    name = who or f"drone{head.sender}"
                    stats["asked_by"][name] = stats["asked_by"].get(name, 0) + 1
                if head.kind == "key":
                    size = sum(len(f) for f in frames[1:])
                    if inbox.put(head.t, head.sender, payload, size):
                        with stats["lock"]:
                            got = stats["key_bytes"]
                            got[head.t] = got.get(head.t, 0) + size
                    else:
                        count("late_keys")
                elif head.kind in REPLY:
                    pending.append((frames[0].bytes, head, payload))
                else:
                    count("malformed")
        keep = []
        for ident, head, payload in pending:
            item = outbox.get(head.t)
            if item is None:
                if outbox.gone(head.t):  # evicted or never published: never answerable
                    count("stale_requests")
                else:
                    keep.append((ident, head, payload))
                continue
            try:
                if head.kind == "cell_request":
                    if "cells" not in item or len(payload) != 1:
                        raise WireError("a cell request in a swarm that sends whole maps, "
                                        "or not one payload frame")
                    body = item["cells"](payload[0])
                else:
                    if payload:
                        raise WireError("a feature request carries no payload")
                    body = item["features"]
            except WireError:
                count("malformed")
                continue
            reply = Header(REPLY[head.kind], item["codec"], me, head.sender, head.t,
                           head.request, item["shape"]).encode(body)
            sock.send_multipart([ident, *reply])
            with stats["lock"]:
                per = stats["replies_sent"].setdefault(head.t, {})
                per[head.sender] = per.get(head.sender, 0) + sum(len(f) for f in reply)
                stats["answered"] += 1
        if len(keep) > MAX_PENDING:  # a peer far ahead, or flooding: the oldest go
            count("dropped_requests", len(keep) - MAX_PENDING)
            keep = keep[-MAX_PENDING:]
        pending = keep
        with stats["lock"]:
            stats["pending"] = len(pending)
