"""Outcome tables (env/outcomes.py): a step that looks its scores up is the live step."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from test_env import rollout, same

from main_env import swarm_perception_v0 as sp
from main_env.env.outcomes import OutcomeMissWarning, build_outcomes
from main_env.errors import ConfigError, DatasetError

# Latency and a broken drone make the table hold two lags and faulty messages; the reward's
# own settings (budgets, drops, bytes, team) are applied on top of the looked-up scores.
TABLE_CFG = {"num_drones": 3, "degradation_pool": 2, "split": "test", "latency_steps": 1,
             "faulty_drones": (2,), "max_cycles": 4}


@pytest.fixture(scope="module")
def table(tiny, tmp_path_factory):
    root = tmp_path_factory.mktemp("outcomes") / "table"
    env = sp.parallel_env(data=tiny, **TABLE_CFG)  # the shipped MAIN: scores that vary
    counts = build_outcomes(root, env, splits=("test",), progress=False)
    return root, counts


def test_table_counts_every_outcome_and_resumes(tiny, table):
    root, counts = table
    steps = sp.parallel_env(data=tiny, **TABLE_CFG).episodes[0].num_steps
    # per step: 2 lags (one before the recording at t = 0) x 6 configurations (3 drones x
    # 2 variants) x 3 receivers x 4 delivered subsets
    assert counts["outcomes"] == (2 * steps - 1) * 6 * 3 * 4
    assert 0 < counts["segmentations"] < counts["outcomes"]  # shared jobs computed once
    again = build_outcomes(root, sp.parallel_env(data=tiny, **TABLE_CFG), splits=("test",),
                           progress=False)
    assert again["episodes_skipped"] == 1 and again["episodes_written"] == 0


@pytest.mark.parametrize("extra", [
    {},
    {"bandwidth_budget": 3 * 10**5, "drop_prob": 0.3, "lambda_bytes": 0.05},
    {"team_reward": True, "reward": "iou", "reward_region": "frame", "random_start": False},
    {"single_request": True, "swarm_budget": 10**6},
])
def test_table_steps_are_the_live_steps(tiny, table, extra):
    root, _ = table
    live = sp.parallel_env(data=tiny, **TABLE_CFG, **extra)
    looked = sp.parallel_env(data=tiny, **TABLE_CFG, **extra, outcomes=str(root))
    a = rollout(live, seed=5, episodes=3)
    b = rollout(looked, seed=5, episodes=3)
    assert same(a, b)
    assert live.perception.counts["decoded"] > 0
    assert looked.perception.counts["decoded"] == 0 and looked.outcomes.misses == 0
    assert looked.perception.counts["encoded"] == 0  # the observation keys too
    assert looked.outcomes.hits > 0
    rewards = [r for entry in a if entry[0] != "reset" for r in entry[1].values()]
    assert len(set(rewards)) > 3  # the comparison is over scores that vary
    # subset_rewards (BestSubset's search) reads the table too
    live.reset(seed=1)
    looked.reset(seed=1)
    subsets = [(), (0,), (1,), (0, 1)]
    want, got = live.subset_rewards(live.agents, subsets), looked.subset_rewards(
        looked.agents, subsets)
    assert all(np.array_equal(want[k], got[k]) for k in want)


def test_what_the_table_lacks_runs_live_is_counted_and_said_once(tiny, table):
    root, _ = table
    cfg = dict(TABLE_CFG, split="train")  # the table holds only the test episode
    live = sp.parallel_env(data=tiny, **cfg)
    looked = sp.parallel_env(data=tiny, **cfg, outcomes=str(root))
    with pytest.warns(OutcomeMissWarning, match=r"episode \S+ \(split 'train'\) is not in "
                                                r"it.*live MAIN") as said:
        assert same(rollout(live, seed=2, episodes=1), rollout(looked, seed=2, episodes=1))
    assert len([w for w in said if w.category is OutcomeMissWarning]) == 1
    assert looked.outcomes.hits == 0 and looked.outcomes.misses > 0
    # strict: the first step the table cannot answer (here the reset's keys) is an error
    strict = sp.parallel_env(data=tiny, **cfg, outcomes=str(root), strict_outcomes=True)
    with pytest.raises(ConfigError, match="is not in it.*strict_outcomes=True"):
        strict.reset(seed=2)
    with pytest.raises(ConfigError, match="give outcomes=TABLE"):
        sp.parallel_env(data=tiny, strict_outcomes=True)
    clone = pickle.loads(pickle.dumps(sp.parallel_env(data=tiny, **TABLE_CFG,
                                                      outcomes=str(root))))
    assert same(rollout(clone, seed=5, episodes=1), rollout(
        sp.parallel_env(data=tiny, **TABLE_CFG), seed=5, episodes=1))


def test_an_unknown_split_or_an_empty_table_is_refused_before_a_write(tiny, tmp_path):
    from main_env.env.precompute import precompute

    env = sp.parallel_env(data=tiny, **TABLE_CFG)
    for build in (build_outcomes, precompute):
        with pytest.raises(DatasetError, match=r"no split 'tset'.*\['test', 'train', "
                                               r"'val'\] \(or 'all'\)"):
            build(tmp_path / "t", env, splits=("tset",), progress=False)
        assert not (tmp_path / "t").exists()
    names = [e.name for e in tiny.episodes]
    assert [e.name for e in tiny.splits(("all",))] == names
    assert [e.name for e in tiny.splits(None)] == names
    assert [e.name for e in tiny.splits(("test", "train", "test"))] == [
        e.name for e in tiny.episodes if e.split in ("train", "test")]


@pytest.mark.slow  # (kept out of the quick suite)
def test_a_table_of_first_steps_answers_short_windows_and_training_refuses_more(
        tiny, tmp_path):
    from policies.train import check_covered

    root = tmp_path / "first"
    env = sp.parallel_env(data=tiny, **TABLE_CFG)
    counts = build_outcomes(root, env, splits=("test",), progress=False, max_steps=2)
    assert counts["outcomes"] == (2 * 2 - 1) * 6 * 3 * 4  # two steps, the first one lag
    short = dict(TABLE_CFG, max_cycles=2, random_start=False)
    looked = sp.parallel_env(data=tiny, **short, outcomes=str(root))
    assert same(rollout(sp.parallel_env(data=tiny, **short), seed=3, episodes=2),
                rollout(looked, seed=3, episodes=2))
    assert looked.outcomes.misses == 0 and looked.outcomes.hits > 0
    check_covered(looked, "the test split")  # every step it can take is looked up
    name = looked.world.episodes[0].name
    steps = looked.world.episodes[0].num_steps
    # a longer window, or a short one that may start anywhere in the recording
    for wider, reach in (({"max_cycles": 3, "random_start": False}, 3),
                         ({"max_cycles": 2}, steps)):
        env = sp.parallel_env(data=tiny, **dict(TABLE_CFG, **wider), outcomes=str(root))
        assert env.outcomes.uncovered(env) == [
            f"{name} (holds 2 of the {reach} steps its windows reach)"]
        with pytest.raises(ConfigError, match=r"cannot answer every step of the test split.*"
                                              r"max_cycles <= its steps"):
            check_covered(env, "the test split")
    again = build_outcomes(root, sp.parallel_env(data=tiny, **TABLE_CFG), splits=("test",),
                           progress=False, max_steps=1)
    assert again["episodes_skipped"] == 1  # it holds more than asked
    whole = build_outcomes(root, sp.parallel_env(data=tiny, **TABLE_CFG), splits=("test",),
                           progress=False)
    assert whole["episodes_written"] == 1  # rebuilt whole
    env = sp.parallel_env(data=tiny, **TABLE_CFG, outcomes=str(root))
    assert env.outcomes.uncovered(env) == []
    with pytest.raises(ConfigError, match="max_steps must be a positive integer"):
        build_outcomes(tmp_path / "t", env, progress=False, max_steps=0)


def test_a_table_for_another_config_or_a_damaged_one_is_refused(tiny, table, tmp_path):
    root, _ = table
    with pytest.raises(ConfigError,
                       match=r"other codec \(stored 'fp32', wanted 'fp16'\)"):
        sp.parallel_env(data=tiny, **TABLE_CFG, codec="fp16", outcomes=str(root))
    with pytest.raises(ConfigError,
                       match=r"other latency_steps \(stored \d, wanted \d\)"):
        sp.parallel_env(data=tiny, **dict(TABLE_CFG, latency_steps=0), outcomes=str(root))
    with pytest.raises(ConfigError, match="not an outcome table"):
        sp.parallel_env(data=tiny, **TABLE_CFG, outcomes=str(tmp_path))
    with pytest.raises(ConfigError, match="probability"):
        sp.parallel_env(data=tiny, **dict(TABLE_CFG, degraded_agents=0.5), outcomes=str(root))
    with pytest.raises(ConfigError, match="drift"):
        build_outcomes(tmp_path / "t", sp.parallel_env(data=tiny, **TABLE_CFG,
                                                       degradation_drift=1.0),
                       progress=False)
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="refusing"):
        build_outcomes(tmp_path / "foreign", sp.parallel_env(data=tiny, **TABLE_CFG),
                       progress=False)
    assert (tmp_path / "foreign" / "notes.txt").read_text() == "mine"
    # a truncated array is named with the digest it should have
    copy = tmp_path / "copy"
    copy.mkdir()
    for f in root.iterdir():
        copy.joinpath(f.name).write_bytes(f.read_bytes())
    scores = next(copy.glob("*.scores.npy"))
    scores.write_bytes(scores.read_bytes()[:-64])
    env = sp.parallel_env(data=tiny, **TABLE_CFG, outcomes=str(copy))
    with pytest.raises(DatasetError, match=rf"{scores.name}.*sha256 [0-9a-f]{{64}}"):
        env.reset(seed=0)
        env.step({a: env.action_space(a).sample() for a in env.agents})


def test_a_jobs_scores_do_not_depend_on_its_batch(tiny):
    # Caches, alignment stores and outcome tables hold one result per job: MAIN runs at
    # fixed batch sizes, so a job scored alone equals the same job scored among others
    # (with batches of varying size, some of these jobs' alignments moved).
    from main_env.env.outcomes import _episode_jobs, configurations

    cfg = dict(TABLE_CFG, faulty_drones=())
    env = sp.parallel_env(data=tiny, **cfg)
    env.world.use_episode(env.episodes[0])
    jobs = [j for j in _episode_jobs(env, 4, configurations(env))[0] if len(j.messages) == 2]
    together = env.score_jobs(jobs)
    alone = sp.parallel_env(data=tiny, **cfg, model=env.model)
    alone.world.use_episode(env.episodes[0])
    for job, want in zip(jobs, together, strict=True):
        alone.perception.cache.clear()  # (each job is new to the score cache)
        assert np.array_equal(alone.score_jobs([job])[0], want), job
