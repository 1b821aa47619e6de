"""The learned need map (models/needmap.py, learn/needmap.py): what a needed cell is, the
shipped estimator on board, its checks, and a training run end to end."""

from __future__ import annotations

import numpy as np
import pytest

from main_env.data.degrade import DegradationConfig, Rect, apply
from main_env.errors import CheckpointError, ConfigError
from main_env.learn import needmap as learn
from main_env.models.needmap import NEEDED_THRESHOLD, load_need_map, needed_cells


def test_a_needed_cell_is_one_the_degradation_changed():
    clean = np.full((16, 16, 3), 100, np.uint8)
    dirty = clean.copy()
    dirty[:4, :4] += int(NEEDED_THRESHOLD) + 1  # the first cell, past the threshold
    dirty[4:8, :4] += int(NEEDED_THRESHOLD) - 1  # the second, under it
    got = needed_cells(clean, dirty, 4)
    assert got.shape == (4, 4) and got[0, 0] and got.sum() == 1


def test_the_shipped_need_map_sees_a_blackout_and_refuses_another_size(tiny):
    nm = load_need_map()
    img = tiny.split("test")[0].timestep(0, ("rgb",))["rgb"][0]
    cfg = DegradationConfig(kind="blackout")
    dirty, mask = apply(img, Rect(32, 32, 96, 96), cfg, np.random.default_rng(0))
    need = nm(dirty, 4)
    truth = needed_cells(img, dirty, 4)
    assert need.shape == (32, 32) and need[truth].mean() > 0.9
    assert need[~mask[2::4, 2::4]].mean() < 0.1  # few false alarms outside
    with pytest.raises(ConfigError, match="trained on 128x128 images"):
        nm.probabilities(np.zeros((1, 64, 64, 3), np.uint8))
    with pytest.raises(ConfigError, match="cells of stride 4"):
        nm(dirty, 8)
    with pytest.raises(CheckpointError, match="no need map"):
        load_need_map("/nonexistent/needmap")


def test_the_environment_carries_the_drones_own_need_maps(make):
    with pytest.raises(ConfigError, match="need_map: the drones' dirty-cell estimate"):
        make(need_map="learned")
    env = make(alignment="pose", observe_poses=True, need_map="learned", split="test",
               max_cycles=2, degradation="blackout")
    obs, _ = env.reset(seed=0)
    assert env.observation_space("drone_0").contains(obs["drone_0"])
    world = env.world
    for d in range(env.n):
        record = world.sensor(world.frame_key(d, world.t), world.pose_draw)
        assert (obs[f"drone_{d}"]["need"] == record.need).all()
    (d,) = world.degraded
    assert obs[f"drone_{d}"]["need"].sum() > 0


def test_a_need_map_trains_and_measures(tiny_root, tmp_path):
    record = learn.train(str(tiny_root), str(tmp_path / "nm"), steps=3, batch=4,
                         per_episode=2, log=lambda *_: None)
    assert record["image_size"] == [128, 128] and 0 < record["threshold"] < 1
    got = learn.measure(str(tiny_root), str(tmp_path / "nm"), per_episode=2, per_kind=4)
    assert set(got["learned"]) >= {"noise", "blur", "fog", "blackout", "smudge"}
    assert got["noise_detector"]["noise"]["recall"] > 0.5  # the detector sees noise
