"""The simulator: determinism, class coverage, scene content, camera convention."""

from __future__ import annotations

import numpy as np
import pytest

from main_env.config import derive_rng
from main_env.data import schema
from main_env.data.correspond import unproject
from main_env.data.generate import preset_config, record_episode
from main_env.errors import ConfigError
from main_env.sim.city import City, CityConfig
from main_env.sim.render import CameraConfig, PosedScene, Renderer
from main_env.sim.swarm import SwarmConfig, camera_pose, fly


def test_same_seed_same_bytes_other_seed_differs():
    cfg = preset_config("tiny", steps=2)
    plan = cfg.plan()[0]
    a = record_episode(cfg, 5, plan)
    b = record_episode(cfg, 5, plan)
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].tobytes() == b[k].tobytes(), k
    c = record_episode(cfg, 6, plan)
    assert a["rgb/000000"].tobytes() != c["rgb/000000"].tobytes()


def test_every_required_class_is_recorded(tiny):
    seen = np.zeros(schema.NUM_CLASSES, np.int64)
    for ep in tiny:
        seen += np.asarray(ep.entry["class_pixels"])
    required = ["road", "sidewalk", "building", "car", "bus", "truck", "vegetation", "pole",
                "sky"]
    missing = [c for c in required if seen[schema.CLASS_ID[c]] == 0]
    assert not missing, f"classes never rendered: {missing}"
    # The manifest counts agree with the pixels actually stored.
    ep = tiny.episodes[0]
    counts = sum(np.bincount(ep.timestep(t)["semantic"].ravel(), minlength=schema.NUM_CLASSES)
                 for t in range(ep.num_steps))
    assert counts.tolist() == ep.entry["class_pixels"]


def test_city_has_lane_markings_and_distinct_buildings():
    city = City(CityConfig(blocks=(3, 3)), seed=1)
    p = city.config.pitch
    # Along the middle of an E-W street away from intersections: a dashed centre line.
    x = np.linspace(p * 0.3, p * 0.7, 400)
    xy = np.stack([x, np.full_like(x, p)], axis=1)
    labels, colors = city.ground_appearance(xy)
    assert np.all(labels == schema.ROAD)
    marking = colors[:, 0] > 180
    assert 0.2 < marking.mean() < 0.8  # dashed, not solid
    # No two buildings share their appearance parameters.
    params = np.round(np.stack(city.building_params), 6)
    assert len(np.unique(params, axis=0)) == len(params) > 10


def test_traffic_moves_between_frames():
    city = City(CityConfig(blocks=(3, 3)), seed=2)
    p0, p1 = city.dynamic_poses(0.0), city.dynamic_poses(0.5)
    moved = np.linalg.norm(p1[:, :3, 3] - p0[:, :3, 3], axis=1)
    vehicles = np.isin(city.dynamic_classes, [schema.CAR, schema.BUS, schema.TRUCK])
    assert vehicles.sum() > 5
    assert np.all(moved[vehicles] > 1.0)  # 2..10 m/s over 0.5 s
    assert np.all(np.abs(p0[:, 2, 3]) < 1e-9)  # vehicles stay on the ground


def test_depth_and_pose_put_ground_pixels_on_the_ground_plane():
    city = City(CityConfig(blocks=(3, 3)), seed=3)
    cam = CameraConfig()
    renderer = Renderer(cam)
    _, poses = fly(city.config.pitch, city.flight_grid(), 3, SwarmConfig(), derive_rng(0, 1))
    out = renderer.render(PosedScene(city, 0.0), poses[0, 0])
    pts = unproject(out["depth"], renderer.K, poses[0, 0]).reshape(128, 128, 3)
    ground = np.isin(out["semantic"], [schema.ROAD, schema.SIDEWALK]) & (
        out["instance"] == 1)
    assert ground.sum() > 500
    assert np.abs(pts[ground][:, 2]).max() < 1e-3
    # Buildings stand above the ground.
    b = out["semantic"] == schema.BUILDING
    assert b.any() and pts[b][:, 2].mean() > 1.0


def test_camera_convention_is_opencv_looking_down():
    pose = camera_pose(np.array([0.0, 0.0, 30.0]), yaw=0.3, pitch=np.radians(50))
    r = pose[:3, :3]
    assert np.allclose(r.T @ r, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0)
    forward, down = r[:, 2], r[:, 1]
    assert forward[2] < -0.7  # pitched down by 50 degrees
    assert down[2] < 0  # image rows go towards the ground


def test_drones_fly_above_the_buildings_and_overlap_varies(tiny):
    ep = tiny.episodes[0]
    z = ep.poses[:, :, 2, 3]
    city_cfg = preset_config("tiny").city
    assert z.min() > city_cfg.tower_height
    # Every drone's yaw changes over the episode at its own rate.
    fwd = ep.poses[:, :, :2, 2]
    heading = np.unwrap(np.arctan2(fwd[..., 1], fwd[..., 0]), axis=0)
    spread = np.abs(heading[-1] - heading[0])
    assert len(np.unique(np.round(spread, 3))) == ep.num_drones


@pytest.mark.parametrize("size", [(130, 128), (128, 0), (64, 66)])
def test_camera_size_must_be_a_multiple_of_the_stride(size):
    with pytest.raises(ConfigError, match="multiple of the grid stride"):
        CameraConfig(height=size[0], width=size[1])
