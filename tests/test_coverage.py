"""The coverage statistic (data/coverage.py, `main-env dataset coverage`) and the grid
formation a mapping swarm flies (sim/swarm.py)."""

from __future__ import annotations

import numpy as np
import pytest

from main_env.data.correspond import correspond
from main_env.data.coverage import rectangle_coverage, summary
from main_env.data.degrade import DegradationConfig, sample_rect
from main_env.errors import ConfigError
from main_env.sim.swarm import SwarmConfig, fly, grid_slots, grid_yaws


def test_the_statistic_is_what_the_correspondences_say(tiny):
    cov = rectangle_coverage(tiny, "test", rects=2, every=2)
    ep = next(e for e in tiny.episodes if e.split == "test")
    n, steps = ep.num_drones, len(range(0, ep.num_steps, 2))
    assert len(cov["best"]) == n * 2 * steps
    assert len(np.unique(cov["situation"])) == n * 2
    assert (cov["union"] >= cov["best"] - 1e-12).all()
    assert ((cov["best"] >= 0) & (cov["union"] <= 1)).all()
    # re-derived for drone 1's second rectangle at step 2, from the pixel masks' cell
    # centres and each peer's cell correspondence
    rng = np.random.default_rng([0, 0])
    rects = [[sample_rect(rng, tiny.height, tiny.width, DegradationConfig())
              for _ in range(2)] for _ in range(n)]
    rect = rects[1][1]
    ys, xs = np.arange(2, tiny.height, 4), np.arange(2, tiny.width, 4)
    inside = ((ys[:, None] >= rect.y0) & (ys[:, None] < rect.y1)
              & (xs[None] >= rect.x0) & (xs[None] < rect.x1))
    nm = (tiny.height // 4) * (tiny.width // 4)
    seen = np.stack([correspond(ep, (2, 1), (2, b)) != nm for b in range(n) if b != 1])
    row = np.flatnonzero((cov["drone"] == 1) & (cov["t"] == 2))[1]
    assert cov["best"][row] == pytest.approx(seen[:, inside].mean(1).max())
    assert cov["union"][row] == pytest.approx(seen[:, inside].any(0).mean())
    s = summary(cov)
    assert s["gain_mean"] == pytest.approx(100 * (cov["union"] - cov["best"]).mean())


def test_bad_requests_are_refused_by_name(tiny):
    with pytest.raises(ConfigError, match="no 'valid' episodes; it has"):
        rectangle_coverage(tiny, "valid")
    with pytest.raises(ConfigError, match="rects and every must be positive"):
        rectangle_coverage(tiny, "test", rects=0)


def test_a_grid_formation_holds_its_lattice_and_looks():
    cfg = SwarmConfig(formation="grid", grid_shape=(2, 3), spacing=30.0, looks="cross",
                      grid_yaw_deg=0.0, altitude=(35.0, 35.0), pitch_deg=(50.0, 50.0))
    slots = grid_slots(cfg)
    d = np.linalg.norm(slots[:, None] - slots[None], axis=-1)
    assert np.isclose(np.sort(d[0])[1], 30.0) and np.isclose(slots.mean(0), 0).all()
    yaws = np.degrees(grid_yaws(cfg, slots)) % 360
    assert np.allclose(yaws, [0, 90, 180, 270, 0, 90])
    _, poses = fly(52.0, ((1, 1), (4, 4)), 20, cfg, np.random.default_rng(0))
    pos = poses[:, :, :3, 3]
    # the lattice is kept (up to its 1 m drift) and the altitude is the drawn one
    rel = pos[:, :, :2] - pos[:, :, :2].mean(1, keepdims=True)
    assert np.abs(rel - slots[None]).max() < 2.5
    assert np.abs(pos[:, :, 2] - 35.0).max() <= 0.5 + 1e-9
    step = np.linalg.norm(np.diff(pos[:, :, :2].mean(1), axis=0), axis=1)
    assert np.allclose(step, cfg.speed * cfg.dt, atol=1.2)
    with pytest.raises(ConfigError, match="holds 6 drones; num_drones is 9"):
        SwarmConfig(formation="grid", num_drones=9)
    with pytest.raises(ConfigError, match="unknown looks"):
        SwarmConfig(looks="down")


def test_the_cli_prints_the_statistic(tiny_root, capsys):
    from main_env.cli import main as cli_main

    assert cli_main(["dataset", "coverage", str(tiny_root), "--rects", "1"]) == 0
    out = capsys.readouterr().out
    assert "union - best" in out and "situations" in out
    assert cli_main(["dataset", "coverage", str(tiny_root), "--rects", "1", "--json"]) == 0
    import json

    doc = json.loads(capsys.readouterr().out)
    # tiny: one test episode of six drones, one rectangle each
    assert doc["preset"] == "tiny" and doc["rects"] == 1 and doc["situations"] == 6
    assert doc["command"].startswith("main-env dataset coverage DATA --split test")


def test_the_mapping_presets_are_the_sweeps_measured_variants():
    import dataclasses
    import importlib.util
    from pathlib import Path

    from main_env.data.generate import PRESETS

    path = Path(__file__).resolve().parents[1] / "experiments" / "formation_sweep.py"
    spec = importlib.util.spec_from_file_location("formation_sweep", path)
    sweep = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sweep)
    variants = {name: swarm for name, _, swarm in sweep.VARIANTS}
    assert PRESETS["swarm-map-v1"].swarm == variants["grid-oblique45-35"]
    assert PRESETS["swarm-map9-v1"].swarm == variants["grid9-nadir45-28"]
    v1 = dataclasses.asdict(PRESETS["swarm-city-v1"])
    for name in ("swarm-map-v1", "swarm-map9-v1"):  # v1's cities, splits and cameras
        other = dataclasses.asdict(PRESETS[name])
        assert {k for k in v1 if v1[k] != other[k]} == {"preset", "swarm"}


def test_a_nine_drone_mapping_swarm_steps_registered(tmp_path):
    from main_env import swarm_perception_v0 as sp
    from main_env.data.generate import SWARM_MAP9, generate, preset_config

    root = generate(tmp_path / "nine", preset_config("tiny", swarm=SWARM_MAP9), seed=0,
                    workers=1, progress=False)
    env = sp.parallel_env(data=str(root), scenario="registered", split="test", max_cycles=2,
                          degradation_pool=1, pose_noise_pool=1)
    obs, _ = env.reset(seed=0)
    assert len(env.agents) == 9 and env.action_space(env.agents[0]).shape == (8,)
    _, rew, _, _, infos = env.step({a: np.ones(8, np.int64) for a in env.agents})
    assert len(rew) == 9 and all(i["delivered"].shape == (8,) for i in infos.values())
