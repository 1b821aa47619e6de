"""One drone of a swarm run, in its own process (``run_drone``): a ``DroneNode`` that
holds only its ``Onboard`` (its sensor stream, the configuration, its MAIN and its
policy's view) and its sockets, and each timestep senses, encodes, broadcasts its key,
hears its peers' keys, asks, answers (its server thread, ``deploy/server.py``), aligns
what arrived, fuses and publishes, as ``deploy/swarm.py``'s module docstring lays out.

Alignment and fusion are the environment's own code: ``PerceptionService.align_reply``
for a registered whole-map reply, MAIN's learned matching otherwise, and
``perception.fuse``; a ``send="needed"`` reply carries its alignment (``wire``).
"""

from __future__ import annotations

import json
import os
import threading
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch

from main_env.data.schema import SensorRecord
from main_env.data.sensors import dirty_cells, vouched
from main_env.deploy.links import SwarmKeys, secure_client, secure_server, start_authenticator
from main_env.deploy.onboard import SensorStream
from main_env.deploy.server import REPLY, Inbox, Outbox, serve, serve_stats
from main_env.deploy.wire import decode_message, decode_needed, encode_features, needed_reply
from main_env.env.comm import (
    Codec,
    Header,
    WireError,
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
from main_env.models.registration import DEPTH_FACTOR, cell_stride, received_geometry
from main_env.models.segnet import class_ids
from policies.base import reset_policy, to_env_action
from policies.registry import make_policy


class DroneNode:
    """One drone: its ``Onboard`` (``board``), its MAIN and policy, its server and one
    client socket per peer (``ports``: every drone's server port); ``run`` flies the
    stream's steps and ``finish`` writes what it published and logged into ``out``."""

    def __init__(self, cfg, board, server, ports: dict, ctx, keys: SwarmKeys | None) -> None:
        import zmq

        self.cfg, self.index, self.view, self.ecfg = cfg, board.index, board.view, board.config
        ecfg = self.ecfg
        self.stream = SensorStream(board.sensors)
        self.model = open_model(ecfg.model)
        key_net = (open_key_model(ecfg.key_model, self.model)[0]
                   if ecfg.key_source == "learned" else None)
        self.perception = perception_for(ecfg, self.model, key_net)
        self.agent = self.view.possible_agents[self.index]
        self.policy = make_policy(cfg.policy)  # no environment: a privileged one is refused
        reset_policy(self.policy, self.view, seed=cfg.seed)
        self.peers = self.view.peer_order(self.agent)
        self.clients = {}
        for b in self.peers:
            s = ctx.socket(zmq.DEALER)
            s.setsockopt(zmq.LINGER, 0)
            if keys is not None:
                secure_client(s, keys, self.index, b)
            s.connect(f"tcp://{cfg.host}:{ports[b]}")
            self.clients[b] = s
        self.server = server
        self.outbox, self.inbox, self.stop = Outbox(), Inbox(), threading.Event()
        self.stats = serve_stats()
        self.thread = threading.Thread(target=serve, args=(
            server, self.index, self.view.n, self.outbox, self.inbox, self.stop, self.stats),
            daemon=True)
        self.thread.start()
        self.rid = 0
        self.sent: dict[int, int] = {}  # per timestep: its keys' and requests' bytes
        self.log: list[dict] = []
        self.preds: list[np.ndarray] = []
        h, w = self.stream.shape
        self.shape = (h, w)
        self.stride = cell_stride(h, self.model.grid)
        self.depth_shape = (h // DEPTH_FACTOR, w // DEPTH_FACTOR)
        self.key_codec = Codec(ecfg.key_codec)
        self.peer_codes = self.model.cfg.switches == "peer"

    # ------------------------------------------------------------------ the wire
    def send(self, b: int, message: list[bytes], t: int) -> None:
        self.clients[b].send_multipart(message)
        self.sent[t] = self.sent.get(t, 0) + sum(len(f) for f in message)

    def ask(self, targets: list[int], kind: str, t: int, payload: list[bytes]) -> tuple:
        """Send one request to each target; collect replies until the deadline. Returns
        ({peer: (payload frames, latency s)}, {peer: bytes received}, malformed peers);
        a late or missing peer is absent, a late reply to an earlier request dropped."""
        import zmq

        self.rid += 1
        rid, started = self.rid, {}
        for b in targets:
            self.send(b, Header(kind, self.ecfg.codec, self.index, b, t, rid).encode(payload),
                      t)
            started[b] = time.perf_counter()
        got, size, bad = {}, {}, []
        deadline = time.perf_counter() + self.cfg.timeout_s
        poller = zmq.Poller()
        for b in targets:
            poller.register(self.clients[b], zmq.POLLIN)
        while len(got) + len(bad) < len(targets):
            left = deadline - time.perf_counter()
            if left <= 0:
                break
            for sock, _ in poller.poll(int(left * 1000) + 1):
                b = next(p for p, s in self.clients.items() if s is sock)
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
                        and head.receiver == self.index and head.kind == REPLY[kind]):
                    got[b] = (body, time.perf_counter() - started[b])
                    size[b] = sum(len(f) for f in frames)
        return got, size, bad

    # ------------------------------------------------------------------ one step
    def sense(self, step: int) -> tuple:
        """(t, camera image, own SensorRecord or None) of the stream's ``step``."""
        stream = self.stream
        return (int(stream.t[step]), stream.image(step),
                stream.record(step) if stream.geometry else None)

    def encode(self, image: np.ndarray) -> tuple:
        """MAIN's encoder on the drone's image: (features (1, K, Hs, Ws), skips, key,
        query, packed switch codes per stage)."""
        img = torch.from_numpy(image[None]).permute(0, 3, 1, 2).contiguous()
        f, skips = self.model.infer_encode(img)
        keys, queries = self.perception.describe([f[0]], self.ecfg.key_grid)
        return f, skips, keys[0], queries[0], [switches.pack(i[0]) for i, _ in skips]

    def publish_features(self, t: int, f, codes: list, mine: SensorRecord | None) -> None:
        """What the server answers peers' requests for ``t`` with: the features, switch
        codes and, registered, the geometry this drone vouches for (its own dirt
        estimate's cells left out); with ``send="needed"``, a reply made per request."""
        ecfg = self.ecfg
        features = encode_features(f[0], ecfg.codec)
        if self.peer_codes:
            features += [switches.to_wire(c) for c in codes]
        item = {"codec": ecfg.codec, "shape": tuple(f.shape[1:])}
        told = vouched(mine, self.stride) if mine is not None else None
        if ecfg.registered:  # its pose estimate, intrinsics and sub-sampled depth too
            geo = received_geometry(told)
            features += encode_geometry(geo.pose, geo.K, geo.depth)
        if ecfg.send == "needed":  # a cell request is answered from its own data for t
            item["cells"] = partial(needed_reply, sensor=told, f=f[0],
                                    codes=codes if self.peer_codes else [],
                                    stride=self.stride, shape=self.shape, codec=ecfg.codec)
        self.outbox.put(t, {"features": features, **item})

    def broadcast_key(self, t: int, key: np.ndarray, own_pose: np.ndarray | None) -> None:
        """The key (and with ``observe_poses`` the pose estimate) to every peer, unasked,
        as the environment broadcasts keys."""
        frames = self.key_codec.encode(torch.from_numpy(key).view(1, 1, key.size))
        if own_pose is not None:
            frames = frames + [own_pose.astype("<f4").tobytes()]
        for b in self.peers:
            self.send(b, Header("key", self.ecfg.key_codec, self.index, b, t).encode(frames),
                      t)

    def hear(self, t: int, key_dim: int) -> tuple:
        """The peers' keys for ``t`` (waiting at most ``timeout_s``): (keys heard
        (N-1, D), their poses (N-1, 12), {peer: (frames, bytes)} of the readable ones,
        malformed peers, seconds waited)."""
        waited = time.perf_counter()
        got = self.inbox.take(t, self.peers, self.cfg.timeout_s)
        waited = time.perf_counter() - waited
        heard = np.zeros((len(self.peers), key_dim), np.float32)
        poses = np.zeros((len(self.peers), 12), np.float32)
        malformed = []
        for k, b in enumerate(self.peers):
            if b not in got:
                continue
            try:
                frames = got[b][0]
                if self.ecfg.observe_poses:
                    if not frames:
                        raise WireError("key message has no frames")
                    poses[k] = decode_pose(frames[-1])
                    frames = frames[:-1]
                heard[k] = self.key_codec.decode(frames, (1, 1, key_dim)).view(-1).numpy()
            except WireError:
                malformed.append(b)
                del got[b]
        return heard, poses, got, malformed, waited

    def decode_replies(self, replies: dict, f, codes: list) -> tuple[list, list]:
        """(what arrived as (peer, features (1, K, Hs, Ws), peer codes, geometry or
        needed alignment), malformed peers), in the environment's message order; a
        malformed reply is dropped and counted, never fused."""
        ecfg, shape = self.ecfg, tuple(f.shape[1:])
        code_shapes = [c.shape for c in codes] if self.peer_codes else []
        received, malformed = [], []
        for b in sorted(replies):
            frames, _ = replies[b]
            try:
                if ecfg.send == "needed":
                    got = decode_needed(frames, ecfg.codec, shape, code_shapes,
                                        self.stride * self.stride)
                    received.append((b, got.features, got.codes if self.peer_codes
                                     else None, (got.index, got.score, got.nomatch)))
                    continue
                geometry = None
                if ecfg.registered:
                    pose, K, depth = decode_geometry(frames[-3:], self.depth_shape)
                    geometry = SensorRecord(np.zeros((0, 0, 3), np.uint8), depth, pose, K,
                                            0.0)
                    frames = frames[:-3]
                fb, blobs = decode_message(frames, ecfg.codec, shape, code_shapes)
            except WireError:
                malformed.append(b)
                continue
            peer_codes = ([torch.from_numpy(c).long()[None] for c in blobs]
                          if self.peer_codes else None)
            received.append((b, fb[None], peer_codes, geometry))
        return received, malformed

    def align(self, received: list, f, mine: SensorRecord | None) -> list[Received]:
        """Each arrived message aligned into this drone's grid, as ``fuse`` takes it."""
        if not received:
            return []
        if self.ecfg.send == "needed":  # the alignment arrived with the cells
            return [Received(fb, *al, codes) for _, fb, codes, al in received]
        if self.ecfg.registered:
            out = []
            for _, fb, codes, geometry in received:
                m = self.perception.align_reply(mine, geometry, f[0].numpy(), fb[0].numpy())
                out.append(Received(fb, m.index[None].long(), m.score[None],
                                    m.nomatch[None], codes))
            return out
        got = self.model.infer_match(f.expand(len(received), -1, -1, -1),
                                     torch.cat([r[1] for r in received]))
        return [Received(fb, got.index[j:j + 1], got.score[j:j + 1], got.nomatch[j:j + 1],
                         codes) for j, (_, fb, codes, _) in enumerate(received)]

    def step(self, step: int) -> None:
        """One timestep: sense, encode, publish, broadcast the key, hear, choose, ask,
        align, fuse, decode, publish the segmentation and log the step."""
        ecfg = self.ecfg
        t, image, mine = self.sense(step)
        f, skips, key, query, codes = self.encode(image)
        self.publish_features(t, f, codes, mine)
        own_pose = pose_vector(mine.pose) if ecfg.observe_poses else None
        self.broadcast_key(t, key, own_pose)
        heard, poses, heard_keys, malformed, waited = self.hear(t, key.size)
        # The runtime runs no budget (Scorer refuses a budgeted config): the entry is
        # what the environment's observation holds without one.
        obs = build_observation(image, heard, query, budget_level(None, 1), own_pose,
                                poses if ecfg.observe_poses else None)
        bits = np.asarray(self.policy.act_all({self.agent: obs})[self.agent], np.int64)
        want = [b for k, b in enumerate(self.peers) if bits[k]]
        if ecfg.send == "needed":  # the request: its pose, intrinsics and dirt estimate
            replies, sizes, bad = self.ask(want, "cell_request", t, [encode_request(
                mine.pose, mine.K, dirty_cells(mine, self.stride))])
        else:
            replies, sizes, bad = self.ask(want, "feature_request", t, [])
        received, unreadable = self.decode_replies(replies, f, codes)
        fused, dec_skips, _ = fuse(self.model, f, skips, self.align(received, f, mine))
        self.preds.append(class_ids(self.model.infer_decode(fused, dec_skips))[0].numpy())
        self.log.append({
            "t": t, "action": np.asarray(to_env_action(self.view, bits)).tolist(),
            "asked": want, "received": sorted(replies),
            "timed_out": sorted(set(want) - set(sizes)),
            "keys_missing": sorted(set(self.peers) - set(heard_keys)),
            "malformed": sorted(malformed + bad + unreadable),
            "key_bytes_received": 0,  # filled from the server's count in finish()
            "feature_bytes_received": int(sum(sizes.values())),
            "feature_latency_ms": {str(b): 1000 * lat for b, (_, lat) in replies.items()},
            "key_wait_ms": 1000 * waited,
            **({"peer_poses": poses.tolist()} if ecfg.observe_poses else {}),
        })

    def run(self) -> None:
        with torch.no_grad():
            for step in range(len(self.stream)):  # or fewer, where the episode is shorter
                if self.cfg.kill.get(self.index) == step:
                    os._exit(17)  # a crash: no goodbye, sockets vanish
                self.step(step)

    def finish(self, out_dir: str) -> None:
        """Keep answering late peers for a moment, then write the segmentations and the
        log (every byte put on and taken off the wire per step) and close the sockets."""
        time.sleep(min(self.cfg.timeout_s, 1.0))
        self.stop.set()
        self.thread.join()
        stats = self.stats
        with stats["lock"]:
            counts = {k: v for k, v in stats.items()
                      if k not in ("lock", "replies_sent", "key_bytes")}
            counts["asked_by"] = dict(stats["asked_by"])
            for s in self.log:
                replied = stats["replies_sent"].get(s["t"], {})
                s["replies_sent"] = {str(a): v for a, v in sorted(replied.items())}
                s["key_bytes_received"] = stats["key_bytes"].get(s["t"], 0)
                s["bytes_received"] = s["key_bytes_received"] + s["feature_bytes_received"]
                s["bytes_sent"] = self.sent.get(s["t"], 0) + sum(replied.values())
        out = Path(out_dir)
        np.save(out / f"drone{self.index}.npy", np.stack(self.preds))
        (out / f"drone{self.index}.json").write_text(json.dumps(
            {"drone": self.index, "steps": self.log, **counts,
             "bytes_sent": int(sum(s["bytes_sent"] for s in self.log))}))
        for s in self.clients.values():
            s.close()
        self.server.close()


def run_drone(cfg, ports_in, port_out, out_dir: str, keys: SwarmKeys | None = None) -> None:
    """One drone's process (``fly_swarm``'s target): the ``Onboard`` it reads first from
    ``ports_in`` is all it holds of the swarm; peers' data reaches it only as messages."""
    import zmq

    torch.set_num_threads(1)
    # (through the queue, not the process's arguments: the parent's write of those
    # blocks while the child imports, and the drones would start one after another)
    board = ports_in.get()
    ctx = zmq.Context()
    auth = start_authenticator(ctx, keys) if keys is not None else None
    server = ctx.socket(zmq.ROUTER)
    server.setsockopt(zmq.LINGER, 0)
    if keys is not None:
        secure_server(server, keys, board.index)
    port = server.bind_to_random_port(f"tcp://{cfg.host}")
    port_out.put((board.index, port))
    ports = ports_in.get()  # every drone's port, once all have bound
    node = DroneNode(cfg, board, server, ports, ctx, keys)
    node.run()
    node.finish(out_dir)
    if auth is not None:
        auth.stop()
    ctx.term()
