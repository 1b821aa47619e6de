"""The distributed swarm runtime: one process per drone, real messages between them.

Three roles (``run_swarm`` = ``prepare_swarm``, ``fly_swarm``, ``score_swarm``):

- The world (``deploy/scorer.py``) alone holds the recording and its ground truth. It
  writes each drone's own sensor stream (``deploy/onboard.py``: its camera as the lens
  shows it, and in a registered swarm its depth, pose estimate and intrinsics) and, after
  the flight, scores what the drones published.
- Each drone process holds its ``Onboard`` only: that stream, the configuration, its MAIN
  and its policy's ``AgentView``. It never opens the dataset; peers' data reaches it as
  messages. It has two ZeroMQ sockets on TCP (loopback by default): a ROUTER that takes
  peers' keys and answers their requests, and a DEALER per peer.

Per timestep a drone

1. encodes its image, publishes its features and pooling-switch codes for its server,
   and pushes its key (with ``observe_poses``, its pose estimate too) to every peer,
   unasked, as the environment broadcasts keys;
2. waits for the peers' keys (at most ``timeout_s``), builds the observation the
   environment would give it, and lets its policy choose whom to ask;
3. requests those peers' features, serialized with the environment's codec (fp32, fp16
   or int8; switch codes packed 2 bits each), waiting at most ``timeout_s``;
4. aligns what arrived with MAIN (in a registered swarm, ``alignment="pose"`` or
   ``"pose+learned"``: each reply also carries the sender's pose estimate, intrinsics and
   sub-sampled depth, and the drone warps it with its own pose estimate, the
   environment's ``registration.register``; with ``send="needed"`` the request carries
   the drone's pose, intrinsics and dirt-estimate mask, and the peer answers with only
   the cells its warp fills there, ``wire.needed_reply``), fuses (``perception.fuse``,
   the environment's own code), decodes locally and publishes its segmentation.

Every message is a 32-byte ``comm.Header`` (kind, codec, sender, receiver, timestep,
request id, shape, payload size) and its payload, the header the environment charges: the
bytes each drone logs as sent and received are the environment's counts for the same
step, exactly (tests/test_swarm.py). A server refuses and counts a message whose header
is malformed, not addressed to it, or (CURVE) names another sender than the drone whose
key signed it. A peer that does not answer in time (killed, hung) is skipped: the drone
fuses what did arrive, or keeps its local output.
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

from main_env.deploy.links import (
    SwarmKeys,
    peer_of,
    secure_client,
    secure_server,
    start_authenticator,
)
from main_env.deploy.wire import decode_message, decode_needed, encode_features, needed_reply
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


# ---------------------------------------------------------------------- one drone
#: Timesteps a drone keeps published for late askers, and the most requests (or pushed
#: keys) its server holds for timesteps not reached yet (beyond it the oldest are
#: dropped, counted).
KEEP_STEPS = 4
MAX_PENDING = 256
_REPLY = {"feature_request": "feature_reply", "cell_request": "cell_reply"}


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


class _Inbox:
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


def _serve(sock, me: int, n: int, outbox: _Outbox, inbox: _Inbox, stop: threading.Event,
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
                elif head.kind in _REPLY:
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
            reply = Header(_REPLY[head.kind], item["codec"], me, head.sender, head.t,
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


def _drone(cfg: SwarmConfig, ports_in, port_out, out_dir: str,
           keys: SwarmKeys | None = None) -> None:
    """One drone's process (see the module docstring): the ``Onboard`` it reads first
    from ``ports_in`` is all it holds of the swarm; peers' data reaches it only as
    messages."""
    import zmq

    from main_env.data.schema import SensorRecord
    from main_env.data.sensors import dirt_estimate, vouched
    from main_env.deploy.onboard import SensorStream
    from main_env.env.comm import (
        Header,
        decode_geometry,
        decode_pose,
        encode_geometry,
        encode_request,
        pose_vector,
    )
    from main_env.env.config import open_model
    from main_env.env.observation import budget_level, build_observation
    from main_env.env.onboard import open_key_model, perception_for
    from main_env.env.perception import Received, fuse
    from main_env.models import switches
    from main_env.models.registration import (
        DEPTH_FACTOR,
        cell_stride,
        received_geometry,
        register,
    )
    from main_env.models.segnet import class_ids
    from main_env.policies.base import reset_policy, to_env_action
    from main_env.policies.registry import make_policy

    torch.set_num_threads(1)
    # (through the queue, not the process's arguments: the parent's write of those
    # blocks while the child imports, and the drones would start one after another)
    board = ports_in.get()
    index, view, ecfg = board.index, board.view, board.config
    n = view.n
    ctx = zmq.Context()
    auth = start_authenticator(ctx, keys) if keys is not None else None
    server = ctx.socket(zmq.ROUTER)
    server.setsockopt(zmq.LINGER, 0)
    if keys is not None:
        secure_server(server, keys, index)
    port = server.bind_to_random_port(f"tcp://{cfg.host}")
    port_out.put((index, port))
    ports = ports_in.get()  # every drone's port, once all have bound

    # What the drone has: its own sensors, its MAIN, its policy (``board``).
    stream = SensorStream(board.sensors)
    model = open_model(ecfg.model)
    perception = perception_for(ecfg, model, open_key_model(ecfg.key_model, model)[0]
                                if ecfg.key_source == "learned" else None)
    agent = view.possible_agents[index]
    grid = ecfg.key_grid
    policy = make_policy(cfg.policy)  # no environment: a privileged policy is refused
    reset_policy(policy, view, seed=cfg.seed)
    peers = view.peer_order(agent)
    clients = {}
    for b in peers:
        s = ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        if keys is not None:
            secure_client(s, keys, index, b)
        s.connect(f"tcp://{cfg.host}:{ports[b]}")
        clients[b] = s
    outbox, inbox, stop = _Outbox(), _Inbox(), threading.Event()
    stats = serve_stats()
    thread = threading.Thread(target=_serve, args=(server, index, n, outbox, inbox, stop,
                                                   stats), daemon=True)
    thread.start()
    rid = 0
    sent: dict[int, int] = {}  # per timestep: the bytes of this drone's keys and requests

    def send(b: int, message: list[bytes], t: int) -> None:
        clients[b].send_multipart(message)
        sent[t] = sent.get(t, 0) + sum(len(f) for f in message)

    def ask(targets: list[int], kind: str, t: int, payload: list[bytes]) -> tuple:
        """Send one request to each target; collect replies until the deadline. Returns
        ({peer: (payload frames, latency s)}, {peer: bytes received}, malformed peers);
        a late or missing peer is absent, a late reply to an earlier request dropped."""
        nonlocal rid
        rid += 1
        started = {}
        for b in targets:
            send(b, Header(kind, ecfg.codec, index, b, t, rid).encode(payload), t)
            started[b] = time.perf_counter()
        got, size, bad = {}, {}, []
        deadline = time.perf_counter() + cfg.timeout_s
        poller = zmq.Poller()
        for b in targets:
            poller.register(clients[b], zmq.POLLIN)
        while len(got) + len(bad) < len(targets):
            left = deadline - time.perf_counter()
            if left <= 0:
                break
            for sock, _ in poller.poll(int(left * 1000) + 1):
                b = next(p for p, s in clients.items() if s is sock)
                frames = sock.recv_multipart()
                try:
                    head, body = Header.decode(frames)
                except WireError:
                    head = None
                if head is None or head.request != rid or head.t != t:
                    if head is None and b in started and b not in got:
                        bad.append(b)  # unreadable: it crossed the wire, never fused
                        size[b] = sum(len(f) for f in frames)
                    continue  # else a late reply to an earlier request
                if (b in started and b not in got and head.sender == b
                        and head.receiver == index and head.kind == _REPLY[kind]):
                    got[b] = (body, time.perf_counter() - started[b])
                    size[b] = sum(len(f) for f in frames)
        return got, size, bad

    log, preds = [], []
    registered, observe_poses = ecfg.registered, ecfg.observe_poses
    needed = ecfg.send == "needed"
    h, w = stream.shape
    stride = cell_stride(h, model.grid)
    depth_shape = (h // DEPTH_FACTOR, w // DEPTH_FACTOR)
    key_codec = Codec(ecfg.key_codec)
    peer = model.cfg.switches == "peer"
    with torch.no_grad():
        for step in range(len(stream)):  # steps, or fewer where the episode is shorter
            t = int(stream.t[step])
            if cfg.kill.get(index) == step:
                os._exit(17)  # a crash: no goodbye, sockets vanish
            image = stream.image(step)
            mine = stream.record(step) if stream.geometry else None
            # what it sends of its geometry: what its own dirt estimate vouches for
            told = vouched(mine, stride) if stream.geometry else None
            img = torch.from_numpy(image[None]).permute(0, 3, 1, 2).contiguous()
            f, skips = model.infer_encode(img)
            keys_, queries = perception.describe([f[0]], grid)
            key, query = keys_[0], queries[0]  # what it broadcasts; what it compares with
            codes = [switches.pack(idx[0]) for idx, _ in skips]
            k_ch, hs, ws = f.shape[1:]
            features = encode_features(f[0], ecfg.codec)
            if peer:
                features += [switches.to_wire(c) for c in codes]
            item = {"codec": ecfg.codec, "shape": (k_ch, hs, ws)}
            if registered:  # its pose estimate, intrinsics and sub-sampled depth too
                geo = received_geometry(told)
                features += encode_geometry(geo.pose, geo.K, geo.depth)
            if needed:  # a cell request is answered from this drone's own data for t
                item["cells"] = partial(needed_reply, sensor=told, f=f[0],
                                        codes=codes if peer else [], stride=stride,
                                        shape=(h, w), codec=ecfg.codec)
            key_shape = (1, 1, key.size)  # a key is one channel of D numbers
            key_frames = key_codec.encode(torch.from_numpy(key).view(key_shape))
            own_pose = pose_vector(mine.pose) if observe_poses else None
            if observe_poses:  # the broadcast key carries this drone's pose estimate
                key_frames = key_frames + [own_pose.astype("<f4").tobytes()]
            outbox.put(t, {"features": features, **item})
            # Handshake: the key goes to every peer unasked, as the environment
            # broadcasts it; the peers' keys are what the observation holds.
            waited = time.perf_counter()
            for b in peers:
                send(b, Header("key", ecfg.key_codec, index, b, t).encode(key_frames), t)
            heard_keys = inbox.take(t, peers, cfg.timeout_s)
            waited = time.perf_counter() - waited
            heard = np.zeros((len(peers), key.size), np.float32)
            poses = np.zeros((len(peers), 12), np.float32)
            malformed = []
            for k, b in enumerate(peers):
                if b in heard_keys:
                    try:
                        frames = heard_keys[b][0]
                        if observe_poses:
                            if not frames:
                                raise WireError("key message has no frames")
                            poses[k] = decode_pose(frames[-1])
                            frames = frames[:-1]
                        heard[k] = key_codec.decode(frames, key_shape).view(-1).numpy()
                    except WireError:
                        malformed.append(b)
                        del heard_keys[b]
            # The runtime runs no budget (Scorer refuses a budgeted config): the entry is
            # what the environment's observation holds without one.
            obs = build_observation(image, heard, query, budget_level(None, 1),
                                    own_pose, poses if observe_poses else None)
            bits = np.asarray(policy.act_all({agent: obs})[agent], np.int64)
            action = to_env_action(view, bits)
            want = [b for k, b in enumerate(peers) if bits[k]]
            if needed:  # the request: this drone's pose, intrinsics and its dirt estimate
                replies, sizes, bad = ask(want, "cell_request", t, [encode_request(
                    mine.pose, mine.K, dirt_estimate(mine.rgb, stride))])
            else:
                replies, sizes, bad = ask(want, "feature_request", t, [])
            malformed += bad
            received = []
            for b in sorted(replies):  # the environment's message order
                frames, _ = replies[b]
                try:  # a malformed reply is dropped and counted, never fused
                    geometry = None
                    if needed:
                        got = decode_needed(frames, ecfg.codec, (k_ch, hs, ws),
                                            [c.shape for c in codes] if peer else [],
                                            stride * stride)
                        received.append((b, got[0], got[4] if peer else None, got[1:4]))
                        continue
                    if registered:
                        pose, K, depth = decode_geometry(frames[-3:], depth_shape)
                        geometry = SensorRecord(np.zeros((0, 0, 3), np.uint8), depth, pose,
                                                K, 0.0)
                        frames = frames[:-3]
                    fb, blobs = decode_message(frames, ecfg.codec, (k_ch, hs, ws),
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
                msgs = []
                for _, fb, peer_codes, geometry in received:
                    got = register(mine, geometry, ecfg.alignment, stride, f[0].numpy(),
                                   fb[0].numpy(), ecfg.window_radius, ecfg.refine,
                                   perception.window())
                    al = got.alignment
                    idx = np.where(al.index < model.no_match, al.index, 0)
                    msgs.append(Received(fb, torch.from_numpy(idx)[None].long(),
                                         torch.from_numpy(al.score)[None],
                                         torch.from_numpy(al.nomatch)[None], peer_codes))
            elif received:
                got = model.infer_match(
                    f.expand(len(received), -1, -1, -1), torch.cat([r[1] for r in received]))
                msgs = [Received(fb, got.index[j:j + 1], got.score[j:j + 1],
                                 got.nomatch[j:j + 1], peer_codes)
                        for j, (_, fb, peer_codes, _) in enumerate(received)]
            else:
                msgs = []
            fused, dec_skips = fuse(model, f, skips, msgs)
            preds.append(class_ids(model.infer_decode(fused, dec_skips))[0].numpy())
            replies_rx = int(sum(sizes.values()))
            log.append({
                "t": t, "action": np.asarray(action).tolist(), "asked": want,
                "received": sorted(replies), "timed_out": sorted(set(want) - set(sizes)),
                "keys_missing": sorted(set(peers) - set(heard_keys)),
                "malformed": sorted(malformed),
                "key_bytes_received": 0,  # filled from the server's count below
                "feature_bytes_received": replies_rx,
                "feature_latency_ms": {str(b): 1000 * lat for b, (_, lat) in replies.items()},
                "key_wait_ms": 1000 * waited,
                **({"peer_poses": poses.tolist()} if observe_poses else {}),
            })
    # Keep answering late peers for a moment, then leave.
    time.sleep(min(cfg.timeout_s, 1.0))
    stop.set()
    thread.join()
    with stats["lock"]:
        counts = {k: v for k, v in stats.items()
                  if k not in ("lock", "replies_sent", "key_bytes")}
        counts["asked_by"] = dict(stats["asked_by"])
        for s in log:  # every byte it put on and took off the wire for the step
            replied = stats["replies_sent"].get(s["t"], {})
            s["replies_sent"] = {str(a): v for a, v in sorted(replied.items())}
            s["key_bytes_received"] = stats["key_bytes"].get(s["t"], 0)
            s["bytes_received"] = s["key_bytes_received"] + s["feature_bytes_received"]
            s["bytes_sent"] = sent.get(s["t"], 0) + sum(replied.values())
    out = Path(out_dir)
    np.save(out / f"drone{index}.npy", np.stack(preds))
    (out / f"drone{index}.json").write_text(json.dumps(
        {"drone": index, "steps": log, **counts,
         "bytes_sent": int(sum(s["bytes_sent"] for s in log))}))
    for s in clients.values():
        s.close()
    server.close()
    if auth is not None:
        auth.stop()
    ctx.term()


# ---------------------------------------------------------------------- the swarm
def prepare_swarm(cfg: SwarmConfig, out: str | os.PathLike, drones: int | None = None):
    """The world's part before a flight: checks the config, writes each drone's sensor
    stream into ``out``/sensors and returns (the ``Scorer``, each drone's ``Onboard``)."""
    from main_env.deploy.scorer import Scorer
    from main_env.policies.registry import make_policy

    make_policy(cfg.policy)  # unknown names and privileged ones (no env): ConfigError
    scorer = Scorer(cfg.env_config(), cfg.seed)
    n = scorer.env.n
    if drones is not None and drones != n:
        raise ConfigError(f"--drones {drones}: the dataset records {n} drones; expected "
                          f"{n} (one process per recorded drone)")
    bad = [d for d in cfg.kill if not 0 <= int(d) < n]
    if bad:
        raise ConfigError(f"kill names drones {bad}; expected indices in 0..{n - 1}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return scorer, scorer.write_streams(out / "sensors")


def fly_swarm(cfg: SwarmConfig, boards: list, out: str | os.PathLike) -> dict:
    """Start one process per drone, each given only its ``Onboard``; wait for them.
    Returns {"curve", "wall_seconds", "per_drone": [{drone, exitcode, killed_at, log}]}
    (the segmentations each published: ``out``/droneI.npy)."""
    n = len(boards)
    out = Path(out)
    keys = None
    if cfg.uses_curve():
        keys = SwarmKeys.in_folder(cfg.keys, n) if cfg.keys else SwarmKeys.generate(n)
    ctx = mp.get_context("spawn")
    port_q, ports_qs = ctx.Queue(), [ctx.Queue() for _ in range(n)]
    procs = [ctx.Process(target=_drone, args=(cfg, ports_qs[i], port_q, str(out), keys),
                         name=f"drone{i}") for i in range(n)]
    t_start = time.perf_counter()
    for q, board in zip(ports_qs, boards, strict=True):
        q.put(board)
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
    per_drone = []
    for i, p in enumerate(procs):
        path = out / f"drone{i}.json"
        per_drone.append({"drone": i, "exitcode": p.exitcode, "killed_at": cfg.kill.get(i),
                          "log": json.loads(path.read_text()) if path.exists() else None})
    return {"curve": keys is not None, "wall_seconds": wall, "per_drone": per_drone}


def score_swarm(cfg: SwarmConfig, scorer, flight: dict, out: str | os.PathLike) -> dict:
    """The world's part after a flight: each step scored from what the drones published
    (``Scorer.score``), the summary written to ``out``/swarm.json and returned."""
    out = Path(out)
    logs = [d["log"] for d in flight["per_drone"]]
    preds = [np.load(out / f"drone{d['drone']}.npy") if d["log"] is not None else None
             for d in flight["per_drone"]]
    env, world = scorer.env, scorer.world
    for d in flight["per_drone"]:  # what only the world knows, beside each drone's log
        d["degraded"] = d["drone"] in world.degraded
    summary = {"config": {**asdict(cfg), "kill": {str(k): v for k, v in cfg.kill.items()}},
               "drones": env.n, "episode": world.episode.name, "t0": int(world.t0),
               **flight, "steps": scorer.score(logs, preds)}
    summary["totals"] = _totals(summary)
    (out / "swarm.json").write_text(json.dumps(summary, indent=1))
    return summary


def run_swarm(cfg: SwarmConfig, out: str | os.PathLike, drones: int | None = None) -> dict:
    """One recorded episode flown by one process per drone (``prepare_swarm``,
    ``fly_swarm``, ``score_swarm``): the summary, also in ``out``/swarm.json."""
    scorer, boards = prepare_swarm(cfg, out, drones)
    return score_swarm(cfg, scorer, fly_swarm(cfg, boards, out), out)


def _totals(summary: dict) -> dict:
    lat, rx, requests, timeouts = [], 0, 0, 0
    for d in summary["per_drone"]:
        if not d["log"]:
            continue
        for s in d["log"]["steps"]:
            lat += list(s["feature_latency_ms"].values())
            rx += s["bytes_received"]
            requests += len(s["asked"])
            timeouts += len(s["timed_out"])
    rewards = [r for s in summary["steps"] for r in s["rewards"].values()]
    return {"feature_requests": requests, "timeouts": timeouts, "bytes_received": rx,
            "mean_reward": float(np.nanmean(rewards)) if rewards else None,
            "feature_latency_ms_median": float(np.median(lat)) if lat else None,
            "feature_latency_ms_p90": float(np.percentile(lat, 90)) if lat else None}
