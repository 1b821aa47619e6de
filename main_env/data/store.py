"""The on-disk dataset: a folder with ``manifest.json`` and one compressed shard per episode.

A shard is a zip of ``.npy`` members, readable with ``numpy.load``: per-timestep members
(``rgb/000003.npy`` holds all drones of timestep 3) and per-episode members (poses,
intrinsics, moving-object poses). Members carry a fixed timestamp, so the same seed gives
the same bytes. Reading is lazy: opening a dataset reads only the manifest, an episode
opens its shard on first use, and a timestep reads only its own members. Every write goes
to a temporary file in the same folder and is renamed into place.
"""

from __future__ import annotations

import io
import os
import zipfile
from collections import OrderedDict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from main_env.data.schema import (
    EPISODE_FIELDS,
    SCHEMA_VERSION,
    TIMESTEP_FIELDS,
    Frame,
)
from main_env.errors import DatasetError
from main_env.files import read_json, sha256_file

MANIFEST = "manifest.json"
FORMAT_NAME = "main-env-dataset"
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


# ---------------------------------------------------------------------------- writing
def shard_bytes(arrays: dict[str, np.ndarray], compresslevel: int = 6) -> bytes:
    """A deterministic npz (zip of .npy members, fixed timestamps) as bytes."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(arrays):
            member = io.BytesIO()
            np.lib.format.write_array(member, np.ascontiguousarray(arrays[name]),
                                      allow_pickle=False)
            info = zipfile.ZipInfo(name + ".npy", date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, member.getvalue(), compresslevel=compresslevel)
    return buf.getvalue()








# ---------------------------------------------------------------------------- reading
def read_manifest(root: Path) -> dict:
    """Read and check ``root/manifest.json``; raises DatasetError naming what is wrong."""
    root = Path(root)
    if not root.exists():
        raise DatasetError(
            f"dataset folder {root} does not exist; make one with "
            f"`main-env dataset generate --out {root}`"
        )
    if not root.is_dir():
        raise DatasetError(f"dataset path {root} is a file, expected a dataset folder")
    path = root / MANIFEST
    if not path.exists():
        raise DatasetError(f"{root} has no {MANIFEST}: it is not a main-env dataset folder")
    manifest = read_json(path, DatasetError)
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_NAME:
        raise DatasetError(f"{path} is not a {FORMAT_NAME} manifest")
    version = manifest.get("schema_version")
    if not isinstance(version, int):
        raise DatasetError(f"{path} has no integer schema_version")
    if version > SCHEMA_VERSION:
        raise DatasetError(
            f"{path} has schema version {version}, newer than this main-env reads "
            f"({SCHEMA_VERSION}); upgrade main-env"
        )
    for key in ("episodes", "camera", "classes"):
        if key not in manifest:
            raise DatasetError(f"{path} lacks the required key {key!r}")
    _check_fields(path, "camera", manifest["camera"], _CAMERA_FIELDS)
    if not isinstance(manifest["episodes"], list):
        raise DatasetError(f"{path}: 'episodes' must be a list, got "
                           f"{type(manifest['episodes']).__name__}")
    for i, entry in enumerate(manifest["episodes"]):
        _check_fields(path, f"episodes[{i}]", entry, _EPISODE_FIELDS)
    return manifest


# What the reader relies on in a manifest (a hand-edited one is checked, not trusted).
_CAMERA_FIELDS = {"height": int, "width": int}
_EPISODE_FIELDS = {"name": str, "split": str, "city": int, "steps": int, "drones": int,
                   "file": str, "sha256": str}


def _check_fields(path: Path, where: str, obj: Any, fields: dict[str, type]) -> None:
    if not isinstance(obj, dict):
        raise DatasetError(f"{path}: {where} must be an object, got {type(obj).__name__}")
    for key, kind in fields.items():
        value = obj.get(key)
        if not isinstance(value, kind) or isinstance(value, bool) or (
                kind is int and value < 1 and key != "city"):
            raise DatasetError(f"{path}: {where}.{key} must be a "
                               f"{'positive integer' if kind is int else kind.__name__}, "
                               f"got {value!r}")
    if "file" in fields and (Path(obj["file"]).name != obj["file"]
                             or not obj["file"].endswith(".npz")):
        raise DatasetError(f"{path}: {where}.file must be a shard name in the dataset "
                           f"folder (episode_NNNN.npz), got {obj['file']!r}")


class Shard:
    """Lazy reader of one episode shard (a zip of .npy members)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise DatasetError(f"shard {self.path} is missing")
        try:
            self._zip = zipfile.ZipFile(self.path)
        except zipfile.BadZipFile:
            raise DatasetError(f"shard {self.path} is not a readable zip archive") from None
        self.names = {n[:-4] for n in self._zip.namelist() if n.endswith(".npy")}

    def read(self, name: str) -> np.ndarray:
        if name not in self.names:
            raise DatasetError(f"shard {self.path} has no member {name!r}")
        try:
            with self._zip.open(name + ".npy") as f:
                return np.lib.format.read_array(f, allow_pickle=False)
        except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
            raise DatasetError(f"shard {self.path}: member {name!r} is corrupt ({e})") from None

    def close(self) -> None:
        self._zip.close()


def timestep_member(field: str, t: int) -> str:
    return f"{field}/{t:06d}"


class Episode:
    """One recorded episode: N drones over T timesteps, read lazily from its shard.

    Attributes: ``name``, ``split``, ``city``, ``num_steps`` (T), ``num_drones`` (N),
    ``height``/``width``; arrays ``times`` float64 (T,), ``poses`` float64 (T, N, 4, 4),
    ``intrinsics`` float64 (N, 3, 3), ``object_ids`` int32 (O,), ``object_classes``
    uint8 (O,), ``object_poses`` float64 (T, O, 4, 4) of the moving objects.
    """

    def __init__(self, dataset: Dataset, entry: dict) -> None:
        self.dataset = dataset
        self.entry = entry
        self.name: str = entry["name"]
        self.split: str = entry["split"]
        self.city: int = entry["city"]
        self.num_steps: int = entry["steps"]
        self.num_drones: int = entry["drones"]
        self.height: int = dataset.height
        self.width: int = dataset.width
        self._meta: dict[str, np.ndarray] | None = None

    def _shard(self) -> Shard:
        return self.dataset._open_shard(self.entry)

    def _episode_array(self, name: str) -> np.ndarray:
        if self._meta is None:
            shard = self._shard()
            self._meta = {k: shard.read(k) for k in EPISODE_FIELDS}
        return self._meta[name]

    @property
    def times(self) -> np.ndarray:
        return self._episode_array("times")

    @property
    def poses(self) -> np.ndarray:
        return self._episode_array("poses")

    @property
    def intrinsics(self) -> np.ndarray:
        return self._episode_array("intrinsics")

    @property
    def object_ids(self) -> np.ndarray:
        return self._episode_array("object_ids")

    @property
    def object_classes(self) -> np.ndarray:
        return self._episode_array("object_classes")

    @property
    def object_poses(self) -> np.ndarray:
        return self._episode_array("object_poses")

    def _check_t(self, t: int) -> int:
        if not isinstance(t, (int, np.integer)) or not 0 <= t < self.num_steps:
            raise IndexError(f"{self.name}: timestep {t!r} is outside 0..{self.num_steps - 1}")
        return int(t)

    def timestep(self, t: int, fields: tuple[str, ...] = tuple(TIMESTEP_FIELDS)) -> dict:
        """All drones at timestep t: each field an array with a leading drone axis (N, ...)."""
        t = self._check_t(t)
        shard = self._shard()
        return {f: shard.read(timestep_member(f, t)) for f in fields}

    def frame(self, t: int, drone: int) -> Frame:
        """Drone ``drone`` at timestep ``t`` as a Frame."""
        if not 0 <= drone < self.num_drones:
            raise IndexError(f"{self.name}: drone {drone} is outside 0..{self.num_drones - 1}")
        arrays = self.timestep(t)
        return Frame(rgb=arrays["rgb"][drone], depth=arrays["depth"][drone],
                     semantic=arrays["semantic"][drone], instance=arrays["instance"][drone],
                     pose=self.poses[t, drone], K=self.intrinsics[drone],
                     t=float(self.times[t]))

    def __repr__(self) -> str:
        return (f"Episode({self.name!r}, split={self.split!r}, steps={self.num_steps}, "
                f"drones={self.num_drones})")


class Dataset:
    """A recorded dataset folder. ``Dataset(root)`` reads only the manifest.

    ``verify_shards`` checks each shard's sha256 the first time it is opened, so corrupt
    data is never read silently. At most ``max_open_shards`` shards stay open.
    """

    def __init__(self, root: str | os.PathLike, verify_shards: bool = True,
                 max_open_shards: int = 8) -> None:
        self.root = Path(root)
        self.manifest = read_manifest(self.root)
        if not self.manifest.get("complete", False):
            done = len(self.manifest["episodes"])
            planned = self.manifest.get("planned_episodes", "?")
            raise DatasetError(
                f"{self.root} is incomplete ({done} of {planned} episodes written): "
                f"generation was interrupted; rerun `main-env dataset generate` with the same "
                f"arguments to resume"
            )
        cam = self.manifest["camera"]
        self.height, self.width = int(cam["height"]), int(cam["width"])
        self.verify_shards = verify_shards
        self.max_open_shards = max_open_shards
        self._open: OrderedDict[str, Shard] = OrderedDict()
        self._verified: set[str] = set()
        self.episodes = [Episode(self, e) for e in self.manifest["episodes"]]

    @property
    def num_drones(self) -> int:
        return min(e.num_drones for e in self.episodes) if self.episodes else 0

    def splits(self, names) -> list[Episode]:
        """Episodes of every split in ``names`` (a sequence of "train", "val", "test",
        "all"; None: all of them), in the dataset's order, each once. An unknown name
        raises ``DatasetError`` listing the valid ones, as ``split`` does."""
        if names is None:
            return list(self.episodes)
        if isinstance(names, str):
            names = (names,)
        chosen = {id(e) for n in names for e in self.split(n)}
        return [e for e in self.episodes if id(e) in chosen]

    def split(self, name: str) -> list[Episode]:
        """Episodes of split ``name`` ("train", "val", "test" or "all")."""
        names = sorted({e.split for e in self.episodes})
        if name == "all":
            return list(self.episodes)
        if name not in names:
            raise DatasetError(f"{self.root} has no split {name!r}; it has {names} (or 'all')")
        return [e for e in self.episodes if e.split == name]

    def __len__(self) -> int:
        return len(self.episodes)

    def __iter__(self) -> Iterator[Episode]:
        return iter(self.episodes)

    def _open_shard(self, entry: dict) -> Shard:
        name = entry["file"]
        if name in self._open:
            self._open.move_to_end(name)
            return self._open[name]
        path = self.root / name
        if not path.exists():
            raise DatasetError(f"shard {path} listed in the manifest is missing")
        if self.verify_shards and name not in self._verified:
            digest = sha256_file(path)
            if digest != entry["sha256"]:
                raise DatasetError(
                    f"shard {path} fails its checksum (sha256 {digest[:12]}..., manifest says "
                    f"{entry['sha256'][:12]}...); regenerate it with `main-env dataset generate`"
                )
            self._verified.add(name)
        shard = Shard(path)
        self._open[name] = shard
        while len(self._open) > self.max_open_shards:
            _, old = self._open.popitem(last=False)
            old.close()
        return shard

    @property
    def open_shards(self) -> int:
        return len(self._open)

    def close(self) -> None:
        for shard in self._open.values():
            shard.close()
        self._open.clear()

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_open"] = OrderedDict()
        return state


def verify(root: str | os.PathLike) -> dict:
    """Check every shard's checksum and schema. Raises DatasetError naming the first bad
    shard; returns a summary dict on success."""
    root = Path(root)
    manifest = read_manifest(root)
    if not manifest.get("complete", False):
        raise DatasetError(f"{root} is incomplete: generation was interrupted; rerun it")
    cam = manifest["camera"]
    h, w = int(cam["height"]), int(cam["width"])
    frames = 0
    for entry in manifest["episodes"]:
        path = root / entry["file"]
        if not path.exists():
            raise DatasetError(f"shard {path} ({entry['name']}) is missing")
        digest = sha256_file(path)
        if digest != entry["sha256"]:
            raise DatasetError(
                f"shard {path} ({entry['name']}) fails its checksum: sha256 {digest} != "
                f"manifest {entry['sha256']}"
            )
        shard = Shard(path)
        try:
            _check_shard_schema(shard, entry, h, w)
        finally:
            shard.close()
        frames += entry["steps"] * entry["drones"]
    return {"episodes": len(manifest["episodes"]), "frames": frames}


def _check_shard_schema(shard: Shard, entry: dict, h: int, w: int) -> None:
    t_steps, n = entry["steps"], entry["drones"]
    dims = {"H": h, "W": w, "T": t_steps, "N": n}
    ids = shard.read("object_ids")
    dims["O"] = len(ids)
    checks = [(k, dt, shape) for k, (dt, shape) in EPISODE_FIELDS.items()]
    for t in (0, t_steps - 1):
        checks += [(timestep_member(k, t), dt, ("N", *shape))
                   for k, (dt, shape) in TIMESTEP_FIELDS.items()]
    for name, dtype, shape in checks:
        arr = shard.read(name)
        want = tuple(dims.get(s, s) for s in shape)
        if arr.dtype != np.dtype(dtype) or arr.shape != want:
            raise DatasetError(
                f"shard {shard.path} ({entry['name']}): member {name!r} is {arr.dtype}"
                f"{arr.shape}, expected {dtype}{want}"
            )
    missing = [timestep_member(k, t) for t in range(t_steps) for k in TIMESTEP_FIELDS
               if timestep_member(k, t) not in shard.names]
    if missing:
        raise DatasetError(f"shard {shard.path} ({entry['name']}) lacks members {missing[:3]}")
