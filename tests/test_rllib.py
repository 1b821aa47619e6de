"""Ray RLlib trains the shared policy with two env runners in their own processes
(skipped unless the rllib extra is installed: CI runs without it, see pyproject.toml)."""

from __future__ import annotations

import json

import pytest

pytestmark = pytest.mark.rllib
ray = pytest.importorskip("ray")


def test_one_iteration_with_two_env_runners_then_resume(tiny_root, tmp_path):
    from main_env.policies.rllib import train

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
