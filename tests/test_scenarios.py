"""Scenarios (env/scenarios.py): named configurations that build, step, refuse a keyword
that changes what they hide, and whose hidden variables behave as documented, from a
table as live."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from test_env import rollout, same

from main_env import swarm_perception_v0 as sp
from main_env.cli import main as cli_main
from main_env.env.outcomes import build_outcomes
from main_env.env.scenarios import SCENARIOS, ScenarioOverrideWarning, apply_scenario
from main_env.errors import ConfigError

SMALL = {"split": "test", "max_cycles": 2}


def _asking_everyone(env, episodes: int = 3) -> dict:
    """Every drone asks every peer for ``episodes`` episodes: what the link granted and
    delivered, which kinds of dirt were drawn, and the drones with a bad pose or broken
    messages, summed over the steps."""
    seen = {"asked": 0, "granted": 0, "delivered": 0, "most_granted": 0, "kinds": set(),
            "bad_pose": 0, "faulty": 0, "stale": 0, "steps": 0}
    for e in range(episodes):
        env.reset(seed=3 if e == 0 else None)
        w = env.world
        seen["kinds"] |= {w.pool_kind(d, v) for d, v in w.variant.items()}
        seen["bad_pose"] += len(w.bad_poses(w.pose_draw)) if w.registered else 0
        seen["faulty"] += len(w.faulty)
        while env.agents:
            t_send = env.t_send
            seen["stale"] += sum(w.carried(b, t_send) is not None and
                                 w.carried(b, t_send).t != t_send for b in range(env.n))
            _, _, _, _, infos = env.step({a: np.ones(env.n - 1, np.int64)
                                          for a in env.agents})
            granted = sum(int(i["granted"].sum()) for i in infos.values())
            seen["asked"] += sum(int(i["requested"].sum()) for i in infos.values())
            seen["granted"] += granted
            seen["most_granted"] = max(seen["most_granted"], granted)
            seen["delivered"] += sum(int(i["delivered"].sum()) for i in infos.values())
            seen["steps"] += 1
    return seen


#: What each scenario's hidden mechanism does to a swarm in which everyone asks everyone.
HIDDEN_ACTS = {
    "registered": lambda s: s["granted"] == s["asked"] == s["delivered"],
    "unseen-dirt": lambda s: len(s["kinds"]) >= 2,
    "bad-gps": lambda s: s["bad_pose"] >= 3,
    "contention": lambda s: s["most_granted"] == 2 and s["asked"] > 2 * s["steps"],
    "flaky-links": lambda s: s["granted"] == s["asked"] > s["delivered"],
    "faulty-peer": lambda s: s["faulty"] == 3 and s["stale"] > 0,
}


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_every_scenario_hides_what_it_says(make, name):
    env = make(scenario=name, split="test", max_cycles=4)
    seen = _asking_everyone(env)
    assert HIDDEN_ACTS[name](seen), (name, seen)


def test_every_scenario_has_a_check_of_what_it_hides():
    assert set(HIDDEN_ACTS) == set(SCENARIOS)


def test_the_default_environment_is_no_scenario(make):
    cfg = make().config
    assert cfg.scenario is None and cfg.alignment == "learned" and not cfg.observe_poses


def test_unknown_scenario_and_a_hidden_option_are_refused(make):
    with pytest.raises(ConfigError, match=r"unknown scenario 'dirt'.*unseen-dirt"):
        make(scenario="dirt")
    with pytest.raises(ConfigError, match="exists to hide degradation"):
        make(scenario="unseen-dirt", degradation="noise")
    with pytest.raises(ConfigError, match="exists to hide faulty_drones"):
        apply_scenario({"scenario": "faulty-peer", "faulty_drones": (2,)})


def test_a_keyword_replaces_another_option_and_says_so(make):
    with pytest.warns(ScenarioOverrideWarning, match=r"lambda_bytes=0\.0 replaces "
                      r"lambda_bytes=\S+ of scenario 'bad-gps' \(the keyword wins\)$"):
        env = make(scenario="bad-gps", lambda_bytes=0.0, **SMALL)
    assert env.config.lambda_bytes == 0.0 and env.config.bad_pose_drones == (1, 2)
    # the scenario's own value, as a results file writes it, is no override
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = apply_scenario({"scenario": "bad-gps", "pose_noise": "(0.2, 0.2)",
                              "bad_pose_noise": [3.0, 5.0]})
    assert got["pose_noise"] == (0.2, 0.2)


def test_unseen_dirt_draws_every_kind_and_its_keys_name_them(make):
    env = make(scenario="unseen-dirt", **SMALL)
    env.reset(seed=0)
    world = env.world
    kinds = {world.pool_kind(d, v) for d in range(env.n) for v in range(8)}
    assert kinds == set(SCENARIOS["unseen-dirt"].options["degradation"])
    (d,) = world.degraded
    key = world.frame_key(d, world.t)
    assert key.degradation == world.pool_kind(d, world.variant[d])


def test_bad_gps_draws_its_bad_drones_per_pose_draw(make):
    env = make(scenario="bad-gps", **SMALL)
    env.reset(seed=0)
    world = env.world
    seen = [world.bad_poses(draw) for draw in range(8)]
    assert all(1 <= len(b) <= 2 and all(3 <= v <= 5 for v in b.values()) for b in seen)
    assert len({tuple(sorted(b)) for b in seen}) > 1  # not always the same drones
    bad = seen[world.pose_draw]
    errors = [np.linalg.norm(world.pose_estimate(world.frame_key(d, world.t),
                                                 world.pose_draw)[:3, 3]
                             - world.episode.poses[world.t, d][:3, 3]) for d in range(env.n)]
    good = [e for d, e in enumerate(errors) if d not in bad]
    assert max(good) < 1.5 and min(errors[d] for d in bad) > max(good)


def test_a_stale_peer_sends_another_steps_features_behind_its_geometry(make):
    env = make(scenario="faulty-peer", **SMALL)
    env.reset(seed=1)
    world = env.world
    (b,) = world.faulty
    assert b not in world.degraded
    msgs = env.messages(world.t)[1]
    assert msgs[b].fault == "stale" and msgs[b].sender.t == world.t
    assert msgs[b].carried.t != world.t and msgs[b].carried.drone == b
    assert all(m.source is None and m.fault is None for d, m in enumerate(msgs) if d != b)


def test_scenario_tables_answer_as_the_live_steps(tiny, tmp_path):
    # a stale peer, a bad pose estimate and drawn kinds, in a table as live
    cfg = dict(scenario="faulty-peer", data=tiny, num_drones=3, split="test",
               max_cycles=2, random_start=False, degradation_pool=2, pose_noise_pool=2,
               bad_pose_drones=1, degradation=("blur", "smudge"), observe_feedback=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ScenarioOverrideWarning)
        build_outcomes(tmp_path / "t", sp.parallel_env(**cfg), splits=("test",),
                       progress=False, max_steps=2)
        live = sp.parallel_env(**cfg)
        table = sp.parallel_env(**cfg, outcomes=tmp_path / "t", strict_outcomes=True)
    assert same(rollout(live, seed=5, episodes=3), rollout(table, seed=5, episodes=3))


def test_a_table_built_without_observing_feedback_still_holds_it(tiny, tmp_path):
    # an environment that does not show feedback measures no confirmation; a table's
    # build measures it all the same, so the table answers as a live feedback step
    cfg = dict(scenario="faulty-peer", data=tiny, num_drones=3, split="test",
               max_cycles=2, random_start=False, degradation_pool=1, pose_noise_pool=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ScenarioOverrideWarning)
        blind = sp.parallel_env(**cfg, observe_feedback=False)
        assert not blind.perception.confirm
        build_outcomes(tmp_path / "t", blind, splits=("test",), progress=False,
                       max_steps=2)
        live = sp.parallel_env(**cfg)
        table = sp.parallel_env(**cfg, outcomes=tmp_path / "t", strict_outcomes=True)
    assert live.perception.confirm
    assert same(rollout(live, seed=3, episodes=2), rollout(table, seed=3, episodes=2))


def test_the_swarm_runtime_refuses_a_simulated_link(tiny_root):
    from main_env.deploy.scorer import Scorer

    with pytest.raises(ConfigError, match="scenario 'flaky-links' simulates its link"):
        Scorer({"scenario": "flaky-links", "data": str(tiny_root), "split": "test"}, seed=0)


def test_the_cli_lists_every_scenario(capsys):
    assert cli_main(["env", "scenarios"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in SCENARIOS)
    assert cli_main(["env", "scenarios", "--long"]) == 0
    assert "hides degradation" in capsys.readouterr().out


def test_feedback_is_what_the_drone_saw_of_its_replies(make):
    from main_env.env.feedback import FEEDBACK_FIELDS

    with pytest.raises(ConfigError, match="observe_feedback reports what a registered"):
        make(observe_feedback=True)
    env = make(scenario="faulty-peer", observe_feedback=True, **SMALL)
    obs, _ = env.reset(seed=2)
    assert env.observation_space("drone_0").contains(obs["drone_0"])
    first = obs["drone_0"]["feedback"]
    assert first.shape == (env.n - 1, len(FEEDBACK_FIELDS))
    assert (first[:, 4] == -1).all() and (np.delete(first, 4, 1) == 0).all()
    rng = np.random.default_rng(0)
    acts = {a: rng.integers(0, 2, env.n - 1) for a in env.agents}
    obs, _, _, _, infos = env.step(acts)
    for a in env.possible_agents:
        fb = obs[a]["feedback"]
        assert env.observation_space(a).contains(obs[a])
        assert (fb[:, 0] == acts[a]).all()
        assert (fb[:, 1] == infos[a]["delivered"]).all()
        got = fb[:, 1] == 1
        assert (fb[got, 2] > 0).all() and (fb[~got, 2:4] == 0).all()
        assert fb[:, 3].sum() <= 1 + 1e-6  # shares of the drone's own cells
        assert ((fb[got, 4] >= 0) & (fb[got, 4] <= 1)).all() and (fb[~got, 4] == -1).all()


def test_batched_feedback_is_the_parallel_envs(make):
    from main_env.env.batched import BatchedSwarm

    cfg = dict(make.keywords, scenario="bad-gps", observe_feedback=True, num_drones=3,
               **SMALL)
    venv = BatchedSwarm(2, 7, **cfg)
    envs = [sp.parallel_env(**cfg) for _ in range(2)]
    for k, e in enumerate(envs):
        e.reset(seed=7 + k)
    venv.reset()
    act = np.ones((2, 3, 2), np.int64)
    for _ in range(2):
        final = venv.step(act)[4]["final_obs"]  # before a copy's autoreset
        for k, e in enumerate(envs):
            got = e.step({a: act[k, i] for i, a in enumerate(e.possible_agents)})[0]
            want = np.stack([got[a]["feedback"] for a in e.possible_agents])
            assert np.array_equal(final["feedback"][k], want)
            assert (want[..., 0] == 1).all()


def test_allocation_rewards_are_the_steps_and_bestjoint_keeps_the_budget(make):
    from policies.base import policy_actions, reset_policy
    from policies.registry import make_policy

    env = make(scenario="contention", lambda_bytes=0.0, **SMALL)
    env.reset(seed=6)
    rng = np.random.default_rng(1)
    req = rng.random((3, env.n, env.n)) < 0.4
    req[:, np.arange(env.n), np.arange(env.n)] = False
    got = env.allocation_rewards(req)  # nothing changes: the step below sees the same link
    _, rewards, _, _, _ = env.step({a: np.delete(req[0, i], i).astype(np.int64)
                                    for i, a in enumerate(env.possible_agents)})
    assert np.allclose(got[0], [rewards[a] for a in env.possible_agents])
    obs, infos = env.reset(seed=6)
    best = make_policy("bestjoint", env)
    reset_policy(best, env)
    acts = policy_actions(best, obs, infos)
    assert sum(int(a.sum()) for a in acts.values()) <= 2
    with pytest.raises(ConfigError, match="swarm budget of replies"):
        make_policy("bestjoint", make(**SMALL))


def test_a_table_of_needing_askers_answers_policies_that_ask_only_when_dirty(tiny, tmp_path):
    from main_env.env.batched import BatchedSwarm
    from policies.base import policy_actions, reset_policy
    from policies.registry import make_policy

    cfg = dict(scenario="registered", data=tiny, num_drones=3, split="test", max_cycles=2,
               random_start=False, degradation_pool=1, pose_noise_pool=1,
               observe_feedback=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ScenarioOverrideWarning)
        full = build_outcomes(tmp_path / "all", sp.parallel_env(**cfg), splits=("test",),
                              progress=False, max_steps=2)
        part = build_outcomes(tmp_path / "needing", sp.parallel_env(**cfg),
                              splits=("test",), progress=False, max_steps=2,
                              askers="needing")
        assert part["outcomes"] < full["outcomes"]
        envs = [sp.parallel_env(**cfg), sp.parallel_env(**cfg, outcomes=tmp_path / "needing",
                                                        strict_outcomes=True)]
    logs = []
    for env in envs:
        policy, log = make_policy("guarded"), []
        for e in range(3):
            obs, infos = env.reset(seed=11 if e == 0 else None)
            reset_policy(policy, env)
            while env.agents:
                out = env.step(policy_actions(policy, obs, infos))
                obs, infos = out[0], out[4]
                log.append(out[1:])
        logs.append(log)
    assert same(logs[0], logs[1])
    # a drone that looks clean and asks is a miss: refused under strict_outcomes
    with pytest.raises(ConfigError, match="cannot answer"):
        for _ in range(3):
            envs[1].reset()
            envs[1].step({a: np.ones(2, np.int64) for a in envs[1].agents})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        venv = BatchedSwarm(2, 0, **dict(cfg, outcomes=tmp_path / "needing"))
        venv.reset()
        venv.step(np.ones((2, 3, 2), np.int64))  # runs live where the table lacks it
    assert venv.live_steps == 1


def test_contention_priority_keeps_the_rule_requests_of_the_two_highest(make):
    # experiments/contention_priority.py's centralised bound: the rule's requests, kept for
    # the two drones of highest priority, every other drone asking nobody
    import importlib.util
    from pathlib import Path

    from policies.base import policy_actions, reset_policy
    from policies.registry import make_policy

    path = Path(__file__).resolve().parents[1] / "experiments" / "contention_priority.py"
    spec = importlib.util.spec_from_file_location("contention_priority", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    env = make(scenario="contention", **SMALL)
    obs, infos = env.reset(seed=4)
    rule, top = make_policy(mod.RULE, env), mod.TopPriority(make_policy(mod.RULE, env),
                                                           "dirtshare", keep=1)
    reset_policy(rule, env, seed=4)
    reset_policy(top, env, seed=4)
    want, got = policy_actions(rule, obs, infos), policy_actions(top, obs, infos)
    asking = [a for a in got if got[a].any()]
    assert sum(want[a].any() for a in want) >= 2  # the bound has something to drop
    assert len(asking) == 1
    assert all(np.array_equal(got[a], want[a]) for a in asking)
