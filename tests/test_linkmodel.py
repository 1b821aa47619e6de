"""Link models as plug-ins (env/linkmodel.py), the distance-dependent link, and a user's own
link model and scenario, from a script outside the package (examples/extending.py, the
"Extending main-env" page), run in the ParallelEnv, BatchedSwarm and the evaluation."""

from __future__ import annotations

import math
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from main_env import swarm_perception_v0 as sp
from main_env.env.batched import BatchedSwarm
from main_env.env.comm import LinkConfig
from main_env.env.linkmodel import DistanceLoss, GilbertElliott, IndependentLoss, Lossless
from main_env.env.scenarios import ScenarioOverrideWarning, scenario
from main_env.env.step import LinkState, StepRule, plan
from main_env.errors import ActionError, ConfigError

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "extending.py"
SHORT = f"{EXAMPLE}:SHORT_RANGE"
SMALL = {"num_drones": 3, "split": "test", "max_cycles": 3, "degradation_pool": 1,
         "pose_noise_pool": 1}


def test_distance_loss_is_the_log_distance_shadowing_formula():
    m = DistanceLoss()
    for d in (1.0, 30.0, 400.0, 1500.0):
        mean_rx = 20.0 - 40.05 - 20.0 * math.log10(d)
        want = 0.5 * math.erfc((mean_rx + 82.0) / (4.0 * math.sqrt(2.0)))
        assert math.isclose(float(m.loss(d)), want, rel_tol=1e-9, abs_tol=1e-300)
    for p in (0.01, 0.5, 0.9):
        assert math.isclose(float(m.loss(m.range_m(p))), p, rel_tol=1e-6)
    # at the sensitivity itself half the messages are lost: 20 - 40.05 + 82 dB of margin
    assert math.isclose(m.range_m(0.5), 10 ** (61.95 / 20), rel_tol=1e-6)


def test_a_distance_link_loses_by_each_pairs_distance():
    # drone 2 far away: its links are lost, the others' (1 m apart) arrive
    m = DistanceLoss()
    pos = np.array([[0.0, 0, 30], [1.0, 0, 30], [1e5, 0, 30]])
    granted = ~np.eye(3, dtype=bool)
    got, _ = m.deliver(granted, np.random.default_rng(0), None, pos)
    assert got[0, 1] and got[1, 0]
    assert not got[2].any() and not got[:, 2].any()


def test_the_link_models_draw_what_the_config_keys_drew():
    # drop_prob and gilbert_elliott resolve to their models, drawing as before
    granted = np.ones((4, 4), bool)
    assert isinstance(LinkConfig().model, Lossless) and not LinkConfig().lossy
    ind = LinkConfig(drop_prob=0.3).model
    assert ind == IndependentLoss(0.3)
    got, _ = ind.deliver(granted, np.random.default_rng(1), None, None)
    assert np.array_equal(got, np.random.default_rng(1).random((4, 4)) >= 0.3)
    ge = LinkConfig(gilbert_elliott=(0.1, 0.2, 0.0, 1.0)).model
    assert ge == GilbertElliott(0.1, 0.2, 0.0, 1.0)
    rng = np.random.default_rng(2)
    got, bad = ge.deliver(granted, rng, None, None)
    ref = np.random.default_rng(2)
    want_bad = ref.random((4, 4)) < 0.1 / 0.3
    assert np.array_equal(bad, want_bad) and np.array_equal(got, ~want_bad)


def test_a_bad_link_model_is_refused_naming_what_was_wrong():
    with pytest.raises(ConfigError, match="two loss models"):
        LinkConfig(drop_prob=0.1, link_model="distance")
    with pytest.raises(ConfigError, match="unknown link_model 'radio'"):
        LinkConfig(link_model="radio")
    with pytest.raises(ConfigError, match="must be a LinkModel"):
        LinkConfig(link_model=0.5)


def test_plan_refuses_a_position_model_without_positions():
    rule = StepRule(LinkConfig(link_model="distance"), 0, 0, None)
    req = np.zeros((1, 3, 3), bool)
    req[0, 0, 1] = True
    with pytest.raises(ActionError, match="positions"):
        plan(req, 10, rule, [LinkState(np.random.default_rng(0))])
    p = plan(req, 10, rule, [LinkState(np.random.default_rng(0))], np.zeros((1, 3, 3)))
    assert p.delivered[0, 0, 1]


def test_the_runtime_refuses_a_simulated_link_model(tiny_root):
    from main_env.deploy.scorer import Scorer

    with pytest.raises(ConfigError, match="link is real.*link_model"):
        Scorer({"data": str(tiny_root), "split": "test", "link_model": "distance"}, seed=0)


def _quiet(**kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ScenarioOverrideWarning)
        return sp.parallel_env(**kw)


def test_a_users_scenario_by_module_path_loses_exactly_the_pairs_out_of_range(tiny_root):
    s = scenario(SHORT)
    assert s.name == "short-range" and s.simulated_link
    assert scenario(SHORT) is s  # the file is imported once
    model = s.options["link_model"]
    env = _quiet(scenario=SHORT, data=str(tiny_root), **SMALL)
    env.reset(seed=0)
    lost = 0
    while env.agents:
        t = env.world.t
        d = np.linalg.norm(env.world.positions(t)[:, None] - env.world.positions(t)[None],
                           axis=-1)
        _, _, _, _, infos = env.step({a: np.ones(env.n - 1, np.int64) for a in env.agents})
        for i, a in enumerate(env.possible_agents):
            peers = env.peer_order(a)
            granted, delivered = infos[a]["granted"], infos[a]["delivered"]
            assert granted.all()  # no budget: every request is granted
            near = d[i, peers] <= model.range_m
            far = d[i, peers] >= model.range_m + model.edge_m
            assert delivered[near].all() and not delivered[far].any()
            lost += int((granted & ~delivered).sum())
    assert lost > 0  # some pairs of the tiny swarm fly apart beyond 15 m


def test_a_users_link_steps_alike_in_both_environments_live_and_tabled(tiny_root, tmp_path):
    from golden import batched_run, compare, parallel_run

    from main_env.env.outcomes import build_outcomes

    cfg = {"scenario": SHORT, "data": str(tiny_root), **SMALL}
    build_outcomes(tmp_path / "t", _quiet(**cfg), splits=("test",), progress=False)
    tabled = {**cfg, "outcomes": tmp_path / "t", "strict_outcomes": True}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ScenarioOverrideWarning)
        live = {"p": parallel_run(cfg), "b": batched_run(cfg)}
        table = {"p": parallel_run(tabled), "b": batched_run(tabled)}
    assert compare(live, table) == []
    venv = BatchedSwarm(copies=2, seed=0, **cfg)
    venv.reset()
    _, _, _, _, info = venv.step(np.ones((2, 3, 2), np.int64))
    assert info["granted"].all()


def test_the_extending_example_runs_everywhere(tiny_root, tmp_path):
    out = subprocess.run([sys.executable, str(EXAMPLE), "--data", str(tiny_root),
                          "--episodes", "1"], capture_output=True, text=True, timeout=900,
                         cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.splitlines()
    assert lines[0].startswith("ParallelEnv: ") and "out of range" in lines[0]
    assert any(x.startswith("ConfirmedPose: refused ") for x in lines)
    assert any(x.startswith("BatchedSwarm: ") for x in lines)
    assert [x.split(":")[0].strip() for x in lines[-2:]] == ["nocomm", "allcomm"]


def test_the_cli_evaluates_a_scenario_by_its_file(tiny_root, tmp_path):
    from main_env.cli import main as cli_main

    out = tmp_path / "eval"
    assert cli_main(["policy", "eval", "--scenario", SHORT, "--data", str(tiny_root),
                     "--policies", "nocomm,allcomm", "--episodes", "1", "--seeds", "1",
                     "--max-cycles", "2", "--num-drones", "3", "--out", str(out),
                     "--quiet"]) == 0
    assert (out / "results.json").exists()


def test_flight_plan_is_what_a_recording_holds(tiny):
    # experiments/link_distance.py measures distances from it without rendering
    from main_env.data.generate import flight_plan, preset_config

    cfg = preset_config("tiny")
    for planned in cfg.plan():
        times, poses = flight_plan(cfg, 0, planned)
        ep = next(e for e in tiny.episodes if e.name == planned["name"])
        assert np.array_equal(poses, ep.poses) and np.array_equal(times, ep.times)
