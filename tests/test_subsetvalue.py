"""The subsetvalue policy (policies/subsetvalue.py): every request subset's hindsight
value regressed from an outcome table, a permutation-equivariant recurrent net, and a
policy that asks the subset of highest predicted value."""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest
import torch

from main_env import swarm_perception_v0 as sp
from main_env.env.scenarios import ScenarioOverrideWarning
from main_env.errors import CheckpointError, ConfigError
from policies.base import GroundTruth, policy_actions, reset_policy
from policies.registry import make_policy
from policies.subsetvalue import SubsetValueNet, subset_masks
from policies.subsetvalue_training import collect, train
from policies.suite import FEATURES


def test_subset_masks_list_every_subset_once_empty_first():
    m = subset_masks(5)
    assert m.shape == (32, 5) and not m[0].any()
    assert len({tuple(r) for r in m}) == 32
    assert list(m.sum(1)) == sorted(m.sum(1))
    assert subset_masks(5, max_links=2).shape == (1 + 5 + 10, 5)


def test_the_net_is_permutation_equivariant_and_values_asking_nobody_at_zero():
    torch.manual_seed(0)
    net = SubsetValueNet(width=16)
    masks = torch.from_numpy(subset_masks(5))
    x, h = torch.randn(3, 5, len(FEATURES)), torch.randn(3, 5, 16)
    perm = torch.tensor([3, 0, 4, 1, 2])
    v, h2 = net(x, h, masks)
    pv, ph = net(x[:, perm], h[:, perm], masks)
    assert torch.all(v[:, 0] == 0)
    # a subset of the permuted peers has the same members as its image in the old order
    rows = {tuple(r): s for s, r in enumerate(masks.tolist())}
    old = torch.zeros_like(masks)
    old[:, perm] = masks
    moved = [rows[tuple(r)] for r in old.tolist()]
    assert torch.allclose(pv, v[:, moved], atol=1e-5)
    assert torch.allclose(ph, h2[:, perm], atol=1e-5)


def test_labels_are_the_hindsight_rewards_of_each_subset(faulty_table):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ScenarioOverrideWarning)
        env = sp.parallel_env(**faulty_table)
    got = collect(env, make_policy("guarded2", env), range(1), 1, explore=0.0, seed=0)
    need = got["need"]
    assert got["x"].shape[:2] == need.shape and got["y"].shape[2] == 4
    assert need.any()
    # replay the same episode and read the same step's subset rewards independently
    obs, infos = env.reset(seed=0)
    rule = make_policy("guarded2", env)
    reset_policy(rule, env, seed=0)
    truth = GroundTruth(env)
    subsets = [c for k in range(3) for c in itertools.combinations(range(2), k)]
    for t in range(env.config.max_cycles):
        agents = [a for i, a in enumerate(env.possible_agents) if need[i, t]]
        # no budget here: a drone's reward depends only on what it receives
        rewards = truth.subset_rewards(agents, subsets) if agents else {}
        for a in agents:
            i = env.possible_agents.index(a)
            np.testing.assert_allclose(got["y"][i, t], 100 * (rewards[a] - rewards[a][0]),
                                       atol=1e-4)
        obs, _, _, _, infos = env.step(policy_actions(rule, obs, infos))


def test_subsetvalue_trains_from_a_table_and_flies(faulty_table, tmp_path, capsys):
    from main_env.cli import main

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ScenarioOverrideWarning)
        record = train([faulty_table], tmp_path / "sv", seeds=2, episodes=2, rounds=2,
                       epochs=2, log=lambda *_: 0)
        env = sp.parallel_env(**faulty_table)
    assert record["rounds"] == 2 and record["needing_steps"] > 0
    policy = make_policy(f"subsetvalue:{tmp_path / 'sv'}")
    obs, infos = env.reset(seed=0)
    reset_policy(policy, env)
    while env.agents:
        acts = policy_actions(policy, obs, infos)
        assert all(a.shape == (env.n - 1,) and set(np.unique(a)) <= {0, 1}
                   for a in acts.values())
        obs, _, _, _, infos = env.step(acts)
    with pytest.raises(CheckpointError, match="no subsetvalue policy"):
        make_policy(f"subsetvalue:{tmp_path / 'nothing'}")
    (tmp_path / "sv" / "subsetvalue.safetensors").write_bytes(b"garbage")
    with pytest.raises(CheckpointError):
        make_policy(f"subsetvalue:{tmp_path / 'sv'}")
    with pytest.raises(ConfigError, match="outcome tables"):
        train([{k: v for k, v in faulty_table.items() if k != "outcomes"}], tmp_path / "x")
    assert main(["policy", "subsetvalue", "--run", "faulty-peer", "--out",
                 str(tmp_path / "y")]) == 2
    assert "expected SCENARIO=TABLE" in capsys.readouterr().err
