"""The distributed swarm runtime: one process per drone over ZeroMQ/TCP computes what the
environment computes, and survives a drone that dies mid-episode."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from main_env import swarm_perception_v0
from main_env.deploy.swarm import (
    SwarmConfig,
    fly_swarm,
    prepare_swarm,
    read_message,
    run_swarm,
    score_swarm,
)
from main_env.deploy.wire import decode_features, encode_features
from main_env.env.comm import Header, WireError, apply_codec
from main_env.errors import ConfigError
from main_env.models import switches
from policies.base import policy_actions, reset_policy, to_env_action
from policies.registry import make_policy


def _env_run(cfg: SwarmConfig, drop: set[int] = frozenset(), after: int = 0):
    """The environment's per-drone segmentations (N, T, H, W) for the same episode and
    policy; messages from ``drop`` are removed from step ``after`` on. ``env.steps``: each
    step's (rewards, infos), what the environment counted and scored."""
    env = swarm_perception_v0.parallel_env(**cfg.env_config())
    obs, infos = env.reset(seed=cfg.seed)
    policy = make_policy(cfg.policy, env)
    reset_policy(policy, env, seed=cfg.seed)
    preds, step = [], 0
    env.steps = []
    while env.agents:
        acts = policy_actions(policy, obs, infos)
        obs, rewards, _, _, infos = env.step({a: to_env_action(env, b)
                                              for a, b in acts.items()})
        env.steps.append((rewards, infos))
        jobs = env.last_jobs()
        if step >= after:
            jobs = [(a, tuple(m for m in msgs if m.sender.drone not in drop))
                    for a, msgs in jobs]
        preds.append(np.stack(env.perception.segment(jobs, env.world.image, env.sensor_of)))
        step += 1
    return np.stack(preds, 1), env


def _same_infos(got: dict, want: dict) -> None:
    """A scored swarm step's infos (JSON) equal the environment's, field by field."""
    assert set(got) == set(want)
    for k, v in want.items():
        g = got[k]
        if isinstance(v, np.ndarray):
            assert np.array_equal(np.asarray(g, v.dtype), v), k
        else:
            assert g == v or (v != v and g != g), (k, g, v)  # NaN equals NaN here


SLOW = pytest.mark.slow  # (kept out of the quick suite; CI runs both)


@pytest.mark.parametrize(("codec", "curve", "extra"), [
    ("fp16", "off", {}), pytest.param("int8", "on", {}, marks=SLOW),
    # a registered swarm: replies carry the sender's geometry, drones warp and refine
    pytest.param("fp16", "off", {"alignment": "pose+learned", "pose_noise": (1.0, 1.0)},
                 marks=SLOW),
    # the broadcast keys carry the drones' pose estimates, as the observation holds them,
    # and the geometric rule chooses from them on board
    pytest.param("fp16", "off", {"alignment": "pose", "observe_poses": True,
                                 "policy": "poseoverlap"}, marks=SLOW),
    # only the needed cells: requests carry pose, intrinsics and the dirt estimate's
    # mask, replies the cells (int8: its ranges over the cells sent, as the env's)
    ("int8", "off", {"alignment": "pose", "pose_noise": (0.5, 0.5), "send": "needed"})])
def test_drone_processes_segment_exactly_as_the_environment(tiny_root, tmp_path, codec,
                                                            curve, extra):
    extra = dict(extra)
    cfg = SwarmConfig(data=str(tiny_root), steps=2, policy=extra.pop("policy", "allcomm"),
                      codec=codec, timeout_s=60, curve=curve, env=extra)
    doc = run_swarm(cfg, tmp_path / "swarm")
    assert doc["curve"] == (curve == "on")  # every link authenticated and encrypted
    assert [d["exitcode"] for d in doc["per_drone"]] == [0] * 6
    want, env = _env_run(cfg)
    for i in range(env.n):
        got = np.load(tmp_path / "swarm" / f"drone{i}.npy")
        assert np.array_equal(got, want[i]), f"drone {i}"
    tot = doc["totals"]
    asked = sum(int(i[a]["requested"].sum()) for _, i in env.steps for a in i)
    assert tot["feature_requests"] == asked and tot["timeouts"] == 0
    assert asked == 6 * 5 * 2 or cfg.policy != "allcomm"
    # The world scored what the drones published and logged: every step's rewards and
    # each drone's infos are the environment's, its bytes included. Every message is a
    # header and its payload, as counted: the bytes sent are the bytes counted.
    assert len(doc["steps"]) == len(env.steps)
    for scored, (rewards, infos) in zip(doc["steps"], env.steps, strict=True):
        assert scored["rewards"] == rewards
        for a in env.possible_agents:
            _same_infos(scored["infos"][a], infos[a])
    step = doc["per_drone"][0]["log"]["steps"][0]
    assert step["key_bytes_received"] == 5 * env.key_message_bytes
    if cfg.policy != "allcomm":
        assert 0 < asked < 6 * 5 * 2  # it chose: the degraded drones asked, not everyone
    elif extra.get("send") == "needed":  # replies of the cells asked for, each its size
        assert step["feature_bytes_received"] < 5 * env.message_bytes / 3
        # a degraded drone was sent cells (the comparison above is not of empty replies)
        assert max(d["log"]["steps"][0]["feature_bytes_received"] for d in doc["per_drone"]
                   if d["degraded"]) > 5_000
    else:
        assert step["feature_bytes_received"] == 5 * env.message_bytes
    if extra.get("observe_poses"):
        obs, _ = env.reset(seed=cfg.seed)
        for i, a in enumerate(env.possible_agents):
            heard = doc["per_drone"][i]["log"]["steps"][0]["peer_poses"]
            assert np.array_equal(np.array(heard, np.float32), obs[a]["peer_poses"]), a


@pytest.mark.parametrize("extra", [{}, pytest.param({"alignment": "pose"}, marks=SLOW)])
def test_a_drone_holds_only_its_own_sensors(tiny_root, tmp_path, extra):
    """Each drone process is given its own sensor stream and nothing of the recording:
    with the dataset moved away while the drones fly, they segment exactly as the
    environment does; the world, given the dataset back, scores them."""
    import shutil

    from main_env.deploy.onboard import GEOMETRY_FIELDS, IMAGE_FIELDS

    data = tmp_path / "data"
    shutil.copytree(tiny_root, data)
    cfg = SwarmConfig(data=str(data), steps=2, policy="allcomm", timeout_s=60, env=extra)
    scorer, boards = prepare_swarm(cfg, tmp_path / "swarm")
    for i, board in enumerate(boards):  # only its own frames, only on-board fields
        assert board.config.data is None and board.index == i
        with np.load(board.sensors) as z:
            assert set(z.files) == set(IMAGE_FIELDS) | (set(GEOMETRY_FIELDS) if extra
                                                         else set())
            t0 = scorer.world.t0
            assert z["rgb"].shape[0] == 2 and list(z["t"]) == [t0, t0 + 1]
            assert np.array_equal(z["rgb"][1],
                                  scorer.world.image(scorer.world.frame_key(i, t0 + 1)))
    data.rename(tmp_path / "away")
    flight = fly_swarm(cfg, boards, tmp_path / "swarm")
    (tmp_path / "away").rename(data)
    assert [d["exitcode"] for d in flight["per_drone"]] == [0] * 6
    doc = score_swarm(cfg, scorer, flight, tmp_path / "swarm")
    want, env = _env_run(cfg)
    for i in range(6):
        assert np.array_equal(np.load(tmp_path / "swarm" / f"drone{i}.npy"), want[i])
    assert [s["rewards"] for s in doc["steps"]] == [r for r, _ in env.steps]


def test_the_runtime_refuses_the_environments_simulated_link(tiny_root, tmp_path):
    for extra in ({"drop_prob": 0.1}, {"bandwidth_budget": 10**6}, {"latency_steps": 1}):
        with pytest.raises(ConfigError, match="link is real"):
            run_swarm(SwarmConfig(data=str(tiny_root), env=extra), tmp_path / "x")
    assert not (tmp_path / "x").exists()


@pytest.mark.slow  # (kept out of the quick suite)
def test_a_killed_drone_makes_peers_time_out_and_fuse_without_it(tiny_root, tmp_path):
    # The timeout leaves live drones room to answer on loaded cores: at 1 s, with the two
    # cores shared by other jobs, a live peer's reply can be late.
    cfg = SwarmConfig(data=str(tiny_root), steps=3, policy="allcomm", timeout_s=4.0,
                      kill={3: 1})
    doc = run_swarm(cfg, tmp_path / "swarm")
    codes = [d["exitcode"] for d in doc["per_drone"]]
    assert codes[3] == 17 and codes[:3] + codes[4:] == [0] * 5
    want, _ = _env_run(cfg, drop={3}, after=1)
    for i in (0, 1, 2, 4, 5):
        log = doc["per_drone"][i]["log"]["steps"]
        assert [s["timed_out"] for s in log] == [[], [3], [3]]
        got = np.load(tmp_path / "swarm" / f"drone{i}.npy")
        assert np.array_equal(got, want[i]), f"drone {i}"
    saved = json.loads((tmp_path / "swarm" / "swarm.json").read_text())
    assert saved["totals"]["timeouts"] == 10


def test_wire_formats_round_trip_as_the_codecs():
    import torch
    torch.manual_seed(0)
    f = torch.randn(8, 4, 4)
    for codec in ("fp32", "fp16", "int8"):
        back = decode_features(encode_features(f, codec), codec, tuple(f.shape))
        assert torch.equal(back, apply_codec(f, codec)), codec
    codes = np.random.default_rng(0).integers(0, 4, (3, 5, 7)).astype(np.uint8)
    blob = switches.to_wire(codes)
    assert len(blob) == -(-codes.size // 4)
    assert np.array_equal(switches.from_wire(blob, codes.shape), codes)
    # the uint8 codes a drone keeps decode back to its exact max-pooling indices
    x = torch.randn(1, 3, 8, 12)
    _, idx = torch.nn.functional.max_pool2d(x, 2, return_indices=True)
    assert torch.equal(switches.unpack(switches.pack(idx[0])), idx[0])


def test_bad_swarm_configs_are_clear_errors(tiny_root, tmp_path):
    with pytest.raises(ConfigError, match="records 6 drones"):
        run_swarm(SwarmConfig(data=str(tiny_root)), tmp_path / "a", drones=4)
    with pytest.raises(ConfigError, match="kill names drones"):
        run_swarm(SwarmConfig(data=str(tiny_root), kill={9: 1}), tmp_path / "b")
    with pytest.raises(ConfigError, match="not a deployable policy"):
        run_swarm(SwarmConfig(data=str(tiny_root), policy="oracle"), tmp_path / "c")
    with pytest.raises(ConfigError, match="nocomm"):
        run_swarm(SwarmConfig(data=str(tiny_root), policy="telepathy"), tmp_path / "d")
    assert not (tmp_path / "c").exists() and not (tmp_path / "d").exists()


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=600), max_size=6), st.sampled_from(["fp32", "fp16", "int8"]),
       st.booleans())
def test_the_receive_path_refuses_malformed_frames_without_crashing(frames, codec, peer):
    # Whatever arrives, a drone either decodes exactly what a codec sends or raises the
    # one error it counts and drops (never another exception, never a hang).
    from main_env.deploy.wire import decode_message, decode_needed

    shape, code_shapes = (4, 3, 5), ([(2, 6, 10), (4, 3, 5)] if peer else [])
    try:
        f, codes = decode_message(frames, codec, shape, code_shapes)
    except WireError:
        pass
    else:
        assert f.shape == shape and f.dtype == torch.float32
        assert [c.shape for c in codes] == code_shapes
    try:  # a message's header: to drone 1 of 6 from a peer, its payload as announced
        head, payload = read_message(frames, 1, 6)
    except WireError:
        pass
    else:
        assert head.receiver == 1 and head.sender in (0, 2, 3, 4, 5)
        assert head.encode(payload) == frames
    # a send="needed" reply: the cell list, votes, features, switches per stage
    try:
        feats, index, score, nomatch, codes = decode_needed(
            frames, codec, (4, 4, 4), [(2, 8, 8)] if peer else [], 16)
    except WireError:
        pass
    else:
        assert feats.shape == (1, 4, 4, 4) and index.shape == score.shape == (1, 4, 4)
        assert ((score >= 0) & (score + nomatch <= 1 + 1e-6)).all()
        assert [c.shape for c in codes] == ([(1, 2, 8, 8)] if peer else [])


def test_a_cell_request_round_trips_and_a_bad_one_is_refused():
    from main_env.env.comm import WireError, as_sent, decode_request, encode_request

    pose = np.eye(4)
    pose[:3, 3] = [3.0, -1.25, 40.1]
    K = np.array([[64.0, 0, 64.3], [0, 64.0, 63.7], [0, 0, 1]])
    wanted = np.random.default_rng(0).random((32, 32)) > 0.7
    blob = encode_request(pose, K, wanted)
    assert len(blob) == 48 + 16 + 128
    p, k, w = decode_request(blob, (32, 32))
    assert np.array_equal(w, wanted)
    assert all(np.array_equal(x, y) for x, y in zip((p, k), as_sent(pose, K), strict=True))
    with pytest.raises(WireError, match="expected 192"):
        decode_request(blob[:-1], (32, 32))
    bad = np.frombuffer(blob, np.uint8).copy()
    bad[:4] = np.frombuffer(np.float32(2.0).tobytes(), np.uint8)  # not a rotation
    with pytest.raises(WireError, match="orthonormal"):
        decode_request(bad.tobytes(), (32, 32))
    message = Header("cell_request", "int8", 2, 0, 3, 7).encode([blob])
    assert len(b"".join(message)) == 32 + len(blob)  # needed_request_bytes, as counted
    head, payload = read_message(message, 0, 6)
    assert payload == [blob] and (head.kind, head.sender, head.t, head.request) == (
        "cell_request", 2, 3, 7)


@settings(max_examples=200, deadline=None)
@given(st.one_of(st.binary(max_size=80), st.binary(min_size=48, max_size=48)))
def test_a_broadcast_pose_frame_is_checked(frame):
    from main_env.env.comm import WireError, decode_pose, pose_vector

    try:
        v = decode_pose(frame)
    except WireError:
        assert len(frame) != 48 or not np.isfinite(np.frombuffer(frame, "<f4")).all()
    else:
        assert v.shape == (12,) and np.isfinite(v).all()
    pose = np.eye(4)
    pose[:3, 3] = [1.5, -2.0, 30.0]
    assert np.array_equal(decode_pose(pose_vector(pose).astype("<f4").tobytes()),
                          pose_vector(pose))


def test_a_codec_message_is_its_frames_and_the_frames_are_checked():
    from main_env.env.comm import Codec, WireError, feature_bytes, key_bytes

    torch.manual_seed(0)
    f = torch.randn(8, 4, 4)
    for name in ("fp32", "fp16", "int8"):
        c = Codec(name)
        frames = c.encode(f)
        assert c.message_bytes(tuple(f.shape)) == feature_bytes(8, 4, 4, name) == (
            32 + sum(len(x) for x in frames))  # the bytes charged are the bytes sent
        assert torch.equal(c.decode(frames, tuple(f.shape)), c.apply(f))
        with pytest.raises(WireError, match="bytes, expected"):
            c.decode([frames[0][:-1], *frames[1:]], tuple(f.shape))  # truncated
        with pytest.raises(WireError, match="frames, expected"):
            c.decode(frames + [b"x"], tuple(f.shape))
        key = torch.randn(1, 1, 32)
        assert c.message_bytes((1, 1, 32)) == key_bytes(32, name) == 32 + sum(
            len(x) for x in c.encode(key))
    bad = Codec("int8").encode(f)
    bad[2] = np.full(8, np.nan, np.float32).tobytes()
    with pytest.raises(WireError, match="non-finite"):
        Codec("int8").decode(bad, tuple(f.shape))


def test_with_curve_each_drone_speaks_with_its_own_key_and_others_are_refused():
    """A key pair per drone and an allowlist of their public keys: a server admits each
    drone under its own name (so it knows who asks), and refuses a process with no CURVE,
    or with a key pair the allowlist does not name (another swarm's drone). The shared
    client key it replaces proved membership of the swarm, not which drone spoke."""
    import zmq

    from main_env.deploy.links import (
        SwarmKeys,
        peer_of,
        secure_client,
        secure_server,
        start_authenticator,
    )

    keys = SwarmKeys.generate(3)
    ctx = zmq.Context()
    auth = start_authenticator(ctx, keys)
    server = ctx.socket(zmq.ROUTER)
    server.setsockopt(zmq.LINGER, 0)
    secure_server(server, keys, 0)
    port = server.bind_to_random_port("tcp://127.0.0.1")

    def ask(configure) -> str | None:
        """Who the server saw ask (None: it was refused)."""
        s = ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        configure(s)
        s.connect(f"tcp://127.0.0.1:{port}")
        s.send_multipart([b"1", b"key", b"0"])
        who = None
        if server.poll(1500):
            frames = server.recv_multipart(copy=False)
            assert [f.bytes for f in frames[1:]] == [b"1", b"key", b"0"]
            who = peer_of(frames[0])
            server.send_multipart([frames[0].bytes, b"reply"])
            assert s.poll(1500) and s.recv_multipart() == [b"reply"]
        s.close()
        return who

    foreign = SwarmKeys.generate(3)
    try:
        assert ask(lambda s: secure_client(s, keys, 1, 0)) == "drone1"
        assert ask(lambda s: secure_client(s, keys, 2, 0)) == "drone2"
        assert ask(lambda s: None) is None  # no CURVE at all
        # CURVE with the server's public key but a drone key the allowlist lacks
        mixed = SwarmKeys((keys.drones[0], foreign.drones[1], keys.drones[2]))
        assert ask(lambda s: secure_client(s, mixed, 1, 0)) is None
    finally:
        server.close()
        auth.stop()
        ctx.term()


def test_swarm_keys_are_made_once_per_folder_and_checked(tmp_path):
    from main_env.deploy.links import SwarmKeys

    a = SwarmKeys.in_folder(tmp_path, 3)
    assert (tmp_path / "swarm-keys.json").stat().st_mode & 0o077 == 0  # secret: owner only
    assert SwarmKeys.in_folder(tmp_path, 3) == a
    with pytest.raises(ConfigError, match="keys for 3 drones; this swarm has 6"):
        SwarmKeys.in_folder(tmp_path, 6)
    old = tmp_path / "old"  # the shared-client format is refused, not misread
    old.mkdir()
    (old / "swarm-keys.json").write_text('{"servers": [], "client": ["a", "b"]}')
    with pytest.raises(ConfigError, match="a key pair per drone"):
        SwarmKeys.in_folder(old, 3)
    assert (old / "swarm-keys.json").read_text().startswith('{"servers"')  # kept


def test_the_request_list_is_bounded_and_its_drops_counted():
    """A request for a timestep gone from the outbox is dropped at once, and requests
    for timesteps not yet published are held up to MAX_PENDING (the oldest dropped):
    the server's list used to keep both forever. A message not addressed to this drone,
    or with a broken header, is refused and counted; a pushed key is kept for the main
    thread, and one for a timestep it already took is late."""
    import threading
    import time

    import zmq

    from main_env.deploy.server import MAX_PENDING, Inbox, Outbox, serve, serve_stats

    ctx = zmq.Context()
    server = ctx.socket(zmq.ROUTER)
    server.setsockopt(zmq.LINGER, 0)
    server.bind("inproc://serve")
    client = ctx.socket(zmq.DEALER)
    client.setsockopt(zmq.LINGER, 0)
    client.connect("inproc://serve")
    outbox, inbox, stop, stats = Outbox(), Inbox(), threading.Event(), serve_stats()

    def item(tag: bytes) -> dict:
        return {"features": [tag], "codec": "fp16", "shape": (1, 1, 1)}

    for t in range(10):  # published 0..9: 0..4 evicted since
        outbox.put(t, item(b"f%d" % t))
    thread = threading.Thread(target=serve, args=(server, 0, 6, outbox, inbox, stop, stats),
                              daemon=True)
    thread.start()

    def request(t: int, rid: int, receiver: int = 0) -> None:
        client.send_multipart(Header("feature_request", "fp16", 3, receiver, t, rid).encode([]))

    try:
        request(2, 1)  # gone
        request(9, 2)  # answered
        assert client.poll(2000)
        head, payload = Header.decode(client.recv_multipart())
        assert payload == [b"f9"] and (head.kind, head.sender, head.receiver, head.request) == (
            "feature_reply", 0, 3, 2)
        request(9, 3, receiver=4)  # not addressed to this drone
        client.send_multipart([b"\0" * 32])  # no header
        client.send_multipart(Header("key", "fp16", 3, 0, 0).encode([b"k"]))
        for r in range(MAX_PENDING + 44):  # not published yet
            request(50, r + 4)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            with stats["lock"]:
                if stats["dropped_requests"] + stats["pending"] == MAX_PENDING + 44:
                    break
            time.sleep(0.02)
        with stats["lock"]:
            assert stats["stale_requests"] == 1 and stats["answered"] == 1
            assert stats["pending"] == MAX_PENDING and stats["dropped_requests"] == 44
            assert stats["malformed"] == 2 and stats["key_bytes"] == {0: 33}
        assert inbox.take(0, [3], 1.0) == {3: ([b"k"], 33)}
        client.send_multipart(Header("key", "fp16", 3, 0, 0).encode([b"k"]))  # too late
        outbox.put(50, item(b"late"))  # the held ones answered
        got = 0
        while client.poll(2000) and got < MAX_PENDING:
            assert Header.decode(client.recv_multipart())[1] == [b"late"]
            got += 1
        assert got == MAX_PENDING
        with stats["lock"]:
            assert stats["late_keys"] == 1
    finally:
        stop.set()
        thread.join()
        client.close()
        server.close()
        ctx.term()


def test_a_message_header_is_32_bytes_and_checked():
    from main_env.env.comm import HEADER_BYTES, KINDS

    for kind in KINDS:
        msg = Header(kind, "int8", 5, 0, 2**32 - 1, 7, (64, 32, 32)).encode([b"ab", b""])
        assert len(msg[0]) == HEADER_BYTES == 32
        assert Header.decode(msg) == (Header(kind, "int8", 5, 0, 2**32 - 1, 7, (64, 32, 32)),
                                      [b"ab", b""])
    msg = Header("key", "fp16", 1, 0, 3).encode([b"abc"])
    for bad, match in ([[msg[0][:-1], *msg[1:]], "of 31 bytes"],
                       [[b"XAIN" + msg[0][4:], *msg[1:]], "magic"],
                       [[msg[0], b"abcd"], "announces 1 frames of 3 bytes"],
                       [[msg[0]], "announces 1 frames"],
                       [[msg[0][:5] + b"\x09" + msg[0][6:], *msg[1:]], "kind 9"]):
        with pytest.raises(WireError, match=match):
            Header.decode(bad)
    with pytest.raises(WireError, match="takes only messages to itself"):
        read_message(msg, 1, 6)  # to drone 0, read by drone 1
    with pytest.raises(WireError, match="drone2 sent a message naming drone 1"):
        read_message(msg, 0, 6, who="drone2")  # CURVE says drone 2 signed it
