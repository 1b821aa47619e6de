"""Ray RLlib trains the shared policy with two env runners in their own processes, and
on a registered swarm with the geometric rule's entries (the dev install has ray; the
tests are skipped where it is missing)."""

from __future__ import annotations

import json

import pytest
import torch

pytestmark = pytest.mark.rllib
ray = pytest.importorskip("ray")


def test_one_iteration_with_two_env_runners_then_resume(tiny_root, tmp_path):
    from policies.rllib import train

    env = {"data": str(tiny_root), "max_cycles": 4}
    try:
        doc = train(env, tmp_path / "rl", iterations=1, env_runners=2, fragment=8)
        first = doc["iterations"][0]
        assert first["env_steps"] >= 16 and first["agent_steps"] == 6 * first["env_steps"]
        doc = train(env, tmp_path / "rl", iterations=1, env_runners=2, fragment=8)
        assert [r["iteration"] for r in doc["iterations"]] == [1, 2]
        saved = json.loads((tmp_path / "rl" / "run.json").read_text())
        assert len(saved["iterations"]) == 2
    finally:
        ray.shutdown()


def test_registered_swarm_with_geometry(tiny_root, tmp_path):
    from main_env.wrappers.rllib import make_env
    from policies.rllib import train

    env = {"data": str(tiny_root), "max_cycles": 3, "alignment": "pose",
           "observe_poses": True, "geometry": True}
    threads = torch.get_num_threads()
    try:  # make_env sets a runner's thread count; this process keeps its own
        wrapped = make_env(env)
    finally:
        torch.set_num_threads(threads)
    obs, _ = wrapped.reset(seed=0)
    first = obs[wrapped.par_env.possible_agents[0]]
    assert first["peer_overlap"].shape == (5,) and first["dirt"].shape == (1,)
    assert 0.0 <= first["dirt"][0] <= 1.0
    try:
        doc = train(env, tmp_path / "rl", iterations=1, env_runners=1, fragment=4)
        assert doc["iterations"][0]["agent_steps"] == 6 * doc["iterations"][0]["env_steps"]
    finally:
        ray.shutdown()


def test_geometry_needs_poses(tiny_root):
    from main_env.errors import ConfigError
    from main_env.wrappers.rllib import make_env

    threads = torch.get_num_threads()
    try:
        with pytest.raises(ConfigError, match="observe_poses"):
            make_env({"data": str(tiny_root), "max_cycles": 3, "geometry": True})
    finally:
        torch.set_num_threads(threads)
