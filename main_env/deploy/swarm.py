"""The distributed swarm runtime: one process per drone, real messages between them.

Each drone process owns its camera (the recorded episode's frames, degraded as the
environment degrades them for the same seed), its own MAIN, and two ZeroMQ sockets on
TCP (loopback by default): a ROUTER that answers peers' requests, and a DEALER per peer
for its own requests. Per timestep a drone

1. encodes its image and publishes its features, pooling-switch codes and key;
2. asks every peer for its key (the handshake), builds the observation the environment
   would give it, and lets its policy choose whom to ask;
3. requests those peers' features, serialized with the environment's codec (fp32, fp16
   or int8, as bytes on the wire; switch codes packed 2 bits each), waiting at most
   ``timeout_s`` for each;
4. aligns what arrived with MAIN (in a registered swarm, ``alignment="pose"`` or
   ``"pose+learned"``: each reply also carries the sender's pose estimate, intrinsics and
   sub-sampled depth, and the drone warps it with its own pose estimate, the
   environment's ``registration.register``; with ``send="needed"`` the request carries
   the drone's pose, intrinsics and dirt-estimate mask, and the peer answers with only
   the cells its warp fills there, ``needed_reply``), fuses (``perception.fuse``, the
   environment's own code) and decodes locally.

A peer that does not answer in time (killed, hung) is skipped: the drone fuses what did
arrive, or keeps its local output. Every drone logs the bytes it put on and took off the
wire and each request's latency; its segmentations are written per timestep, and equal
the environment's for the same episode, policy and codec (tests/test_swarm.py).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import threading
import time
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import torch

from main_env.env.comm import Codec, WireError
from main_env.errors import ConfigError


@dataclass(frozen=True)
class SwarmConfig:
    data: str | None = None  # a recorded dataset; None: the demo preset
    split: str = "test"
    seed: int = 0  # the environment's reset seed: episode, degraded drones, rectangles
    steps: int = 4
    policy: str = "allcomm"  # a deployable policy: nocomm, allcomm, handshake:DIR, ppo:DIR
    codec: str = "fp16"
    timeout_s: float = 5.0
    host: str = "127.0.0.1"
    # ZeroMQ CURVE on every link (authenticated and encrypted): "auto" turns it on when
    # the drones bind anything but loopback; "on" or "off" force it.
    curve: str = "auto"
    # A folder of the swarm's CURVE keys (made there on first use, then read: copy it to
    # every host of a multi-host run); None: fresh keys for this run only.
    keys: str | None = None
    # Fault injection: drone -> timestep at which its process dies (os._exit, no goodbye).
    kill: dict = field(default_factory=dict)
    env: dict = field(default_factory=dict)  # further EnvConfig keywords

    def env_config(self) -> dict:
        return {"data": self.data, "split": self.split, "max_cycles": self.steps,
                "codec": self.codec, **self.env}

    def uses_curve(self) -> bool:
        if self.curve not in ("auto", "on", "off"):
            raise ConfigError(f"curve must be auto, on or off, got {self.curve!r}")
        loopback = self.host in ("127.0.0.1", "localhost", "::1")
        return self.curve == "on" or (self.curve == "auto" and not loopback)


# ---------------------------------------------------------------------- link security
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


# ---------------------------------------------------------------------- wire format
def encode_features(f: torch.Tensor, codec: str) -> list[bytes]:
    """Features (K, Hs, Ws) float32 as the codec sends them: frames of bytes."""
    return Codec(codec).encode(f)


def decode_features(frames: list[bytes], codec: str, shape: tuple) -> torch.Tensor:
    """The receiver's float32 features; equal to ``comm.apply_codec`` of the sent ones.
    A malformed message raises ``WireError``."""
    return Codec(codec).decode(frames, shape)


def decode_message(frames: list[bytes], codec: str, shape: tuple, code_shapes: list
                   ) -> tuple[torch.Tensor, list[np.ndarray]]:
    """A feature reply: the features, then (``code_shapes`` given) one 2-bit frame of
    switch codes per local stage. Every frame is checked; WireError otherwise."""
    from main_env.models import switches

    n = len(Codec(codec).frame_lengths(shape))
    if len(frames) != n + len(code_shapes):
        raise WireError(f"feature reply has {len(frames)} frames, expected "
                        f"{n + len(code_shapes)}")
    for i, (blob, s) in enumerate(zip(frames[n:], code_shapes, strict=True)):
        if len(blob) != -(-int(np.prod(s)) // 4):  # 2 bits per switch
            raise WireError(f"switch frame {i} holds {len(blob)} bytes, expected "
                            f"{-(-int(np.prod(s)) // 4)}")
    codes = [switches.from_wire(blob, s) for blob, s in zip(frames[n:], code_shapes,
                                                           strict=True)]
    return decode_features(frames[:n], codec, shape), codes


def _cell_blocks(code: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """A stage's codes (C, h, w) on a feature grid (Hs, Ws) -> per feature cell its
    r x r stage cells (Hs*Ws, C, r, r), r = h / Hs (``MAIN.gather_codes``'s layout)."""
    c, h, w = code.shape
    hs, ws = grid
    r = h // hs
    return code.reshape(c, hs, r, ws, r).permute(1, 3, 0, 2, 4).reshape(hs * ws, c, r, r)


def needed_reply(payload: bytes, sensor, f: torch.Tensor, codes: list[np.ndarray],
                 stride: int, shape: tuple[int, int], codec: str) -> list[bytes]:
    """A sender's ``send="needed"`` reply to a cell request (``comm.encode_request``): its
    whole depth map warped with the request's pose into the receiver's grid, and for the
    receiver cells the request names that the warp fills, the cell list, their votes and
    the sender cells' features (``comm.CellReply``), then per local stage the switch codes
    those cells sample (2 bits each, ``MAIN.gather_codes``), what the environment's
    ``send="needed"`` fuses. ``sensor``: the sender's own ``SensorRecord``; f (K, Hs, Ws);
    codes: its uint8 switch codes per stage (C, h, w). WireError: a malformed request."""
    from main_env.env.comm import CellReply, decode_request
    from main_env.models import switches
    from main_env.models.main import MAIN
    from main_env.models.registration import warp

    k, hs, ws = f.shape
    pose, K, wanted = decode_request(payload, (hs, ws))
    al = warp(sensor, pose, K, shape, stride)
    rc = np.flatnonzero((wanted & (al.score > al.nomatch)).ravel())
    sc = al.index.ravel()[rc]
    area = stride * stride
    votes = np.rint(np.stack([al.score.ravel()[rc], al.nomatch.ravel()[rc]]) * area)
    frames = CellReply(codec, k, hs * ws, area).encode(rc, votes, f.reshape(k, -1)[:, sc])
    index = torch.from_numpy(np.where(al.index < hs * ws, al.index, 0))[None]
    gathered = MAIN.gather_codes([torch.from_numpy(c).long()[None] for c in codes], index)
    return frames + [switches.to_wire(_cell_blocks(g[0], (hs, ws))[rc].numpy())
                     for g in gathered]


def decode_needed(frames: list[bytes], codec: str, shape: tuple, code_shapes: list,
                  area: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor,
                                      torch.Tensor, list]:
    """A ``send="needed"`` reply as the receiver fuses it, in its own grid: (features
    (1, K, Hs, Ws), nan where no cell arrived; index (1, Hs, Ws), each cell its own;
    match score and no-match share (1, Hs, Ws) from the votes, 0 and 1 where nothing
    arrived; switch codes per stage int64 (1, C, h, w)). ``shape`` = (K, Hs, Ws),
    ``code_shapes`` the stages' (C, h, w). Every frame is checked; WireError otherwise."""
    from main_env.env.comm import CellReply
    from main_env.models import switches

    k, hs, ws = shape
    n_st = len(code_shapes)
    if len(frames) < 2 + n_st:
        raise WireError(f"cell reply has {len(frames)} frames, expected at least {2 + n_st}")
    cells, votes, values = CellReply(codec, k, hs * ws, area).decode(
        frames[:len(frames) - n_st])
    m = len(cells)
    feats = torch.full((k, hs * ws), float("nan"))
    feats[:, torch.from_numpy(cells)] = values
    score = np.zeros(hs * ws, np.float32)
    nomatch = np.ones(hs * ws, np.float32)
    score[cells] = votes[0] / area
    nomatch[cells] = votes[1] / area
    codes = []
    for i, (blob, (c, h, w)) in enumerate(zip(frames[len(frames) - n_st:], code_shapes,
                                              strict=True)):
        r = h // hs
        want = -(-m * c * r * r // 4)
        if len(blob) != want:
            raise WireError(f"switch frame {i} holds {len(blob)} bytes, expected {want}")
        blocks = np.zeros((hs * ws, c, r, r), np.uint8)
        blocks[cells] = switches.from_wire(blob, (m, c, r, r))
        grid = torch.from_numpy(blocks).reshape(hs, ws, c, r, r).permute(2, 0, 3, 1, 4)
        codes.append(grid.reshape(1, c, h, w).long())
    index = torch.arange(hs * ws).view(1, hs, ws)
    return (feats.view(1, k, hs, ws), index, torch.from_numpy(score).view(1, hs, ws),
            torch.from_numpy(nomatch).view(1, hs, ws), codes)


# ---------------------------------------------------------------------- one drone
#: Timesteps a drone keeps published for late askers, and the most requests its server
#: holds for timesteps it has not published yet (beyond it the oldest are dropped, counted).
KEEP_STEPS = 4
MAX_PENDING = 256


class _Outbox:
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


def parse_request(msg: list[bytes]) -> tuple[bytes, bytes, bytes, int, bytes] | None:
    """A ROUTER's request [peer identity, request id, kind, timestep] (kind key or feat),
    or [..., timestep, payload] (kind cells: ``send="needed"``, the payload a
    ``comm.encode_request``), checked field by field: (identity, request id, kind, t,
    payload or b""), or None (wrong frame count, unknown kind, a timestep that is not a
    small non-negative integer)."""
    if len(msg) not in (4, 5) or len(msg[1]) > 32:
        return None
    if msg[2] not in ((b"key", b"feat") if len(msg) == 4 else (b"cells",)):
        return None
    t = msg[3]
    if not (0 < len(t) <= 9 and t.isdigit()):
        return None
    return msg[0], msg[1], msg[2], int(t), msg[4] if len(msg) == 5 else b""


def serve_stats() -> dict:
    """A server thread's counters (guarded by their "lock")."""
    return {"lock": threading.Lock(), "bytes_sent": 0, "answered": 0,
            "malformed_requests": 0, "stale_requests": 0, "dropped_requests": 0,
            "pending": 0, "asked_by": {}}


def _serve(sock, outbox: _Outbox, stop: threading.Event, stats: dict) -> None:
    """Answer [request id, kind, t] with what the outbox holds for t (waits for it, up to
    ``MAX_PENDING`` requests; one for a timestep already gone is dropped at once). Drops
    are counted in ``stats``: ``stale_requests`` and ``dropped_requests``."""
    import zmq
    pending: list = []
    while not stop.is_set():
        if sock.poll(10, zmq.POLLIN):
            while True:
                try:
                    frames = sock.recv_multipart(zmq.NOBLOCK, copy=False)
                except zmq.Again:
                    break
                who = peer_of(frames[0])  # the authenticated drone (CURVE), or None
                if who is not None:
                    with stats["lock"]:
                        stats["asked_by"][who] = stats["asked_by"].get(who, 0) + 1
                pending.append([f.bytes for f in frames])
        keep = []
        for msg in pending:
            request = parse_request(msg)
            if request is None:  # not [id, request id, b"key"|b"feat", t]: dropped
                with stats["lock"]:
                    stats["malformed_requests"] += 1
                continue
            ident, rid, kind, t, payload = request
            item = outbox.get(t)
            if item is None:
                if outbox.gone(t):  # evicted or never published: it cannot be answered
                    with stats["lock"]:
                        stats["stale_requests"] += 1
                else:
                    keep.append(msg)
                continue
            if kind == b"cells":
                if "cells" not in item:  # this swarm sends whole maps: not answered
                    continue
                try:
                    frames = item["cells"](payload)
                except WireError:
                    with stats["lock"]:
                        stats["malformed_requests"] += 1
                    continue
            else:
                frames = item["key"] if kind == b"key" else item["features"]
            sock.send_multipart([ident, rid, *frames])
            with stats["lock"]:
                stats["bytes_sent"] += sum(len(f) for f in frames)
                stats["answered"] += 1
        if len(keep) > MAX_PENDING:  # a peer far ahead, or flooding: the oldest go
            with stats["lock"]:
                stats["dropped_requests"] += len(keep) - MAX_PENDING
            keep = keep[-MAX_PENDING:]
        pending = keep
        with stats["lock"]:
            stats["pending"] = len(pending)


def _drone(index: int, cfg: SwarmConfig, ports_in, port_out, out_dir: str,
           keys: SwarmKeys | None = None) -> None:
    """One drone's process (see the module docstring)."""
    import zmq

    from main_env import swarm_perception_v0
    from main_env.data.schema import SensorRecord
    from main_env.data.sensors import dirt_estimate
    from main_env.env.comm import (
        decode_geometry,
        decode_pose,
        encode_geometry,
        encode_request,
        pose_vector,
    )
    from main_env.env.observation import build_observation
    from main_env.env.perception import Received, fuse
    from main_env.models import switches
    from main_env.models.registration import DEPTH_FACTOR, received_geometry, register
    from main_env.models.segnet import class_ids
    from main_env.policies.base import reset_policy, to_env_action
    from main_env.policies.registry import make_policy

    torch.set_num_threads(1)
    ctx = zmq.Context()
    auth = start_authenticator(ctx, keys) if keys is not None else None
    server = ctx.socket(zmq.ROUTER)
    server.setsockopt(zmq.LINGER, 0)
    if keys is not None:
        secure_server(server, keys, index)
    port = server.bind_to_random_port(f"tcp://{cfg.host}")
    port_out.put((index, port))
    ports = ports_in.get()  # every drone's port, once all have bound

    # The drone's camera and configuration: the recorded episode, degraded as the
    # environment degrades it for this seed. Perception below is the drone's own.
    env = swarm_perception_v0.parallel_env(**cfg.env_config())
    env.reset(seed=cfg.seed)
    agent = env.possible_agents[index]
    model = env.perception.model
    grid = env.config.key_grid
    policy = make_policy(cfg.policy)  # no environment: a privileged policy is refused
    reset_policy(policy, env, seed=cfg.seed)  # an AgentView: nothing privileged
    peers = env.peer_order(agent)
    clients = {}
    for b in peers:
        s = ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        if keys is not None:
            secure_client(s, keys, index, b)
        s.connect(f"tcp://{cfg.host}:{ports[b]}")
        clients[b] = s
    outbox, stop = _Outbox(), threading.Event()
    stats = serve_stats()
    thread = threading.Thread(target=_serve, args=(server, outbox, stop, stats), daemon=True)
    thread.start()
    rid = 0

    def ask(targets: list[int], kind: bytes, t: int, payload: bytes | None = None) -> dict:
        """Send one request to each target (with ``payload``, a cell request); collect
        replies until the deadline. Returns {peer: (frames, latency s)}; a late or
        missing peer is absent."""
        nonlocal rid
        rid += 1
        tag = str(rid).encode()
        sent = {}
        for b in targets:
            clients[b].send_multipart([tag, kind, str(t).encode()]
                                      + ([payload] if payload is not None else []))
            sent[b] = time.perf_counter()
        got: dict = {}
        deadline = time.perf_counter() + cfg.timeout_s
        poller = zmq.Poller()
        for b in targets:
            poller.register(clients[b], zmq.POLLIN)
        while len(got) < len(targets):
            left = deadline - time.perf_counter()
            if left <= 0:
                break
            for sock, _ in poller.poll(int(left * 1000) + 1):
                b = next(p for p, s in clients.items() if s is sock)
                frames = sock.recv_multipart()
                if frames[0] == tag and b in sent:
                    got[b] = (frames[1:], time.perf_counter() - sent[b])
        return got

    log, preds = [], []
    world = env.world
    registered = env.config.registered
    observe_poses = env.config.observe_poses
    needed = env.config.send == "needed"
    stride = env.h // model.grid[0]
    depth_shape = (env.h // DEPTH_FACTOR, env.w // DEPTH_FACTOR)
    t0 = world.t0
    key_codec = Codec(env.config.key_codec)
    with torch.no_grad():
        for step in range(world.length):  # steps, or fewer where the episode is shorter
            t = t0 + step
            if cfg.kill.get(index) == step:
                os._exit(17)  # a crash: no goodbye, sockets vanish
            image = world.image(world.frame_key(index, t))
            img = torch.from_numpy(image[None]).permute(0, 3, 1, 2).contiguous()
            f, skips = model.infer_encode(img)
            keys_, queries = env.perception.describe([f[0]], grid)
            key, query = keys_[0], queries[0]  # what it broadcasts; what it compares with
            codes = [switches.pack(idx[0]) for idx, _ in skips]
            k_ch, hs, ws = f.shape[1:]
            features = encode_features(f[0], cfg.codec)
            if model.cfg.switches == "peer":
                features += [switches.to_wire(c) for c in codes]
            item = {}
            if registered:  # its pose estimate, intrinsics and sub-sampled depth too
                own = world.sensor(world.frame_key(index, t), world.pose_draw)
                geo = received_geometry(own)
                features += encode_geometry(geo.pose, geo.K, geo.depth)
            if needed:  # a cell request is answered from this drone's own data for t
                item["cells"] = partial(needed_reply, sensor=own, f=f[0],
                                        codes=codes if model.cfg.switches == "peer"
                                        else [], stride=stride,
                                        shape=(env.h, env.w), codec=cfg.codec)
            key_shape = (1, 1, key.size)  # a key is one channel of D numbers
            key_frames = key_codec.encode(torch.from_numpy(key).view(key_shape))
            if observe_poses:  # the broadcast key carries this drone's pose estimate
                own_pose = pose_vector(world.sensor(world.frame_key(index, t),
                                                    world.pose_draw).pose)
                key_frames = key_frames + [own_pose.astype("<f4").tobytes()]
            outbox.put(t, {"features": features, "key": key_frames, **item})
            # Handshake: every peer's key, as the environment's observation holds them.
            keys = ask(peers, b"key", t)
            heard = np.zeros((len(peers), key.size), np.float32)
            poses = np.zeros((len(peers), 12), np.float32)
            malformed = []
            for k, b in enumerate(peers):
                if b in keys:
                    try:
                        frames = keys[b][0]
                        if observe_poses:
                            if not frames:
                                raise WireError("key message has no frames")
                            poses[k] = decode_pose(frames[-1])
                            frames = frames[:-1]
                        heard[k] = key_codec.decode(frames, key_shape).view(-1).numpy()
                    except WireError:
                        malformed.append(b)
                        del keys[b]
            obs = build_observation(image, heard, query, 1.0,  # no budget in the runtime
                                    own_pose if observe_poses else None,
                                    poses if observe_poses else None)
            bits = np.asarray(policy.act_all({agent: obs})[agent], np.int64)
            action = to_env_action(env, bits)
            want = [b for k, b in enumerate(peers) if bits[k]]
            if needed:  # the request: this drone's pose, intrinsics and its dirt estimate
                mine = world.sensor(world.frame_key(index, t), world.pose_draw)
                replies = ask(want, b"cells", t, encode_request(
                    mine.pose, mine.K, dirt_estimate(mine.rgb, stride)))
            else:
                replies = ask(want, b"feat", t)
            received = []
            fa = f
            peer = model.cfg.switches == "peer"
            for b in sorted(replies):  # the environment's message order
                frames, _ = replies[b]
                try:  # a malformed reply is dropped and counted, never fused
                    geometry = None
                    if needed:
                        got = decode_needed(frames, cfg.codec, (k_ch, hs, ws),
                                            [c.shape for c in codes] if peer else [],
                                            stride * stride)
                        received.append((b, got[0], got[4] if peer else None, got[1:4]))
                        continue
                    if registered:
                        pose, K, depth = decode_geometry(frames[-3:], depth_shape)
                        geometry = SensorRecord(np.zeros((0, 0, 3), np.uint8), depth, pose,
                                                K, 0.0)
                        frames = frames[:-3]
                    fb, blobs = decode_message(frames, cfg.codec, (k_ch, hs, ws),
                                               [c.shape for c in codes] if peer else [])
                except WireError:
                    malformed.append(b)
                    continue
                peer_codes = ([torch.from_numpy(c).long()[None] for c in blobs] if peer
                              else None)
                received.append((b, fb[None], peer_codes, geometry))
            if received and needed:  # the alignment arrived with the cells
                msgs = [Received(fb, *al, peer_codes) for _, fb, peer_codes, al in received]
            elif received and registered:
                # the one registered alignment the environment computes, from this
                # drone's own sensors and what each reply carried
                own = world.sensor(world.frame_key(index, t), world.pose_draw)
                msgs = []
                for _, fb, peer_codes, geometry in received:
                    got = register(own, geometry, env.config.alignment, stride,
                                   fa[0].numpy(), fb[0].numpy(), env.config.window_radius,
                                   env.config.refine, env.perception.window())
                    al = got.alignment
                    idx = np.where(al.index < model.no_match, al.index, 0)
                    msgs.append(Received(fb, torch.from_numpy(idx)[None].long(),
                                         torch.from_numpy(al.score)[None],
                                         torch.from_numpy(al.nomatch)[None], peer_codes))
            elif received:
                got = model.infer_match(
                    fa.expand(len(received), -1, -1, -1), torch.cat([r[1] for r in received]))
                msgs = [Received(fb, got.index[j:j + 1], got.score[j:j + 1],
                                 got.nomatch[j:j + 1], peer_codes)
                        for j, (_, fb, peer_codes, _) in enumerate(received)]
            else:
                msgs = []
            fused, dec_skips = fuse(model, fa, skips, msgs)
            pred = class_ids(model.infer_decode(fused, dec_skips))[0].numpy()
            preds.append(pred)
            log.append({
                "t": int(t), "action": np.asarray(action).tolist(), "asked": want,
                "received": sorted(replies), "timed_out": sorted(set(want) - set(replies)),
                "keys_missing": sorted(set(peers) - set(keys)),
                "malformed": sorted(malformed),
                "bytes_received": int(sum(len(x) for fr, _ in keys.values() for x in fr)
                                      + sum(len(x) for fr, _ in replies.values() for x in fr)),
                "feature_bytes_received": int(sum(len(x) for fr, _ in replies.values()
                                                  for x in fr)),
                "feature_latency_ms": {str(b): 1000 * lat for b, (_, lat) in replies.items()},
                "key_latency_ms": {str(b): 1000 * lat for b, (_, lat) in keys.items()},
                **({"peer_poses": poses.tolist()} if observe_poses else {}),
            })
    # Keep answering late peers for a moment, then leave.
    time.sleep(min(cfg.timeout_s, 1.0))
    stop.set()
    thread.join()
    out = Path(out_dir)
    np.save(out / f"drone{index}.npy", np.stack(preds))
    with stats["lock"]:
        counts = {k: v for k, v in stats.items() if k != "lock"}
        counts["asked_by"] = dict(stats["asked_by"])
    (out / f"drone{index}.json").write_text(json.dumps(
        {"drone": index, "degraded": index in world.degraded, "steps": log,
         **counts,
         "episode": world.episode.name, "t0": int(t0)}))
    for s in clients.values():
        s.close()
    server.close()
    if auth is not None:
        auth.stop()
    ctx.term()


# ---------------------------------------------------------------------- the swarm
def run_swarm(cfg: SwarmConfig, out: str | os.PathLike, drones: int | None = None) -> dict:
    """Start one process per drone, wait for them, and summarise what they logged into
    ``out``/swarm.json (per-drone segmentations in ``out``/droneI.npy)."""
    from main_env import swarm_perception_v0
    from main_env.policies.registry import make_policy

    probe = swarm_perception_v0.parallel_env(**cfg.env_config())
    n = probe.n
    make_policy(cfg.policy)  # unknown names and privileged ones (no env): ConfigError
    probe.close()
    if drones is not None and drones != n:
        raise ConfigError(f"--drones {drones}: the dataset records {n} drones; expected "
                          f"{n} (one process per recorded drone)")
    bad = [d for d in cfg.kill if not 0 <= int(d) < n]
    if bad:
        raise ConfigError(f"kill names drones {bad}; expected indices in 0..{n - 1}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    keys = None
    if cfg.uses_curve():
        keys = SwarmKeys.in_folder(cfg.keys, n) if cfg.keys else SwarmKeys.generate(n)
    ctx = mp.get_context("spawn")
    port_q, ports_qs = ctx.Queue(), [ctx.Queue() for _ in range(n)]
    procs = [ctx.Process(target=_drone, args=(i, cfg, ports_qs[i], port_q, str(out), keys),
                         name=f"drone{i}") for i in range(n)]
    t_start = time.perf_counter()
    for p in procs:
        p.start()
    ports = {}
    while len(ports) < n:
        i, port = port_q.get(timeout=300)
        ports[i] = port
    for q in ports_qs:
        q.put(ports)
    for p in procs:
        p.join()
    wall = time.perf_counter() - t_start
    drones_doc = []
    for i, p in enumerate(procs):
        path = out / f"drone{i}.json"
        doc = json.loads(path.read_text()) if path.exists() else None
        drones_doc.append({"drone": i, "exitcode": p.exitcode,
                           "killed_at": cfg.kill.get(i), "log": doc})
    summary = {"config": {**asdict(cfg), "kill": {str(k): v for k, v in cfg.kill.items()}},
               "curve": keys is not None, "drones": n, "wall_seconds": wall,
               "per_drone": drones_doc}
    summary["totals"] = _totals(drones_doc)
    (out / "swarm.json").write_text(json.dumps(summary, indent=1))
    return summary


def _totals(drones_doc: list) -> dict:
    lat, rx, requests, timeouts = [], 0, 0, 0
    for d in drones_doc:
        if not d["log"]:
            continue
        for s in d["log"]["steps"]:
            lat += list(s["feature_latency_ms"].values())
            rx += s["bytes_received"]
            requests += len(s["asked"])
            timeouts += len(s["timed_out"])
    return {"feature_requests": requests, "timeouts": timeouts, "bytes_received": rx,
            "feature_latency_ms_median": float(np.median(lat)) if lat else None,
            "feature_latency_ms_p90": float(np.percentile(lat, 90)) if lat else None}
