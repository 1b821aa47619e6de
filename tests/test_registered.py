"""The registered swarm: sensor records, pose and depth noise, the registered warp, and the
environment's ``alignment="pose"`` mode (its tables and batched copies step as it does)."""

from __future__ import annotations

import numpy as np
import pytest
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


def test_a_sensor_record_has_no_depth_under_the_dirt_and_noisy_depth_elsewhere():
    depth = np.full((16, 16), 10.0)
    dirty = np.zeros((16, 16), bool)
    dirty[2:6, 3:9] = True
    rec = sensor_record(_frame(depth, np.eye(4)), np.zeros((16, 16, 3), np.uint8),
                        SensorNoise(depth_rel=0.05), np.random.default_rng(1), dirty)
    assert isinstance(rec, SensorRecord) and not hasattr(rec, "semantic")
    assert np.isnan(rec.depth[dirty]).all()
    clean = rec.depth[~dirty]
    assert np.isfinite(clean).all() and np.std(clean) == pytest.approx(0.5, rel=0.2)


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
