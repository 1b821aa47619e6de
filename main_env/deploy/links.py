"""The swarm's link security: ZeroMQ CURVE, one key pair per drone.

Every drone's ROUTER is a CURVE server with its own key; its DEALERs to peers present
its own key too, and a ZAP handler admits only the swarm's drones' public keys, each under
its drone's name (``drone{i}``), so a server knows which drone is speaking
(``peer_of``) and checks it against the sender a message's header names.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from main_env.errors import ConfigError


@dataclass(frozen=True)
class SwarmKeys:
    """The CURVE keys of one swarm: one (public, secret) pair per drone (z85 text), which
    its server binds with and its requests present. The allowlist is every drone's public
    key, each naming its drone: a server admits only those, and knows from the key which
    drone is asking (the ZAP user id ``drone{i}``); every frame is encrypted. A process
    without one of these secret keys can neither inject nor read features, and one drone
    cannot speak as another."""

    drones: tuple[tuple[bytes, bytes], ...]

    @classmethod
    def generate(cls, n: int) -> SwarmKeys:
        import zmq

        return cls(tuple(zmq.curve_keypair() for _ in range(n)))

    @classmethod
    def in_folder(cls, folder: str | os.PathLike, n: int) -> SwarmKeys:
        """The keys of ``folder``/swarm-keys.json, made (mode 0600) if it has none yet."""
        path = Path(folder) / "swarm-keys.json"
        if not path.exists():
            keys = cls.generate(n)
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "w") as f:
                json.dump({"drones": [[p.decode(), s.decode()] for p, s in keys.drones]}, f)
            return keys
        doc = json.loads(path.read_text())
        if "drones" not in doc:
            raise ConfigError(f"{path} holds the old shared client key (one key for every "
                              f"drone, which proves membership, not identity); expected a "
                              f"key pair per drone: give a new folder to --keys")
        keys = cls(tuple((p.encode(), s.encode()) for p, s in doc["drones"]))
        if len(keys.drones) != n:
            raise ConfigError(f"{path} holds keys for {len(keys.drones)} drones; this swarm "
                              f"has {n} (make a new folder)")
        return keys

    def allowlist(self) -> dict[bytes, str]:
        """Each drone's public key (z85) -> its name, ``drone{i}``."""
        return {pub: f"drone{i}" for i, (pub, _) in enumerate(self.drones)}


def secure_server(sock, keys: SwarmKeys, index: int) -> None:
    """Make drone ``index``'s ROUTER a CURVE server with its own key (before it binds)."""
    sock.curve_publickey, sock.curve_secretkey = keys.drones[index]
    sock.curve_server = True


def secure_client(sock, keys: SwarmKeys, me: int, peer: int) -> None:
    """Make drone ``me``'s DEALER a CURVE client of drone ``peer``'s server, presenting
    ``me``'s own key (before it connects)."""
    sock.curve_publickey, sock.curve_secretkey = keys.drones[me]
    sock.curve_serverkey = keys.drones[peer][0]


class _SwarmDrones:
    """ZAP credentials: only the allowlist's keys are let in."""

    def __init__(self, allowed: dict[bytes, str]) -> None:
        self.allowed = allowed

    def callback(self, domain: str, key: bytes) -> bool:
        return key in self.allowed


def start_authenticator(ctx, keys: SwarmKeys):
    """A ZAP handler on ``ctx`` admitting only the swarm's drones' keys, each under its
    drone's name as the connection's user id (``peer_of``); stop() it."""
    from zmq.auth.thread import ThreadAuthenticator
    from zmq.utils import z85

    names = keys.allowlist()

    class _Named(ThreadAuthenticator):
        def curve_user_id(self, client_public_key: bytes) -> str:
            return names[z85.encode(client_public_key)]

    auth = _Named(ctx)
    auth.start()
    auth.configure_curve_callback(domain="*", credentials_provider=_SwarmDrones(names))
    return auth


def peer_of(frame) -> str | None:
    """The authenticated drone (``drone{i}``) a received ZeroMQ frame came from, or None
    on a link without CURVE."""
    import zmq

    try:
        user = frame.get("User-Id")
    except zmq.ZMQError:  # no ZAP on this link: no such property
        return None
    return user or None
