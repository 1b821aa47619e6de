"""The registered swarm: sensor records, pose and depth noise, the registered warp, and the
environment's ``alignment="pose"`` mode (its tables and batched copies step as it does)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_env import rollout, same

from main_env import swarm_perception_v0 as sp
from main_env.data.correspond import correspond
from main_env.data.schema import Frame, SensorRecord
from main_env.data.sensors import SensorNoise, perturb_pose, sensor_record
from main_env.env.batched import BatchedSwarm
from main_env.env.comm import registration_bytes
from main_env.env.outcomes import build_outcomes
from main_env.errors import ConfigError
from main_env.models.registration import warp, within_one_cell

K = np.array([[64.0, 0, 64], [0, 64.0, 64], [0, 0, 1]])


def _frame(depth: np.ndarray, pose: np.ndarray) -> Frame:
    h, w = depth.shape
    return Frame(np.zeros((h, w, 3), np.uint8), depth.astype(np.float32),
                 np.zeros((h, w), np.uint8), np.zeros((h, w), np.int32), pose, K, 0.0)


def test_pose_noise_has_the_asked_spread_and_is_drawn_per_call():
    noise = SensorNoise(position_m=0.5, rotation_deg=2.0)
    rng = np.random.default_rng(0)
    pose = np.eye(4)
    draws = np.stack([perturb_pose(pose, noise, rng) for _ in range(4000)])
    assert np.std(draws[:, :3, 3], axis=0) == pytest.approx([0.5] * 3, rel=0.06)
    # rotation angle of R (about some axis): the three angles' combined spread
    angle = np.degrees(np.arccos(np.clip((np.trace(draws[:, :3, :3], axis1=1, axis2=2) - 1)
                                         / 2, -1, 1)))
    assert np.sqrt(np.mean(angle ** 2)) == pytest.approx(2.0 * np.sqrt(3), rel=0.06)
    assert len({d.tobytes() for d in draws}) == len(draws)  # never the same draw twice
    exact = perturb_pose(pose, SensorNoise(), rng)
    assert np.array_equal(exact, pose)


@pytest.mark.parametrize("bad", [{"position_m": -1.0}, {"rotation_deg": float("nan")},
                                 {"depth_rel": float("inf")}, {"position_m": "1"}])
def test_bad_sensor_noise_is_refused(bad):
    with pytest.raises(ConfigError, match=next(iter(bad))):
        SensorNoise(**bad)


def test_a_sensor_record_has_noisy_depth_everywhere():
    depth = np.full((16, 16), 10.0)
    rec = sensor_record(_frame(depth, np.eye(4)), np.zeros((16, 16, 3), np.uint8),
                        SensorNoise(depth_rel=0.05), np.random.default_rng(1))
    assert isinstance(rec, SensorRecord) and not hasattr(rec, "semantic")
    assert np.isfinite(rec.depth).all() and np.std(rec.depth) == pytest.approx(0.5, rel=0.2)


def test_the_true_rectangle_reaches_only_the_drones_camera(tiny):
    # the same degraded frame with its rectangle moved: the depth camera and the pose
    # estimate read the same, only the image differs (ground truth stays in the world)
    env = sp.parallel_env(data=tiny, split="all", alignment="pose", degraded_agents=[1],
                          degradation_pool=1)
    env.reset(seed=0)
    w = env.world
    key = w.frame_key(1, w.t)
    y0, x0, y1, x1 = key.rect
    moved = key._replace(rect=(0, 0, y1 - y0, x1 - x0) if y0 or x0 else (4, 4, y1 + 4,
                                                                         x1 + 4))
    a, b = w.sensor(key, w.pose_draw), w.sensor(moved, w.pose_draw)
    assert np.array_equal(a.depth, b.depth) and np.isfinite(a.depth).all()
    assert np.array_equal(a.pose, b.pose) and np.array_equal(a.K, b.K)
    assert not np.array_equal(a.rgb, b.rgb)
    assert np.array_equal(w.pose_estimate(key, w.pose_draw), w.pose_estimate(moved,
                                                                             w.pose_draw))


def test_a_sender_vouches_only_for_what_its_own_dirt_estimate_calls_clean(tiny):
    from main_env.data.sensors import dirt_estimate, vouched

    env = sp.parallel_env(data=tiny, split="all", alignment="pose", degraded_agents=[1],
                          degradation_pool=1)
    env.reset(seed=0)
    w = env.world
    rec = w.sensor(w.frame_key(1, w.t), w.pose_draw)
    dirt = dirt_estimate(rec.rgb, 4)
    assert dirt.any()  # a noise rectangle is seen
    out = vouched(rec, 4)
    unread = np.isnan(out.depth).reshape(dirt.shape[0], 4, dirt.shape[1], 4).all((1, 3))
    assert np.array_equal(unread, dirt)
    assert np.array_equal(out.depth[~np.isnan(out.depth)], rec.depth[~np.isnan(out.depth)])
    clean = w.sensor(w.frame_key(0, w.t), w.pose_draw)
    if not dirt_estimate(clean.rgb, 4).any():
        assert vouched(clean, 4) is clean


def test_the_warp_finds_the_true_correspondences_with_exact_poses(tiny):
    ep = tiny.split("test")[0]
    scores = []
    for t in range(0, ep.num_steps, 2):
        for a, b in [(0, 1), (1, 0), (2, 3), (4, 5)]:
            fa, fb = ep.frame(t, a), ep.frame(t, b)
            truth = correspond(ep, (t, a), (t, b))
            if np.mean(truth != 1024) < 0.2:
                continue
            sb = sensor_record(fb, fb.rgb, SensorNoise(), np.random.default_rng(0))
            al = warp(sb, fa.pose, fa.K, fa.depth.shape, 4)
            took = np.where(al.score > al.nomatch, al.index, 1024)
            scores.append(within_one_cell(took, truth, (32, 32)))
            # where nothing true matches, the warp rarely claims a match
            assert np.mean((took != 1024) & (truth == 1024)) < 0.1
    assert len(scores) >= 4 and np.mean(scores) > 0.95


def test_the_warp_keeps_the_nearest_surface():
    # A near square (5 m) in front of a far wall (20 m); the receiver stands 1.5 m to the
    # right, so by parallax the near square slides over wall pixels: they must lose.
    depth = np.full((64, 64), 20.0)
    depth[24:40, 24:40] = 5.0
    sender = SensorRecord(np.zeros((64, 64, 3), np.uint8), depth.astype(np.float32),
                          np.eye(4), K, 0.0)
    pose_a = np.eye(4)
    pose_a[0, 3] = 1.5
    al = warp(sender, pose_a, K, (64, 64), 4)
    took = al.score > al.nomatch
    near_cells = {r * 16 + c for r in range(6, 10) for c in range(6, 10)}
    # the near square shifts left by 64 * 1.5 / 5 = 19 px (~5 cells), the wall by 5 px
    landed = [int(al.index[r, c]) for r in range(7, 9) for c in range(1, 4)]
    assert all(i in near_cells for i in landed) and took[7:9, 1:4].all()
    # cells the wall alone reaches map onto wall cells
    assert int(al.index[1, 1]) not in near_cells


def test_an_empty_or_unreadable_depth_matches_nothing():
    depth = np.full((16, 16), np.nan, np.float32)
    sender = SensorRecord(np.zeros((16, 16, 3), np.uint8), depth, np.eye(4), K, 0.0)
    al = warp(sender, np.eye(4), K, (16, 16), 4)
    assert (al.index == 16).all() and (al.score == 0).all() and (al.nomatch == 1).all()


@pytest.mark.parametrize("bad, field", [
    ({"alignment": "posed"}, "alignment"),
    ({"pose_noise": (0.2, 0.2)}, "pose_noise"),  # with the unregistered MAIN
    ({"depth_noise": 0.1}, "depth_noise"),
    ({"alignment": "pose", "pose_noise": (-0.1, 0.2)}, "metres"),
    ({"alignment": "pose", "pose_noise": (0.1, float("nan"))}, "degrees"),
    ({"alignment": "pose", "pose_noise": 0.2}, "pose_noise"),
    ({"alignment": "pose", "depth_noise": -1.0}, "depth_noise"),
    ({"alignment": "pose", "pose_noise_pool": -1}, "pose_noise_pool"),
    ({"alignment": "pose", "precomputed": "somewhere"}, "precomputed"),
])
def test_bad_registration_config_is_refused_before_anything_opens(bad, field):
    with pytest.raises(ConfigError, match=field):
        sp.parallel_env(data="/nonexistent", **bad)


REG = {"num_drones": 3, "split": "test", "max_cycles": 4, "degradation_pool": 2,
       "alignment": "pose", "pose_noise_pool": 2}


def test_the_pose_mode_fuses_by_pose_and_counts_the_warp_on_the_wire(tiny):
    plain = sp.parallel_env(data=tiny, num_drones=3, split="test")
    env = sp.parallel_env(data=tiny, **REG)
    assert env.message_bytes == plain.message_bytes + registration_bytes((64, 64))
    env.reset(seed=3)
    w = env.world
    key = w.frame_key(0, w.t)
    a, b = w.sensor(key, w.pose_draw), w.sensor(w.frame_key(1, w.t), w.pose_draw)
    assert not np.allclose(a.pose, w.gt_frame(w.t, 0).pose)  # the default 0.2 m / 0.2 deg
    assert a is w.sensor(key, w.pose_draw)  # one record per (frame, draw)
    err_a = a.pose[:3, 3] - w.gt_frame(w.t, 0).pose[:3, 3]
    err_b = b.pose[:3, 3] - w.gt_frame(w.t, 1).pose[:3, 3]
    assert not np.allclose(err_a, err_b)  # drones draw their own errors
    w2 = sp.parallel_env(data=tiny, **REG)
    w2.reset(seed=3)
    assert w2.world.pose_draw == w.pose_draw
    assert np.array_equal(w2.world.sensor(key, w.pose_draw).pose, a.pose)
    # every peer asked: a degraded drone's delivered messages are aligned by the warp
    asked = {ag: np.ones(2, np.int64) for ag in env.agents}
    _, _, _, _, infos = env.step(asked)
    assert env.perception.counts["aligned"] == 6  # 3 receivers x 2 peers, no MAIN match
    assert all(i["bytes_received"] > 2 * env.message_bytes - 1 for i in infos.values())


def test_the_unregistered_episode_streams_are_unchanged_by_registration(tiny):
    # same seed, same episode, window and degradations with either alignment
    plain = sp.parallel_env(data=tiny, num_drones=3, split="test", max_cycles=4)
    reg = sp.parallel_env(data=tiny, **{**REG, "degradation_pool": 8})
    for seed in range(4):
        plain.reset(seed=seed)
        reg.reset(seed=seed)
        assert (plain.world.episode.name, plain.world.t0, plain.world.rects) == \
            (reg.world.episode.name, reg.world.t0, reg.world.rects)
        assert plain.world.pose_draw is None and reg.world.pose_draw is not None


@pytest.fixture(scope="module")
def reg_table(tiny, tmp_path_factory):
    root = tmp_path_factory.mktemp("outcomes") / "registered"
    build_outcomes(root, sp.parallel_env(data=tiny, **REG), splits=("test",), progress=False)
    return root


def test_a_registered_table_steps_as_live_and_batched_copies_do(tiny, reg_table):
    live = sp.parallel_env(data=tiny, **REG)
    looked = sp.parallel_env(data=tiny, **REG, outcomes=str(reg_table))
    a, b = rollout(live, seed=2, episodes=3), rollout(looked, seed=2, episodes=3)
    assert same(a, b)
    assert looked.outcomes.misses == 0 and looked.outcomes.hits > 0
    rewards = [r for entry in a if entry[0] != "reset" for r in entry[1].values()]
    assert len(set(rewards)) > 3
    # the pose draws are part of the table's configurations
    assert len(looked.outcomes.config_index) == 3 * 2 * 2
    # batched copies, live and looked up, give the ParallelEnv's rewards
    for table in (None, str(reg_table)):
        venv = BatchedSwarm(copies=2, seed=7, data=tiny, **REG, outcomes=table)
        envs = [sp.parallel_env(data=tiny, **REG) for _ in range(2)]
        venv.reset()
        for k, e in enumerate(envs):
            e.reset(seed=7 + k)
        rng = np.random.default_rng(0)
        for _ in range(3):
            acts = rng.integers(0, 2, (2, 3, 2))
            _, rew, *_ = venv.step(acts)
            for k, e in enumerate(envs):
                _, r, *_ = e.step({ag: acts[k, i] for i, ag in enumerate(e.possible_agents)})
                assert np.allclose(rew[k], [r[ag] for ag in e.possible_agents])


def test_a_table_of_another_alignment_or_noise_is_refused(tiny, reg_table, tmp_path):
    with pytest.raises(ConfigError, match="alignment"):
        sp.parallel_env(data=tiny, **{**REG, "alignment": "learned", "pose_noise_pool": 8},
                        outcomes=str(reg_table))
    with pytest.raises(ConfigError, match="pose_noise"):
        sp.parallel_env(data=tiny, **REG, pose_noise=(1.0, 1.0), outcomes=str(reg_table))
    with pytest.raises(ConfigError, match="pose_noise_pool"):
        build_outcomes(tmp_path / "fresh", sp.parallel_env(data=tiny, **{
            **REG, "pose_noise_pool": 0}), splits=("test",), progress=False)


def _features_by_truth(truth: np.ndarray, rng, k: int = 16, noise: float = 0.05):
    """Sender features (k, 32, 32) random per cell; receiver features copy the sender's
    at each true match (plus noise), random where none: features that match exactly
    where the ground truth says, so a refinement's failures are its own."""
    fb = rng.standard_normal((k, 32, 32)).astype(np.float32) + 3.0
    flat = fb.reshape(k, -1)
    has = truth.ravel() != 1024
    fa = rng.standard_normal((k, 1024)).astype(np.float32) + 3.0
    fa[:, has] = flat[:, truth.ravel()[has]] + noise * rng.standard_normal((k, has.sum()))
    return fa.reshape(k, 32, 32), fb


def test_the_refinement_recovers_a_noisy_pose_from_matching_features(tiny):
    from main_env.models.registration import agreement, received_geometry, refine_pose

    ep = tiny.split("test")[0]
    rng = np.random.default_rng(0)
    fixed = 0
    pairs = [(t, a, b) for t in range(0, ep.num_steps, 2) for a in range(6) for b in range(6)
             if a != b]
    for t, a, b in pairs:
        truth = correspond(ep, (t, a), (t, b))
        if np.mean(truth != 1024) < 0.3:
            continue
        fa_, fb_ = ep.frame(t, a), ep.frame(t, b)
        fa, fb = _features_by_truth(truth, rng)
        geometry = received_geometry(sensor_record(fb_, fb_.rgb, SensorNoise(), rng))
        noisy = perturb_pose(fa_.pose, SensorNoise(2.0, 2.0), rng)
        first = warp(geometry, noisy, fa_.K, (128, 128), 4, sender_stride=2)
        clean = np.ones((32, 32), bool)
        ref = refine_pose(fa, fb, first, clean, noisy, fa_.K, geometry, 4, radius=8)
        assert ref.pose is not None and ref.inliers >= 12
        assert np.linalg.norm(ref.pose[:3, 3] - fa_.pose[:3, 3]) < \
            np.linalg.norm(noisy[:3, 3] - fa_.pose[:3, 3])
        again = warp(geometry, ref.pose, fa_.K, (128, 128), 4, sender_stride=2)

        def right(al, truth=truth):
            return within_one_cell(np.where(al.score > al.nomatch, al.index, 1024), truth,
                                   (32, 32))
        assert right(again) > max(0.9, right(first))
        assert agreement(fa, fb, again, clean)[0] > agreement(fa, fb, first, clean)[0]
        fixed += 1
        if fixed == 3:
            break
    assert fixed == 3
    # features that do not match at all confirm nothing
    fa = rng.standard_normal((16, 32, 32)).astype(np.float32)
    assert agreement(fa, fb, again, clean)[0] < 0.3


def test_the_pose_learned_mode_refines_or_refuses_every_fused_peer(tiny):
    env = sp.parallel_env(data=tiny, **{**REG, "alignment": "pose+learned",
                                        "pose_noise": (2.0, 2.0)})
    env.reset(seed=0)
    env.step({ag: np.ones(2, np.int64) for ag in env.agents})
    r = env.perception.refinements
    assert r["tried"] == 6 and r["kept"] + r["refused"] <= 6
    # random MAIN weights: features that confirm little, so some peer is refused
    assert r["refused"] > 0


def test_the_dirt_estimate_finds_the_noise_rectangle_and_not_clean_views(tiny):
    from main_env.data.sensors import dirt_estimate

    env = sp.parallel_env(data=tiny, split="all", degradation_pool=0)
    tp = fp = fn = flagged_clean = clean = 0
    for seed in range(6):
        env.reset(seed=seed)
        w = env.world
        for d in range(w.n):
            est = dirt_estimate(w.image(w.frame_key(d, w.t)), 4)
            true = w.mask(d, w.t)[2::4, 2::4]
            tp, fp, fn = tp + (est & true).sum(), fp + (est & ~true).sum(), fn + (~est & true).sum()
            if not true.any():
                clean += 1
                flagged_clean += est.any()
    assert tp / (tp + fp) > 0.85 and tp / (tp + fn) > 0.9
    assert flagged_clean <= 0.05 * clean


def test_a_cell_reply_is_its_bytes_and_a_malformed_one_is_refused():
    import torch

    from main_env.env.comm import HEADER_BYTES, CellReply, WireError, needed_reply_bytes

    rng = np.random.default_rng(0)
    cells = np.sort(rng.choice(1024, 50, replace=False))
    votes = np.stack([rng.integers(9, 17, 50), np.zeros(50, int)])
    feats = torch.from_numpy(rng.standard_normal((32, 50)).astype(np.float32))
    for codec in ("fp32", "fp16", "int8"):
        wire = CellReply(codec, 32, 1024, 16)
        frames = wire.encode(cells, votes, feats)
        assert HEADER_BYTES + sum(len(f) for f in frames) + -(-50 * 24 // 8) == \
            needed_reply_bytes(50, 32, codec, 24)  # bytes counted = bytes sent
        c, v, f = wire.decode(frames)
        assert np.array_equal(c, cells) and np.array_equal(v, votes) and f.shape == (32, 50)
    wire = CellReply("fp32", 32, 1024, 16)
    frames = wire.encode(cells, votes, feats)
    for bad, why in [
        ([np.array([3, 2000], "<i2").tobytes(), *frames[1:]], "outside"),
        ([np.array([5, 5], "<i2").tobytes(), *frames[1:]], "strictly increasing"),
        ([frames[0][:-1], *frames[1:]], "int16"),
        ([frames[0], frames[1][:-2], *frames[2:]], "votes frame"),
        ([frames[0], np.full(100, 12, np.uint8).tobytes(), *frames[2:]], "votes sum"),
        ([frames[0], frames[1], frames[2][:-4]], "bytes, expected"),
        (frames[:1], "at least 2"),
    ]:
        with pytest.raises(WireError, match=why):
            wire.decode(bad)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=300), max_size=5), st.sampled_from(["fp32", "fp16", "int8"]))
def test_the_cell_reply_decoder_refuses_any_malformed_frames_without_crashing(frames, codec):
    from main_env.env.comm import CellReply, WireError

    wire = CellReply(codec, 4, 64, 16)
    try:
        cells, votes, feats = wire.decode(frames)
    except WireError:
        return
    assert ((cells >= 0) & (cells < 64)).all() and (np.diff(cells) > 0).all()
    assert votes.shape == (2, len(cells)) and feats.shape == (4, len(cells))


NEEDED = {**REG, "send": "needed", "pose_noise": (0.0, 0.0)}


@pytest.mark.parametrize("alignment", ["learned", "pose+learned"])
def test_needed_cells_need_the_pose_alignment(alignment):
    with pytest.raises(ConfigError, match="send='needed' needs alignment='pose'"):
        sp.parallel_env(data="/nonexistent", alignment=alignment, send="needed")
    with pytest.raises(ConfigError, match="send must be one of"):
        sp.parallel_env(data="/nonexistent", alignment="pose", send="some")


def test_a_needed_reply_carries_only_the_asked_cells_and_counts_them(tiny):
    from main_env.env.comm import needed_reply_bytes, needed_request_bytes

    env = sp.parallel_env(data=tiny, **NEEDED, degraded_agents=[0])
    full = sp.parallel_env(data=tiny, **{**NEEDED, "send": "all"}, degraded_agents=[0])
    env.reset(seed=1)
    full.reset(seed=1)
    acts = {ag: np.ones(2, np.int64) for ag in env.agents}
    own, sent = env.messages(env.t_send)  # this step's frames and messages
    _, rew, _, _, infos = env.step(acts)
    _, rew_all, _, _, infos_all = full.step(acts)
    k = env.model.net.feature_channels
    for a, ag in enumerate(env.possible_agents):
        peers = env.peer_order(ag)
        cells = env.perception.sent_cells([(own[a], sent[b]) for b in peers], env.sensor_of)
        want = sum(needed_reply_bytes(c, k, "fp32", env.sizes.switch_bits) for c in cells)
        assert infos[ag]["feature_bytes_received"] == want
        if a == 0:  # the degraded drone: some cells, far fewer bytes than whole maps
            assert 0 < max(cells) < 1024
            assert want < infos_all[ag]["feature_bytes_received"] / 3
        # each granted request's pose and mask is counted as sent by its receiver
        assert infos[ag]["bytes_sent"] >= 2 * needed_request_bytes(1024)
        if max(cells) == 0:  # nothing arrived that could be fused
            assert infos[ag]["miou"] == infos[ag]["miou_local"]


def test_needed_masks_size_a_request_by_the_cells_it_asks(tiny):
    from main_env.env.comm import after_keys
    from main_env.wrappers.sb3 import SwarmVecEnv

    probe = sp.parallel_env(data=tiny, **NEEDED, degraded_agents=[0])
    probe.reset(seed=2)
    bound = [probe.largest_reply_bytes(d) for d in range(probe.n)]
    # the degraded drone asks for its dirty cells, a clean one for (almost) none
    assert bound[1] < bound[0] < probe.message_bytes
    keys = (probe.n - 1) * probe.key_message_bytes
    budget = keys + bound[0]  # carries the dirty drone's largest reply, no whole map
    cfg = {**NEEDED, "degraded_agents": [0], "bandwidth_budget": float(budget)}
    for send, allowed in (("needed", True), ("all", False)):
        venv = SwarmVecEnv({"data": tiny, **cfg, "send": send}, copies=1, seed=2)
        venv.reset()
        masks = np.stack([venv.action_masks_of(s) for s in range(venv.n)])
        assert (masks[:, 1::2] == allowed).all(), send
        e = venv.envs[0]
        assert after_keys(e.link.bandwidth_budget, e.n, e.key_message_bytes) == bound[0]
    # What the mask allows, the budget rule grants: one request each, every reply within
    # its bound.
    env = sp.parallel_env(data=tiny, **cfg)
    env.reset(seed=2)
    for peer in range(env.n - 1):
        env.reset(seed=2)
        acts = {ag: np.eye(env.n - 1, dtype=np.int64)[peer] for ag in env.agents}
        _, _, _, _, infos = env.step(acts)
        for d, ag in enumerate(env.possible_agents):
            assert infos[ag]["granted"][peer]
            assert infos[ag]["feature_bytes_received"] <= bound[d]


@pytest.fixture(scope="module")
def needed_table(tiny, tmp_path_factory):
    root = tmp_path_factory.mktemp("outcomes") / "needed"
    build_outcomes(root, sp.parallel_env(data=tiny, **NEEDED), splits=("test",),
                   progress=False)
    return root


def test_a_needed_table_steps_as_live_and_batched_copies_do(tiny, needed_table):
    extra = {"bandwidth_budget": 60_000}  # budgets grant by each reply's own size
    live = sp.parallel_env(data=tiny, **NEEDED, **extra)
    looked = sp.parallel_env(data=tiny, **NEEDED, **extra, outcomes=str(needed_table))
    a, b = rollout(live, seed=4, episodes=3), rollout(looked, seed=4, episodes=3)
    assert same(a, b) and looked.outcomes.misses == 0
    for table in (None, str(needed_table)):
        venv = BatchedSwarm(copies=2, seed=3, data=tiny, **NEEDED, **extra, outcomes=table)
        envs = [sp.parallel_env(data=tiny, **NEEDED, **extra) for _ in range(2)]
        venv.reset()
        for k, e in enumerate(envs):
            e.reset(seed=3 + k)
        rng = np.random.default_rng(1)
        for _ in range(3):
            acts = rng.integers(0, 2, (2, 3, 2))
            _, rew, _, _, info = venv.step(acts)
            for k, e in enumerate(envs):
                _, r, _, _, inf = e.step({ag: acts[k, i] for i, ag in enumerate(e.agents)})
                assert np.allclose(rew[k], [r[ag] for ag in e.possible_agents])
                assert np.array_equal(info["bytes_received"][k],
                                      [inf[ag]["bytes_received"] for ag in e.possible_agents])


def test_a_registered_reply_geometry_is_its_counted_bytes_and_is_checked(tiny):
    from main_env.env.comm import WireError, decode_geometry, encode_geometry
    from main_env.models.registration import received_geometry

    ep = tiny.split("test")[0]
    f = ep.frame(1, 2)
    rec = sensor_record(f, f.rgb, SensorNoise(0.5, 0.5), np.random.default_rng(0))
    geo = received_geometry(rec)
    frames = encode_geometry(geo.pose, geo.K, geo.depth)
    assert sum(len(x) for x in frames) + 0 == registration_bytes((64, 64))
    pose, K, depth = decode_geometry(frames, (64, 64))
    # what the wire brings back is what the environment's receiver warps with
    assert np.array_equal(pose, geo.pose) and np.array_equal(K, geo.K)
    assert np.array_equal(depth, geo.depth, equal_nan=True)
    bad_pose = np.array(geo.pose)
    bad_pose[:3, :3] *= 2
    for bad, why in [(frames[:2], "3"), ([frames[0][:-4], *frames[1:]], "pose frame"),
                     (encode_geometry(bad_pose, geo.K, geo.depth), "orthonormal"),
                     (encode_geometry(geo.pose, np.zeros((3, 3)), geo.depth), "focal")]:
        with pytest.raises(WireError, match=why):
            decode_geometry(bad, (64, 64))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(max_size=80), max_size=4))
def test_the_geometry_decoder_refuses_any_malformed_frames_without_crashing(frames):
    from main_env.env.comm import WireError, decode_geometry

    try:
        pose, K, depth = decode_geometry(frames, (4, 4))
    except WireError:
        return
    assert pose.shape == (4, 4) and K.shape == (3, 3) and depth.shape == (4, 4)


def test_a_registered_evaluation_aligns_pairs_by_pose(tiny):
    import torch

    from main_env.data.pairs import CrossPairs
    from main_env.learn.evaluate import evaluate, registered_corr
    from main_env.models.variants import build_model

    torch.manual_seed(0)
    model = build_model("main", "lite").eval()
    pairs = CrossPairs(tiny, "test", min_overlap=0.3)
    idx = np.arange(min(6, len(pairs)))
    batch = [pairs[int(i)] for i in idx]
    primary = torch.stack([b["primary"] for b in batch])
    aux = torch.stack([b["aux"] for b in batch])
    got = registered_corr(model, pairs, idx, primary, aux, "pose", (0.0, 0.0))[:, 0].numpy()
    truth = np.stack([b["corr"].numpy() for b in batch])
    near = [within_one_cell(g, t, (32, 32)) for g, t in zip(got, truth, strict=True)]
    assert np.nanmean(near) > 0.95
    res = evaluate(model, pairs, max_samples=4, progress=False, alignment="pose",
                   pose_noise=(0.0, 0.0))
    # the correspondences reported are the registered ones fused (the random-weight
    # MAIN's own would be right on almost no cell)
    assert res["correspondence"]["degraded_within_one_cell"] > 90
    ceiling = evaluate(model, pairs, max_samples=4, progress=False, alignment="truth")
    assert ceiling["correspondence"]["degraded_within_one_cell"] == 100
    with pytest.raises(ConfigError, match="aligns a MAIN"):
        evaluate(build_model("inpainting", "lite"), pairs, max_samples=2, progress=False,
                 alignment="pose")


def test_the_sb3_adapter_steps_a_registered_swarm_as_the_parallel_env(tiny):
    from main_env.wrappers.sb3 import SwarmVecEnv

    cfg = {"data": tiny, **NEEDED, "max_cycles": 2}
    venv = SwarmVecEnv(cfg, copies=1, seed=5)
    venv.reset()
    env = sp.parallel_env(**cfg)
    env.reset(seed=5)
    acts = np.ones((3, 2), np.int64)
    venv.step_async(acts)
    _, rew, _, infos = venv.step_wait()
    _, want, *_ = env.step({ag: acts[i] for i, ag in enumerate(env.agents)})
    assert np.allclose(rew, [want[ag] for ag in env.possible_agents])


def test_observed_poses_are_the_broadcast_estimates_and_are_counted(tiny):
    from main_env.env.comm import POSE_BYTES

    cfg = {**REG, "observe_poses": True}
    env = sp.parallel_env(data=tiny, **cfg)
    plain = sp.parallel_env(data=tiny, **REG)
    assert env.key_message_bytes == plain.key_message_bytes + POSE_BYTES
    obs, _ = env.reset(seed=2)
    w = env.world
    for i, ag in enumerate(env.agents):
        est = w.sensor(w.frame_key(i, w.t), w.pose_draw).pose
        # the broadcast reads the episode's poses alone, with the sensor record's draws
        assert np.array_equal(w.pose_estimate(w.frame_key(i, w.t), w.pose_draw), est)
        assert np.array_equal(obs[ag]["own_pose"],
                              np.r_[est[:3, :3].ravel(), est[:3, 3]].astype(np.float32))
        assert env.observation_space(ag).contains(obs[ag])
        peers = env.peer_order(ag)
        assert np.array_equal(obs[ag]["peer_poses"][0], obs[env.agents[peers[0]]]["own_pose"])
    venv = BatchedSwarm(copies=2, seed=2, data=tiny, **cfg)
    got = venv.reset()
    assert np.array_equal(got["peer_poses"][0], np.stack([obs[a]["peer_poses"]
                                                          for a in env.possible_agents]))
    with pytest.raises(ConfigError, match="observe_poses"):
        sp.parallel_env(data="/nonexistent", observe_poses=True)
