"""``poseoverlap``, the registered swarm's geometric who-to-ask rule: its geometry on
cameras placed by hand, and on the tiny dataset against the ground-truth Oracle."""

from __future__ import annotations

import numpy as np
import pytest

from main_env import swarm_perception_v0 as sp
from main_env.env.comm import pose_matrix, pose_vector
from main_env.errors import ConfigError
from main_env.wrappers.views import ground_points, seen_share
from policies.evaluate import run_episodes
from policies.registry import make_policy

K = np.array([[64.0, 0.0, 64.0], [0.0, 64.0, 64.0], [0.0, 0.0, 1.0]])


def down(x: float, y: float, z: float) -> np.ndarray:
    """A camera at (x, y, z) looking straight down (image x east, image y south)."""
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
    pose[:3, 3] = (x, y, z)
    return pose


def test_ground_points_and_shares_follow_the_cameras():
    cells = np.zeros((8, 8), bool)
    cells[:, :4] = True  # the left half of the image: west of the camera
    pts = ground_points(cells, 16, down(0, 0, 30), K)
    assert pts.shape == (32, 3) and np.allclose(pts[:, 2], 0)
    assert (pts[:, 0] < 0).all()  # west
    assert np.abs(pts[:, 0]).max() <= 30 and np.abs(pts[:, 1]).max() <= 30  # 90-degree view
    assert seen_share(pts, down(0, 0, 30), K, (128, 128)) == 1.0  # its own view
    assert seen_share(pts, down(-20, 0, 30), K, (128, 128)) == 1.0  # a peer to the west
    assert seen_share(pts, down(200, 0, 30), K, (128, 128)) == 0.0  # one far east
    half = seen_share(pts, down(15, 0, 30), K, (128, 128))
    assert 0.0 < half < 1.0  # one to the east sees part
    up = np.eye(4)
    up[:3, 3] = (0, 0, 30)
    up[:3, :3] = np.diag([1.0, 1.0, 1.0])  # looking up: no ray meets the ground
    assert len(ground_points(cells, 16, up, K)) == 0
    assert np.allclose(pose_matrix(pose_vector(down(1, 2, 3))), down(1, 2, 3))


def test_it_is_deployable_and_needs_broadcast_poses(make):
    policy = make_policy("poseoverlap2")
    assert not policy.privileged and policy.k == 2
    env = make(num_drones=3, split="test", max_cycles=2, alignment="pose")
    with pytest.raises(ConfigError, match="observe_poses"):
        run_episodes(policy, env, episodes=1, seed=0)
    with pytest.raises(ConfigError, match="k >= 1"):
        make_policy("poseoverlap0")


def test_it_asks_the_peers_the_oracle_asks_from_poses_alone(make):
    env = make(num_drones=6, split="test", max_cycles=4, alignment="pose",
               observe_poses=True, pose_noise=(0.2, 0.2), degraded_agents=2)
    geo = run_episodes(make_policy("poseoverlap"), env, episodes=2, seed=0)
    oracle = run_episodes(make_policy("oracle", env), env, episodes=2, seed=0)
    assert geo["clean_ask_rate"] <= 20  # a clean-looking camera asks nobody
    # It picks the peer covering most of the dirt far more often than chance (1 in 5).
    assert geo["who_accuracy"] >= 50, geo
    assert geo["links_per_agent_step"] < 1
    assert oracle["who_accuracy"] == 100


def test_the_features_cache_returns_what_it_would_compute(make):
    from main_env.env.agent_view import AgentView
    from main_env.wrappers.views import geometry_features

    env = make(num_drones=6, split="test", max_cycles=2, alignment="pose",
               observe_poses=True, pose_noise=(0.2, 0.2), degraded_agents=2)
    obs, _ = env.reset(seed=1)
    view, idx = AgentView(env), np.arange(env.n)
    batch = {k: np.stack([obs[a][k] for a in env.possible_agents]) for k in obs[env.agents[0]]}
    plain = geometry_features(view, idx, batch)
    cache: dict = {}
    first = geometry_features(view, idx, batch, cache)
    assert len(cache) == env.n and plain["dirt"].max() > 0
    again = geometry_features(view, idx[::-1], {k: v[::-1] for k, v in batch.items()}, cache)
    assert len(cache) == env.n  # every row a hit
    for k in plain:
        assert np.array_equal(first[k], plain[k]) and np.array_equal(again[k][::-1], plain[k])


def test_ppo_with_geometry_sees_what_the_rule_computes_and_runs_deployed(tiny, model,
                                                                         tmp_path):
    """Trained with ``geometry``, PPO observes the rule's per-peer shares and the dirt
    share, in training (the VecEnv, autoreset included) as when deployed (PPOPolicy on
    the environment's observations); its checkpoint is refused where poses are not
    broadcast."""
    from main_env.env.agent_view import AgentView
    from main_env.errors import CheckpointError
    from main_env.wrappers.sb3 import SwarmVecEnv
    from policies.geometric import PoseOverlap
    from policies.sb3 import load_policy
    from policies.train import PPOConfig, train_ppo

    reg = {"data": tiny, "model": model, "num_drones": 3, "alignment": "pose",
           "observe_poses": True, "max_cycles": 2}
    venv = SwarmVecEnv({**reg, "split": "train"}, copies=2, seed=3, image_downsample=4,
                       geometry=True)
    obs = venv.reset()
    assert obs["peer_overlap"].shape == (6, 2) and obs["dirt"].shape == (6, 1)

    def rule(env, agent_obs):  # the deployable rule's shares on one copy's observations
        p = PoseOverlap()
        p.reset(AgentView(env))
        return np.stack([p.shares(a, o) for a, o in agent_obs.items()])

    def full_obs(k):  # copy k's current observations at full size
        batch = venv.batched.core.observe([k])
        return {a: {key: v[0, i] for key, v in batch.items()}
                for i, a in enumerate(venv.envs[k].possible_agents)}

    for k in range(2):
        assert np.allclose(obs["peer_overlap"][3 * k:3 * k + 3], rule(venv.envs[k],
                                                                     full_obs(k)))
    assert obs["dirt"].max() > 0  # a degraded drone judged itself dirty
    for _ in range(2):  # to the episodes' end: autoreset to new episodes (new cameras)
        venv.step_async(np.ones((6, 2), np.int64))
        obs, _, done, infos = venv.step_wait()
    assert done.all() and "peer_overlap" in infos[0]["terminal_observation"]
    for k in range(2):
        assert np.allclose(obs["peer_overlap"][3 * k:3 * k + 3], rule(venv.envs[k],
                                                                     full_obs(k)))
    venv.close()
    with pytest.raises(ConfigError, match="observe_poses"):
        SwarmVecEnv({**reg, "observe_poses": False, "split": "train"}, geometry=True)

    pc = PPOConfig(timesteps=48, copies=2, n_steps=8, batch_size=48, n_epochs=1,
                   save_every=48, geometry=True, env={**reg, "split": "train"})
    out = train_ppo(pc, tmp_path / "run", progress=False)
    env = sp.parallel_env(**reg, split="test")
    policy, meta = load_policy(out, env)
    assert meta["extractor"]["geometry"] is True
    assert "peer_overlap" in policy.observation_space.spaces
    res = run_episodes(make_policy(f"ppo:{out}"), env, episodes=1, seed=0)
    assert res["agent_steps"] == 6
    with pytest.raises(CheckpointError, match="trained for"):
        load_policy(out, sp.parallel_env(**{**reg, "observe_poses": False}, split="test"))


def test_a_geometric_handshake_reads_the_shares_and_is_a_prior_only_with_geometry(
        tiny, model, tmp_path):
    """``HandshakeConfig(geometry=True)``: the scorer's inputs gain the rule's shares; fit
    to the oracle's labels it asks the Oracle's peer far more often than chance (the
    keys alone reach about 60 % on the demo); it is refused where poses are not
    broadcast, and as a PPO prior it needs a PPO with ``geometry``, whose frozen copy
    scores as the scorer does."""
    import torch

    from main_env.env.agent_view import AgentView
    from main_env.errors import CheckpointError
    from policies.extractor import SwarmExtractor
    from policies.handshake import (
        HandshakeConfig,
        HandshakePolicy,
        scorer_inputs,
        train_handshake,
    )
    from policies.sb3 import load_policy
    from policies.train import PPOConfig, train_ppo

    reg = {"data": tiny, "model": model, "num_drones": 6, "alignment": "pose",
           "observe_poses": True, "max_cycles": 4, "pose_noise": (0.2, 0.2),
           "degraded_agents": 2}
    env = sp.parallel_env(**reg, split="train")
    fit = train_handshake(env, HandshakeConfig(episodes=6, epochs=300, geometry=True,
                                               calibrate_episodes=0), tmp_path / "hs",
                          progress=False)
    assert fit["samples"] == 6 * 4 * 6
    policy = HandshakePolicy(tmp_path / "hs")
    assert policy.geometry and policy.model.geometry
    res = run_episodes(policy, sp.parallel_env(**reg, split="test"), episodes=2, seed=0)
    assert res["who_accuracy"] >= 50 and res["clean_ask_rate"] <= 20, res  # chance: 20 %
    with pytest.raises(ConfigError, match="observe_poses"):
        run_episodes(policy, sp.parallel_env(**{**reg, "observe_poses": False},
                                             split="test"), episodes=1, seed=0)

    base = {"timesteps": 24, "copies": 2, "n_steps": 4, "batch_size": 24, "n_epochs": 1,
            "save_every": 24, "prior": str(tmp_path / "hs"), "env": {**reg, "split": "train"}}
    with pytest.raises(ConfigError, match="--geometry"):
        train_ppo(PPOConfig(**base), tmp_path / "plain", progress=False)
    out = train_ppo(PPOConfig(**base, geometry=True), tmp_path / "ppo", progress=False)
    ppo, meta = load_policy(out, env)
    assert meta["extractor"]["prior_geometry"] is True
    obs, _ = env.reset(seed=5)
    x = scorer_inputs(AgentView(env), obs, list(obs), geometry=True)
    t = {k: torch.from_numpy(v) for k, v in x.items()}
    with torch.no_grad():
        assert torch.equal(ppo.features_extractor.prior(t["own"], t["peers"], t["overlap"],
                                                        t["dirt"]),
                           policy.model(t["own"], t["peers"], t["overlap"], t["dirt"]))
    with pytest.raises(CheckpointError, match="geometric"):
        SwarmExtractor(ppo.observation_space, prior_hidden=64, prior_geometry=True)
