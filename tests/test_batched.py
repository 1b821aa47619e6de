"""The batched step (env/batched.py) and the vectorised link rule it uses."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from main_env import swarm_perception_v0 as sp
from main_env.env.batched import BatchedSwarm
from main_env.env.comm import LinkConfig, grant
from main_env.env.outcomes import build_outcomes
from main_env.errors import ActionError

CFG = {"num_drones": 3, "degradation_pool": 2, "split": "test", "max_cycles": 3,
       "latency_steps": 1}


def grant_one_at_a_time(requests, message_bytes, link, budgets=None, key_message_bytes=0,
                        order=None):
    """The budget rule as documented in env/comm.py, one message at a time."""
    n = requests.shape[0]
    granted = np.zeros_like(requests, dtype=bool)
    budget = budgets if budgets is not None else link.bandwidth_budget
    per_agent = np.broadcast_to(np.inf if budget is None else
                                np.asarray(budget, float) - (n - 1) * key_message_bytes, (n,))
    swarm_left = (np.inf if link.swarm_budget is None
                  else float(link.swarm_budget) - n * (n - 1) * key_message_bytes)
    replies_left = np.inf if link.swarm_replies is None else link.swarm_replies
    for a in (range(n) if order is None else order):
        left = per_agent[a]
        for b in range(n):
            if b != a and requests[a, b] and message_bytes <= left:
                if message_bytes <= swarm_left and replies_left >= 1:
                    granted[a, b] = True
                    swarm_left -= message_bytes
                    replies_left -= 1
                left -= message_bytes  # within the agent's own budget, granted or not
    return granted


@settings(max_examples=300, deadline=None)
@given(n=st.integers(2, 6), seed=st.integers(0, 2**31), mb=st.integers(1, 5000),
       kb=st.integers(0, 100), budget=st.one_of(st.none(), st.floats(0, 40000)),
       swarm=st.one_of(st.none(), st.floats(0, 120000)), per_agent=st.booleans(),
       replies=st.one_of(st.none(), st.integers(0, 8)), shuffled=st.booleans())
def test_grant_is_the_rule_one_message_at_a_time(n, seed, mb, kb, budget, swarm, per_agent,
                                                 replies, shuffled):
    rng = np.random.default_rng(seed)
    req = rng.random((4, n, n)) < 0.6
    link = LinkConfig(bandwidth_budget=budget, swarm_budget=swarm, swarm_replies=replies)
    budgets = rng.uniform(0, 30000, n) if per_agent else None
    order = np.stack([rng.permutation(n) for _ in range(4)]) if shuffled else None
    got = grant(req, mb, link, budgets=budgets, key_message_bytes=kb, order=order)
    for k in range(4):
        o = None if order is None else order[k]
        want = grant_one_at_a_time(req[k], mb, link, budgets, kb, o)
        assert np.array_equal(got[k], want)
        assert np.array_equal(grant(req[k], mb, link, budgets=budgets,
                                    key_message_bytes=kb, order=o), want)


@pytest.fixture(scope="module")
def table(tiny, tmp_path_factory):
    root = tmp_path_factory.mktemp("batched") / "table"
    build_outcomes(root, sp.parallel_env(data=tiny, **CFG), splits=("test",), progress=False)
    return root


def parallel_copies(tiny, cfg, copies, seed, actions):
    """What ``copies`` ParallelEnvs give for the same actions: copy k reset with seed + k,
    later episodes without a seed. Returns the first (obs, reset infos), then per step
    (rewards, infos, obs, each copy's latest reset infos, privileged records) as
    arrays."""
    envs = [sp.parallel_env(data=tiny, **cfg) for _ in range(copies)]
    first = [e.reset(seed=seed + k) for k, e in enumerate(envs)]
    started = [[i[a] for a in e.possible_agents] for e, (_, i) in zip(envs, first, strict=True)]
    log = [(stack_obs(envs, [o for o, _ in first]), started)]
    for act in actions:
        rewards, infos, obs, truths = [], [], [], []
        started = list(started)
        for k, e in enumerate(envs):
            if e.config.single_request:
                step = {a: int(act[k, i]) for i, a in enumerate(e.possible_agents)}
            else:
                step = {a: act[k, i] for i, a in enumerate(e.possible_agents)}
            o, r, _, trunc, info = e.step(step)
            rewards.append([r[a] for a in e.possible_agents])
            infos.append([info[a] for a in e.possible_agents])
            truths.append([e.privileged(a) for a in e.possible_agents])
            if not e.agents:
                o, fresh = e.reset()
                started[k] = [fresh[a] for a in e.possible_agents]
            obs.append(o)
        log.append((np.array(rewards), infos, stack_obs(envs, obs), started, truths))
    return log


def stack_obs(envs, obs):
    return {k: np.stack([np.stack([o[a][k] for a in e.possible_agents])
                         for e, o in zip(envs, obs, strict=True)]) for k in obs[0]["drone_0"]}


def same_obs(a, b):
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def check_step(want, got, venv, copies, n):
    rewards, infos, obs, started, truths = want
    got_obs, got_rew, _, _, got_info = got
    assert np.array_equal(got_rew, rewards)
    assert same_obs(got_obs, obs)
    check_infos(infos, got_info, copies, n)
    check_infos(started, venv.reset_infos, copies, n)  # autoreset copies' fresh infos
    check_infos(truths, venv.privileged, copies, n, extra=())


def check_infos(infos, got_info, copies, n, extra=("done", "final_obs")):
    """Per-agent ParallelEnv infos [copy][agent] against BatchedSwarm's arrays: the same
    fields, values, dtypes and Python types."""
    assert set(got_info) - set(extra) == set(infos[0][0])
    for k in range(copies):
        for i in range(n):
            info = infos[k][i]
            for key, value in info.items():
                mine = got_info[key][k, i]
                if isinstance(value, np.ndarray):
                    assert mine.dtype == value.dtype, key
                    assert np.array_equal(mine, value, equal_nan=True), key
                else:
                    assert type(mine.item()) is type(value), key
                    assert mine == value or (np.isnan(mine) and np.isnan(value)), key


@pytest.mark.parametrize("extra", [
    {},
    {"bandwidth_budget": 3 * 10**5, "drop_prob": 0.3, "lambda_bytes": 0.05},
    {"single_request": True, "team_reward": True, "swarm_budget": 10**6},
])
def test_batched_steps_are_the_parallel_envs_steps(tiny, table, extra):
    cfg = dict(CFG, **extra)
    copies, n, steps = 3, 3, 7  # two episodes and a bit: autoreset is crossed
    rng = np.random.default_rng(0)
    if cfg.get("single_request"):
        actions = rng.integers(0, n, (steps, copies, n))
    else:
        actions = rng.integers(0, 2, (steps, copies, n, n - 1))
    want = parallel_copies(tiny, cfg, copies, 11, actions)
    for outcomes in (str(table), None):
        venv = BatchedSwarm(copies, seed=11, data=tiny, **cfg, outcomes=outcomes)
        assert same_obs(venv.reset(), want[0][0])
        check_infos(want[0][1], venv.reset_infos, copies, n)
        for s, act in enumerate(actions):
            out = venv.step(act)
            check_step(want[s + 1], out, venv, copies, n)
            assert out[4]["done"].tolist() == [(s + 1) % 3 == 0] * copies
        if outcomes is None:
            assert venv.lookups == 0 and venv.live_steps == steps
        else:
            assert venv.live_steps == 0 and venv.lookups == steps
            assert venv.envs[0].perception.counts["decoded"] == 0


def test_batched_actions_are_checked(tiny, table):
    venv = BatchedSwarm(2, seed=0, data=tiny, **CFG, outcomes=str(table))
    with pytest.raises(ActionError, match="reset"):
        venv.step(np.zeros((2, 3, 2), int))
    venv.reset()
    with pytest.raises(ActionError, match=r"shape \(2, 3, 2\)"):
        venv.step(np.zeros((2, 3), int))
    with pytest.raises(ActionError, match="0 or 1"):
        venv.step(np.full((2, 3, 2), 2))
    with pytest.raises(ActionError, match="integer"):
        venv.step(np.zeros((2, 3, 2)))


def test_batched_copies_say_when_the_table_cannot_answer(tiny, table):
    from main_env.env.outcomes import OutcomeMissWarning
    from main_env.errors import ConfigError

    cfg = dict(CFG, split="train")  # the table holds only the test episode
    venv = BatchedSwarm(2, seed=0, data=tiny, **cfg, outcomes=str(table))
    with pytest.warns(OutcomeMissWarning, match=r"not in it.*live MAIN") as said:
        venv.reset()
        venv.step(np.ones((2, 3, 2), int))
        venv.step(np.ones((2, 3, 2), int))
    assert len([w for w in said if w.category is OutcomeMissWarning]) == 1
    strict = BatchedSwarm(2, seed=0, data=tiny, **cfg, outcomes=str(table),
                          strict_outcomes=True)
    with pytest.raises(ConfigError, match="strict_outcomes=True makes that an error"):
        strict.reset()
        strict.step(np.ones((2, 3, 2), int))
