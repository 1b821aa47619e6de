"""Simulator speed: drone-frames per second for render + ground truth at 128x128, one core.

A drone-frame is one drone's rgb, z-depth, semantic labels and instance ids, with the
timestep's scene (moving objects posed, Embree BVH built) amortised over the six drones
that share it. Also reported: the whole recording path (frames plus compression and an
atomic shard write), which bounds dataset generation time, and the cost of one pair's
ground-truth correspondences.
"""

from __future__ import annotations

import tempfile
import time

from main_env.config import derive_rng
from main_env.data.correspond import cell_correspondence, episode_motion, pixel_correspondence
from main_env.data.generate import _city, _write_episode, generate, preset_config
from main_env.data.store import Dataset
from main_env.sim.render import PosedScene, Renderer
from main_env.sim.swarm import fly


def bench_render(steps: int = 20, preset: str = "swarm-city-v1") -> dict:
    cfg = preset_config(preset)
    city = _city(cfg, 0, 0)
    renderer = Renderer(cfg.camera, cfg.light)
    times, poses = fly(cfg.city.pitch, city.flight_grid(), steps, cfg.swarm, derive_rng(0, 2, 0))
    n = cfg.swarm.num_drones
    renderer.render(PosedScene(city, 0.0), poses[0, 0])  # warm up
    t0 = time.perf_counter()
    for t in range(steps):
        scene = PosedScene(city, float(times[t]))
        for d in range(n):
            renderer.render(scene, poses[t, d])
    dt = time.perf_counter() - t0
    return {"drone_frames": steps * n, "seconds": dt, "drone_frames_per_s": steps * n / dt,
            "triangles": int(len(city.faces)), "image": [cfg.camera.height, cfg.camera.width]}


def bench_record(steps: int = 16, preset: str = "swarm-city-v1") -> dict:
    cfg = preset_config(preset, steps=steps)
    plan = cfg.plan()[0]
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        entry = _write_episode(tmp, cfg, 0, plan)
        dt = time.perf_counter() - t0
    frames = steps * cfg.swarm.num_drones
    full = preset_config(preset)
    total = full.total_episodes * full.steps * full.swarm.num_drones
    return {"drone_frames": frames, "seconds": dt, "drone_frames_per_s": frames / dt,
            "shard_bytes_per_frame": entry["bytes"] / frames,
            "preset_drone_frames": total,
            "preset_minutes_on_2_cores_estimate": total / (frames / dt) / 2 / 60}


def bench_correspond(data_root: str, pairs: int = 30) -> dict:
    ds = Dataset(data_root)
    ep = ds.episodes[0]
    frames = [ep.frame(1, d) for d in range(ep.num_drones)]
    motion = episode_motion(ep, 1, 1)
    t0 = time.perf_counter()
    for k in range(pairs):
        a, b = frames[k % 6], frames[(k + 1 + k // 6) % 6]
        pix = pixel_correspondence(a, b, motion)
        cell_correspondence(pix, b.depth.shape, 4)
    dt = time.perf_counter() - t0
    return {"pairs": pairs, "ms_per_pair": 1000 * dt / pairs}


def run(quick: bool = False) -> dict:
    out = {"render": bench_render(steps=6 if quick else 20),
           "record": bench_record(steps=4 if quick else 16)}
    with tempfile.TemporaryDirectory() as tmp:
        generate(tmp + "/tiny", preset_config("tiny", steps=2), seed=0, progress=False)
        out["correspond"] = bench_correspond(tmp + "/tiny", pairs=12 if quick else 60)
    return out


if __name__ == "__main__":
    import json

    from benchmarks.machine import pin_to_one_core

    pin_to_one_core()
    print(json.dumps(run(), indent=2))


def summary(s: dict) -> list[str]:
    """Markdown table rows of this benchmark's figures."""
    return [
        f"| render + ground truth, 128x128, one core | "
        f"{s['render']['drone_frames_per_s']:.1f} drone-frames/s "
        f"({s['render']['triangles']} triangles) |",
        f"| record (render + compress + atomic write), one core | "
        f"{s['record']['drone_frames_per_s']:.1f} drone-frames/s, "
        f"{s['record']['shard_bytes_per_frame'] / 1e3:.1f} kB/frame |",
        f"| swarm-city-v1 generation estimate, 2 workers | "
        f"{s['record']['preset_minutes_on_2_cores_estimate']:.1f} min for "
        f"{s['record']['preset_drone_frames']} drone-frames |",
        f"| correspondences (pixel + cell), one pair | {s['correspond']['ms_per_pair']:.2f} ms |",
    ]
