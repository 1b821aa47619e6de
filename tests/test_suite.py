"""The learned suite policy (policies/suite.py): per-peer features without ground truth,
a permutation-equivariant recurrent net, and PPO from an outcome table end to end."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from main_env import swarm_perception_v0 as sp
from main_env.env.scenarios import ScenarioOverrideWarning
from main_env.errors import CheckpointError
from policies.base import policy_actions, reset_policy
from policies.registry import make_policy
from policies.suite import FEATURES, SuiteNet, train


def test_the_net_is_permutation_equivariant():
    torch.manual_seed(0)
    net = SuiteNet(width=16)
    x = torch.randn(3, 5, len(FEATURES))
    h = torch.randn(3, 5, 16)
    perm = torch.tensor([3, 0, 4, 1, 2])
    logits, value, h2 = net(x, h)
    pl, pv, ph = net(x[:, perm], h[:, perm])
    assert torch.allclose(pl, logits[:, perm], atol=1e-5)
    assert torch.allclose(pv, value, atol=1e-5) and torch.allclose(ph, h2[:, perm], atol=1e-5)


def test_suite_trains_from_a_table_and_flies(faulty_table, tmp_path):
    cfg = faulty_table
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ScenarioOverrideWarning)
        record = train([cfg], tmp_path / "suite", copies=2, minutes=0.05, log=lambda *_: 0)
        assert record["iterations"] >= 1 and record["agent_steps"] > 0
        env = sp.parallel_env(**cfg)
    obs, infos = env.reset(seed=0)
    policy = make_policy(f"suite:{tmp_path / 'suite'}")
    reset_policy(policy, env)
    while env.agents:
        acts = policy_actions(policy, obs, infos)
        assert all(a.shape == (env.n - 1,) and set(np.unique(a)) <= {0, 1}
                   for a in acts.values())
        obs, _, _, _, infos = env.step(acts)
    with pytest.raises(CheckpointError, match="no suite policy"):
        make_policy(f"suite:{tmp_path / 'nothing'}")


def test_the_shipped_suite_policy_flies_every_scenario_it_was_trained_on(make):
    from policies.registry import shipped

    policy = make_policy("ppo-suite")
    assert str(shipped("ppo-suite")) in policy.name
    trained = {c["scenario"] for c in policy.meta["configs"]}
    assert trained >= {"registered", "unseen-dirt", "bad-gps", "flaky-links", "faulty-peer"}
    env = make(scenario="faulty-peer", split="test", max_cycles=2)
    obs, infos = env.reset(seed=1)
    reset_policy(policy, env)
    while env.agents:
        obs, _, _, _, infos = env.step(policy_actions(policy, obs, infos))


def test_team_reward_reaches_the_runs_it_names(monkeypatch, tmp_path, capsys):
    import policies.suite as suite
    from main_env.cli import main

    seen = []

    def fake_train(configs, out, **kw):
        seen.append(configs)
        return {"iterations": 0, "agent_steps": 0, "seconds": 0.0}

    monkeypatch.setattr(suite, "train", fake_train)
    runs = ["--run", "contention=a", "--run", "registered=b", "--out", str(tmp_path)]
    for extra, want in (([], [False, False]), (["--team-reward"], [True, True]),
                        (["--team-reward", "contention"], [True, False])):
        assert main(["policy", "suite", *runs, *extra]) == 0
        assert [c.get("team_reward", False) for c in seen[-1]] == want
    assert main(["policy", "suite", *runs, "--team-reward", "bad-gps"]) == 2
    assert "--team-reward bad-gps: no --run of that scenario" in capsys.readouterr().err
