"""Recording the swarm-city dataset: presets, the generator config, and resumable writing.

Each episode is a pure function of (generator config, seed, episode index), so episodes
can be written in any order, by any number of worker processes, and an interrupted run
resumes by writing only the episodes the manifest does not yet hold.
"""

from __future__ import annotations

import dataclasses
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from main_env import __version__
from main_env.config import config_to_dict, derive_rng
from main_env.data.schema import NUM_CLASSES, SCHEMA_VERSION, class_table_json
from main_env.data.store import FORMAT_NAME, MANIFEST, read_manifest, shard_bytes, timestep_member
from main_env.errors import ConfigError, DatasetError
from main_env.files import atomic_write_bytes, atomic_write_json, sha256_file
from main_env.sim.city import City, CityConfig, flight_grid
from main_env.sim.render import CameraConfig, LightConfig, PosedScene, Renderer
from main_env.sim.swarm import SwarmConfig, fly

#: Bumped whenever the generator's output for a given config and seed changes.
GENERATOR_VERSION = 1
SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class GeneratorConfig:
    """Everything that determines a dataset's content (together with the seed).

    ``episodes`` and ``cities`` give, per split, the number of episodes and of distinct
    city layouts; city layouts are never shared between splits, so val and test episodes
    fly over cities the training set has not seen.
    """

    preset: str = "swarm-city-v1"
    steps: int = 64
    episodes: tuple[int, int, int] = (32, 4, 4)
    cities: tuple[int, int, int] = (6, 2, 2)
    city: CityConfig = field(default_factory=CityConfig)
    swarm: SwarmConfig = field(default_factory=SwarmConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    light: LightConfig = field(default_factory=LightConfig)

    def __post_init__(self) -> None:
        if self.steps < 2:
            raise ConfigError(f"steps must be at least 2, got {self.steps}")
        if len(self.episodes) != 3 or len(self.cities) != 3:
            raise ConfigError("episodes and cities need one count per split (train, val, test)")
        for split, n, c in zip(SPLITS, self.episodes, self.cities, strict=True):
            if n < 0 or (n > 0 and c < 1):
                raise ConfigError(f"split {split!r}: {n} episodes need at least one city")

    @property
    def total_episodes(self) -> int:
        return int(sum(self.episodes))

    def plan(self) -> list[dict]:
        """The episodes this config records: name, split, city index and city seed key."""
        out = []
        index = 0
        for s, (split, n, c) in enumerate(zip(SPLITS, self.episodes, self.cities, strict=True)):
            for k in range(n):
                out.append({"index": index, "name": f"episode_{index:04d}", "split": split,
                            "city": s * 1000 + k % c})
                index += 1
        return out


_SMALL_CITY = CityConfig(blocks=(4, 4), cars=45, buses=6, trucks=9, persons=24)

#: A mapping swarm (``formation="grid"``, sim/swarm.py): six drones in a 2 x 3 lattice of
#: 35 m at 45 m, cameras forward-oblique 50-60 degrees on one heading, flying street to
#: street at 5 m/s, so that neighbours see partly different ground. Chosen by
#: experiments/formation_sweep.py among a fixed list of formation families.
SWARM_MAP = SwarmConfig(formation="grid", grid_shape=(2, 3), spacing=35.0,
                        altitude=(45.0, 45.0), pitch_deg=(50.0, 60.0), speed=5.0)
#: Its labelled nine-drone variant: a 3 x 3 lattice of 28 m at 45 m, nadir cameras
#: (pitch 85-90 degrees), the sweep's one family meeting every coverage target at its
#: first seeds (docs/dataset.md gives every sample measured).
SWARM_MAP9 = SwarmConfig(formation="grid", num_drones=9, grid_shape=(3, 3), spacing=28.0,
                         altitude=(45.0, 45.0), pitch_deg=(85.0, 90.0), speed=5.0)

PRESETS: dict[str, GeneratorConfig] = {
    "swarm-city-v1": GeneratorConfig(),
    # The swarm keeps its cameras on shared ground (sim/swarm.py, heading "focus"): far
    # more overlap between drones than v1, which stays as it was recorded.
    "swarm-city-v2": GeneratorConfig(preset="swarm-city-v2",
                                     swarm=SwarmConfig(heading="focus")),
    # Peers that complement each other (docs/dataset.md, "Coverage"): swarm-city-v1's
    # cities and splits, flown by a mapping formation.
    "swarm-map-v1": GeneratorConfig(preset="swarm-map-v1", swarm=SWARM_MAP),
    "swarm-map9-v1": GeneratorConfig(preset="swarm-map9-v1", swarm=SWARM_MAP9),
    "demo": GeneratorConfig(preset="demo", steps=32, episodes=(3, 1, 2), cities=(2, 1, 1)),
    "tiny": GeneratorConfig(preset="tiny", steps=6, episodes=(2, 1, 1), cities=(1, 1, 1),
                            city=_SMALL_CITY),
}


def preset_config(preset: str, episodes: int | None = None, **overrides: Any) -> GeneratorConfig:
    """The config of a named preset, optionally with another total episode count.

    ``episodes`` is spread over the splits in the preset's proportions, at least one
    episode per split the preset has.
    """
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; known presets are {sorted(PRESETS)}")
    cfg = PRESETS[preset]
    if episodes is not None:
        if not isinstance(episodes, int) or episodes < 1:
            raise ConfigError(f"episodes must be a positive integer, got {episodes!r}")
        base = np.array(cfg.episodes, dtype=float)
        active = base > 0
        if episodes < active.sum():
            counts = np.zeros(3, int)
            counts[np.flatnonzero(active)[:episodes]] = 1
        else:
            counts = np.where(active, 1, 0)
            extra = episodes - counts.sum()
            share = base / base.sum() * extra
            counts += np.floor(share).astype(int)
            rest = episodes - counts.sum()
            order = np.argsort(-(share - np.floor(share)), kind="stable")
            counts[order[:rest]] += 1
        cfg = dataclasses.replace(cfg, episodes=tuple(int(c) for c in counts))
    if overrides:
        cfg = dataclasses.replace(cfg, **overrides)
    return cfg


# ---------------------------------------------------------------------------- recording
_CITY_CACHE: dict[tuple, City] = {}


def _city(cfg: GeneratorConfig, seed: int, city_key: int) -> City:
    key = (cfg.city, seed, city_key)
    if key not in _CITY_CACHE:
        _CITY_CACHE.clear()  # a worker holds one city at a time
        city_seed = int(derive_rng(seed, 1, city_key).integers(2**31))
        _CITY_CACHE[key] = City(cfg.city, city_seed)
    return _CITY_CACHE[key]


def flight_plan(cfg: GeneratorConfig, seed: int, plan: dict) -> tuple[np.ndarray, np.ndarray]:
    """(times float64 (T,), poses float64 (T, N, 4, 4)) of the planned episode ``plan``
    (one of ``cfg.plan()``) of a recording made with ``seed``: the cameras' exact poses,
    as ``record_episode`` records them, without building the city or rendering."""
    rng = derive_rng(seed, 2, plan["index"])
    return fly(cfg.city.pitch, flight_grid(cfg.city), cfg.steps, cfg.swarm, rng)


def record_episode(cfg: GeneratorConfig, seed: int, plan: dict) -> dict[str, np.ndarray]:
    """Render one planned episode into the shard's arrays (see data/schema.py)."""
    city = _city(cfg, seed, plan["city"])
    times, poses = flight_plan(cfg, seed, plan)
    renderer = Renderer(cfg.camera, cfg.light)
    n = cfg.swarm.num_drones
    arrays: dict[str, np.ndarray] = {
        "times": times,
        "poses": poses,
        "intrinsics": np.repeat(renderer.K[None], n, axis=0),
        "object_ids": city.dynamic_ids,
        "object_classes": city.dynamic_classes,
    }
    object_poses = []
    for t, time in enumerate(times):
        scene = PosedScene(city, float(time))
        object_poses.append(scene.object_poses)
        frames = [renderer.render(scene, poses[t, d]) for d in range(n)]
        for key in frames[0]:
            arrays[timestep_member(key, t)] = np.stack([f[key] for f in frames])
    arrays["object_poses"] = np.stack(object_poses).reshape(len(times), -1, 4, 4)
    return arrays


def _class_pixels(arrays: dict[str, np.ndarray], steps: int) -> list[int]:
    counts = np.zeros(NUM_CLASSES, np.int64)
    for t in range(steps):
        counts += np.bincount(arrays[timestep_member("semantic", t)].ravel(),
                              minlength=NUM_CLASSES)[:NUM_CLASSES]
    return counts.tolist()


def _write_episode(root: str, cfg: GeneratorConfig, seed: int, plan: dict) -> dict:
    arrays = record_episode(cfg, seed, plan)
    path = Path(root) / f"{plan['name']}.npz"
    atomic_write_bytes(path, shard_bytes(arrays))
    return {
        "name": plan["name"],
        "file": path.name,
        "split": plan["split"],
        "city": plan["city"],
        "steps": cfg.steps,
        "drones": cfg.swarm.num_drones,
        "objects": int(len(arrays["object_ids"])),
        "sha256": sha256_file(path),
        "bytes": path.stat().st_size,
        "class_pixels": _class_pixels(arrays, cfg.steps),
    }


def _manifest(cfg: GeneratorConfig, seed: int, episodes: list[dict], complete: bool) -> dict:
    return {
        "format": FORMAT_NAME,
        "schema_version": SCHEMA_VERSION,
        "generator": {"name": "main_env.sim", "version": GENERATOR_VERSION,
                      "package_version": __version__},
        "preset": cfg.preset,
        "seed": seed,
        "config": config_to_dict(cfg),
        "classes": class_table_json(),
        "camera": {"height": cfg.camera.height, "width": cfg.camera.width,
                   "fov_deg": cfg.camera.fov_deg, "K": cfg.camera.intrinsics().tolist(),
                   "convention": "world-from-camera 4x4, OpenCV axes (x right, y down, "
                                 "z forward), world z up"},
        "planned_episodes": cfg.total_episodes,
        "complete": complete,
        "episodes": sorted(episodes, key=lambda e: e["name"]),
    }


def _with_defaults(doc, defaults):
    """A stored config with the keys added since it was written filled in with their
    defaults (which keep the earlier behaviour), so it still matches the same config."""
    if not isinstance(doc, dict) or not isinstance(defaults, dict):
        return doc
    return {**defaults, **{k: _with_defaults(v, defaults.get(k)) for k, v in doc.items()}}


def generate(out: str | os.PathLike, cfg: GeneratorConfig, seed: int = 0, workers: int = 1,
             progress: bool = True) -> Path:
    """Record ``cfg`` with ``seed`` into folder ``out``, resuming an interrupted run.

    Refuses to write into a non-empty folder that is not this same dataset; keeps every
    shard already written whose checksum matches the manifest.
    """
    root = Path(out)
    if root.exists() and not root.is_dir():
        raise DatasetError(f"--out {root} is a file, expected a folder")
    root.mkdir(parents=True, exist_ok=True)
    want = _manifest(cfg, seed, [], False)
    done: dict[str, dict] = {}
    if (root / MANIFEST).exists():
        old = read_manifest(root)
        defaults = config_to_dict(GeneratorConfig())
        same = (_with_defaults(old.get("config"), defaults) == want["config"]
                and old.get("seed") == seed
                and old.get("generator", {}).get("version") == GENERATOR_VERSION)
        if not same:
            raise DatasetError(
                f"{root} already holds a dataset made with another config or seed "
                f"(preset {old.get('preset')!r}, seed {old.get('seed')!r}); refusing to "
                f"overwrite it: choose another --out or delete the folder"
            )
        for entry in old["episodes"]:
            path = root / entry["file"]
            if path.exists() and sha256_file(path) == entry["sha256"]:
                done[entry["name"]] = entry
    else:
        leftovers = [p for p in root.iterdir() if not p.name.startswith(".")]
        if leftovers:
            raise DatasetError(
                f"{root} is not empty and has no {MANIFEST} (found {leftovers[0].name}); "
                f"refusing to write a dataset into it"
            )
    for tmp in root.glob(".*.tmp"):
        tmp.unlink()  # our own interrupted temporary files
    todo = [p for p in cfg.plan() if p["name"] not in done]
    atomic_write_json(root / MANIFEST, _manifest(cfg, seed, list(done.values()), not todo))
    bar = tqdm(total=cfg.total_episodes, initial=len(done), unit="episode",
               desc=f"generate {cfg.preset}", disable=not progress)

    def finish(entry: dict) -> None:
        done[entry["name"]] = entry
        complete = len(done) == cfg.total_episodes
        atomic_write_json(root / MANIFEST, _manifest(cfg, seed, list(done.values()), complete))
        bar.update(1)

    try:
        if workers <= 1 or len(todo) <= 1:
            for plan in todo:
                finish(_write_episode(str(root), cfg, seed, plan))
        else:
            with ProcessPoolExecutor(max_workers=min(workers, len(todo))) as pool:
                futures = [pool.submit(_write_episode, str(root), cfg, seed, p) for p in todo]
                for fut in as_completed(futures):
                    finish(fut.result())
    finally:
        bar.close()
    return root


def cache_dir() -> Path:
    """The user cache folder: ``$MAIN_ENV_CACHE``, else ``$XDG_CACHE_HOME/main-env``, else
    ``~/.cache/main-env``."""
    if os.environ.get("MAIN_ENV_CACHE"):
        return Path(os.environ["MAIN_ENV_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "main-env"


def ensure_preset(preset: str, seed: int = 0, workers: int = 2, progress: bool = True) -> Path:
    """The folder of preset ``preset`` with ``seed`` in the cache, generated on first use
    (and resumed if a previous first use was interrupted)."""
    cfg = preset_config(preset)
    root = cache_dir() / "datasets" / f"{preset}-seed{seed}"
    manifest = root / MANIFEST
    if manifest.exists():
        try:
            if read_manifest(root).get("complete"):
                return root
        except DatasetError:
            pass
    return generate(root, cfg, seed=seed, workers=workers, progress=progress)
