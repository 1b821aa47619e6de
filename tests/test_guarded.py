"""The strongest hand-written rule (policies/guarded.py): it remembers what its replies
did, and is otherwise the geometric rule on the drone's own need map."""

from __future__ import annotations

import numpy as np
import pytest

from main_env.env.feedback import initial_feedback
from main_env.errors import ConfigError
from policies.base import policy_actions, reset_policy
from policies.registry import make_policy


@pytest.fixture
def scene(make):
    env = make(scenario="faulty-peer", observe_feedback=True, split="test", max_cycles=3)
    obs, infos = env.reset(seed=4)
    return env, obs, infos


def _dirty(env, obs):
    """A degraded agent's observation (the rule asks nobody while clean)."""
    (d,) = env.world.degraded
    return f"drone_{d}", obs[f"drone_{d}"]


def test_guarded_is_poseoverlap_until_its_replies_say_otherwise(scene):
    env, obs, infos = scene
    agent, o = _dirty(env, obs)
    rule, base = make_policy("guarded"), make_policy("poseoverlap")
    reset_policy(rule, env)
    reset_policy(base, env)
    first = rule.act(agent, o)
    assert (first == base.act(agent, o)).all()
    if not first.any():
        pytest.skip("the rule's first choice asks nobody in this situation")
    k = int(np.flatnonzero(first)[0])
    # the chosen peer's reply arrived but MAIN's features did not confirm it
    fb = initial_feedback((), env.n)
    fb[k, :5] = (1, 1, 1.0, 0.4, 0.1)
    again = rule.act(agent, dict(o, feedback=fb))
    assert again[k] == 0  # not asked again this episode
    reset_policy(rule, env)  # a new episode forgets
    assert (rule.act(agent, o) == first).all()


def test_guarded_backs_off_a_link_whose_replies_did_not_arrive(scene):
    env, obs, _ = scene
    agent, o = _dirty(env, obs)
    rule, base = make_policy("guarded:backoff=2"), make_policy("poseoverlap")
    reset_policy(rule, env)
    reset_policy(base, env)
    first = rule.act(agent, o)
    if not first.any():
        pytest.skip("the rule's first choice asks nobody in this situation")
    k = int(np.flatnonzero(first)[0])
    others = np.delete(base.shares(agent, o) > 0, k).any()
    lost = initial_feedback((), env.n)
    lost[k, 0] = 1  # asked, nothing arrived
    quiet = initial_feedback((), env.n)
    picks = [rule.act(agent, dict(o, feedback=fb))[k] for fb in (lost, quiet, quiet)]
    # skipped while it backs off (unless no other peer sees its dirt), then asked again
    assert picks == ([0, 0, 1] if others else [1, 1, 1])


def test_guarded_flies_a_scenario_and_its_options_are_checked(scene):
    env, obs, infos = scene
    rule = make_policy("guarded2:min_confirm=0.5,backoff=1,min_share=0.05")
    assert rule.k == 2 and rule.min_confirm == 0.5 and rule.backoff == 1
    reset_policy(rule, env)
    while env.agents:
        acts = policy_actions(rule, obs, infos)
        assert all(a.sum() <= 2 for a in acts.values())
        obs, _, _, _, infos = env.step(acts)
    for bad in ("guarded:confirm=0.3", "guarded:backoff=x"):
        with pytest.raises(ConfigError, match="guarded"):
            make_policy(bad)


def test_guarded_leaves_a_small_need_to_others(scene):
    env, obs, _ = scene
    agent, o = _dirty(env, obs)
    share = float((np.asarray(o["need"]) > 0.5).mean())
    assert 0 < share < 1
    below, above = (make_policy(f"guarded:min_dirt={v:.4f}")
                    for v in (share * 0.99, share))
    for rule in (below, above):
        reset_policy(rule, env)
    base = make_policy("guarded")
    reset_policy(base, env)
    assert (below.act(agent, o) == base.act(agent, o)).all()
    assert not above.act(agent, o).any()  # its dirty share is not over min_dirt
    with pytest.raises(ConfigError, match="min_dirt"):
        make_policy("guarded:min_dirt=1")


def test_a_policy_list_keeps_a_rules_options_together():
    from policies.registry import split_policies

    assert split_policies("nocomm,guarded:backoff=1,min_dirt=0.2,guarded2,suite:/x,"
                          "guarded:min_share=0.1") == [
        "nocomm", "guarded:backoff=1,min_dirt=0.2", "guarded2", "suite:/x",
        "guarded:min_share=0.1"]
    rule = make_policy(split_policies("guarded:backoff=1,min_dirt=0.2")[0])
    assert rule.backoff == 1 and rule.min_dirt == 0.2
