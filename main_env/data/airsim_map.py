"""Reader for the AirSim-MAP layout (Who2com / When2com / MAIN), into the frame schema.

For users who still have a copy of the published releases. The layout is

    <root>/<modality>/<weather>/<trajectory>/<camera>/frameNNNNNN.png   (pose: .txt)

with modalities ``scene`` (RGB), ``segmentation_decoded`` (class ids, AirSim-MAP ids as in
data/schema.py, read from the first channel), and the optional ``depth_encoded`` and
``pose``. An episode is one (weather, trajectory); its drones are the camera folders
(e.g. ``agent1..agent6``), and its timesteps the frame numbers every camera has.

Assumptions, none of which the releases document:
- ``depth_encoded`` packs a float32 bit pattern into the PNG: blue is the top byte, then
  green, then red, the lowest byte zero; values are metres of planar (z) depth.
  ``depth_kind="perspective"`` treats them as distances along the ray instead.
- ``pose`` txt files hold 8 numbers (one per line or whitespace separated): timestamp,
  position x y z, orientation quaternion qx qy qz qw, in AirSim's NED world (x north,
  y east, z down) for a camera whose axes are AirSim's body axes (x forward, y right,
  z down). They are converted to this project's convention: world x east, y north, z up;
  camera OpenCV axes (x right, y down, z forward).
- The field of view is 90 degrees (AirSim's default) unless ``fov_deg`` says otherwise.
- ``gt_mimo_communicate.txt`` lines read ``(noise flags) (link targets) path``: per agent
  whether its view is degraded, and the agent it should ask.
Without ``depth_encoded`` depth is ``inf`` (no correspondences); instance ids are 1 on
every pixel with depth (AirSim-MAP has no object ids or object motion, so moving vehicles
are treated as static).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import cv2
import numpy as np

from main_env.data.schema import Frame
from main_env.errors import DatasetError

FRAME_RE = re.compile(r"^frame(\d+)\.(png|txt)$")
#: world (x east, y north, z up) from AirSim NED (x north, y east, z down)
WORLD_FROM_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: AirSim camera axes (x forward, y right, z down) from OpenCV axes (x right, y down, z fwd)
AIRSIM_FROM_CV = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternion (qx, qy, qz, qw) -> rotation matrix (3, 3)."""
    x, y, z, w = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def airsim_pose_to_world(values: np.ndarray) -> tuple[float, np.ndarray]:
    """8 pose numbers (t, x, y, z, qx, qy, qz, qw) in AirSim NED -> (t, world-from-camera
    (4, 4) in this project's convention)."""
    values = np.asarray(values, np.float64)
    if values.shape != (8,):
        raise ValueError(f"expected 8 pose numbers, got {values.size}")
    m = np.eye(4)
    m[:3, :3] = WORLD_FROM_NED @ quat_to_matrix(values[4:8]) @ AIRSIM_FROM_CV
    m[:3, 3] = WORLD_FROM_NED @ values[1:4]
    return float(values[0]), m


def decode_depth(png_bgr: np.ndarray) -> np.ndarray:
    """uint8 (H, W, 3) BGR as cv2 reads it -> float32 (H, W) metres (inf where <= 0)."""
    b = png_bgr.astype(np.uint32)
    bits = (b[..., 0] << 24) | (b[..., 1] << 16) | (b[..., 2] << 8)
    depth = bits.view(np.float32).copy()
    depth[~(depth > 0) | ~np.isfinite(depth)] = np.inf
    return depth


def encode_depth(depth: np.ndarray) -> np.ndarray:
    """Inverse of decode_depth (drops the lowest mantissa byte); inf/nan encode as 0."""
    d = np.where(np.isfinite(depth), depth, 0).astype(np.float32)
    bits = d.view(np.uint32)
    return np.stack([(bits >> 24) & 255, (bits >> 16) & 255, (bits >> 8) & 255],
                    axis=-1).astype(np.uint8)


def _imread(path: Path, flags=cv2.IMREAD_COLOR) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    if img is None:
        raise DatasetError(f"cannot read image {path}")
    return img


class AirSimEpisode:
    """One (weather, trajectory) of AirSim-MAP with the same reading interface as
    data.store.Episode: ``timestep(t)``, ``frame(t, drone)``, ``poses``, ``intrinsics``,
    ``times`` and (empty) moving-object arrays."""

    def __init__(self, reader: AirSimMap, weather: str, trajectory: str,
                 cameras: list[str], frames: list[int], split: str) -> None:
        self.reader = reader
        self.weather, self.trajectory = weather, trajectory
        self.cameras, self.frame_ids = cameras, frames
        self.name = f"{weather}/{trajectory}"
        self.split = split
        self.city = 0
        self.num_steps, self.num_drones = len(frames), len(cameras)
        self.height, self.width = reader.height, reader.width
        self.intrinsics = np.repeat(reader.K[None], self.num_drones, axis=0)
        self.object_ids = np.zeros(0, np.int32)
        self.object_classes = np.zeros(0, np.uint8)
        self.object_poses = np.zeros((self.num_steps, 0, 4, 4))
        self._poses: np.ndarray | None = None
        self._times: np.ndarray | None = None
        self.entry = {"name": self.name, "split": split, "steps": self.num_steps,
                      "drones": self.num_drones}

    def _path(self, modality: str, camera: str, frame: int, ext: str = "png") -> Path:
        return (self.reader.root / modality / self.weather / self.trajectory / camera
                / f"frame{frame:06d}.{ext}")

    def _load_poses(self) -> None:
        poses = np.tile(np.eye(4), (self.num_steps, self.num_drones, 1, 1))
        times = np.arange(self.num_steps, dtype=np.float64)
        if self.reader.has_pose:
            for t, f in enumerate(self.frame_ids):
                for d, cam in enumerate(self.cameras):
                    path = self._path("pose", cam, f, "txt")
                    try:
                        values = np.array(path.read_text().split(), dtype=np.float64)
                        stamp, poses[t, d] = airsim_pose_to_world(values)
                    except (OSError, ValueError) as e:
                        raise DatasetError(f"bad AirSim pose file {path}: {e}") from None
                    if d == 0:
                        times[t] = stamp
        self._poses, self._times = poses, times

    @property
    def poses(self) -> np.ndarray:
        if self._poses is None:
            self._load_poses()
        return self._poses

    @property
    def times(self) -> np.ndarray:
        if self._times is None:
            self._load_poses()
        return self._times

    def timestep(self, t: int, fields=("rgb", "depth", "semantic", "instance")) -> dict:
        if not 0 <= t < self.num_steps:
            raise IndexError(f"{self.name}: timestep {t} is outside 0..{self.num_steps - 1}")
        frames = [self._read(t, d) for d in range(self.num_drones)]
        return {k: np.stack([f[k] for f in frames]) for k in fields}

    def _read(self, t: int, d: int) -> dict:
        r = self.reader
        cam, f = self.cameras[d], self.frame_ids[t]
        rgb = _imread(self._path("scene", cam, f))[..., ::-1]
        sem = _imread(self._path("segmentation_decoded", cam, f))[..., 0]
        if r.has_depth:
            depth = decode_depth(_imread(self._path("depth_encoded", cam, f)))
        else:
            depth = np.full(sem.shape, np.inf, np.float32)
        if rgb.shape[:2] != (r.height, r.width):
            size = (r.width, r.height)
            rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
            sem = cv2.resize(sem, size, interpolation=cv2.INTER_NEAREST)
            depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
        if r.depth_kind == "perspective":
            depth = depth / r.ray_norm
        instance = np.isfinite(depth).astype(np.int32)
        return {"rgb": np.ascontiguousarray(rgb), "semantic": sem.astype(np.uint8),
                "depth": depth.astype(np.float32), "instance": instance}

    def frame(self, t: int, drone: int) -> Frame:
        a = self._read(t, drone)
        return Frame(a["rgb"], a["depth"], a["semantic"], a["instance"], self.poses[t, drone],
                     self.intrinsics[drone], float(self.times[t]))


class AirSimMap:
    """An AirSim-MAP folder, read lazily. ``size`` (height, width) resizes on read (the
    releases are 512x512; MAIN uses 128x128); intrinsics follow the output size.

    Episodes are split by sorted trajectory name: the last ``test_fraction`` are "test",
    the ones before them ``val_fraction`` "val", the rest "train" (the releases ship no
    split files).
    """

    def __init__(self, root: str | os.PathLike, size: tuple[int, int] | None = (128, 128),
                 fov_deg: float = 90.0, depth_kind: str = "planar",
                 val_fraction: float = 0.15, test_fraction: float = 0.15) -> None:
        self.root = Path(root)
        scene = self.root / "scene"
        if not scene.is_dir() or not (self.root / "segmentation_decoded").is_dir():
            raise DatasetError(
                f"{self.root} is not an AirSim-MAP folder: expected scene/ and "
                f"segmentation_decoded/ under it"
            )
        if depth_kind not in ("planar", "perspective"):
            raise DatasetError(f"depth_kind must be 'planar' or 'perspective', not {depth_kind!r}")
        self.depth_kind = depth_kind
        self.has_depth = (self.root / "depth_encoded").is_dir()
        self.has_pose = (self.root / "pose").is_dir()
        found = []
        for weather in sorted(p for p in scene.iterdir() if p.is_dir()):
            for traj in sorted(p for p in weather.iterdir() if p.is_dir()):
                cams = sorted(p.name for p in traj.iterdir() if p.is_dir())
                sets = []
                for cam in cams:
                    ids = set()
                    for name in os.listdir(traj / cam):
                        m = FRAME_RE.match(name)
                        if m:
                            ids.add(int(m.group(1)))
                    sets.append(ids)
                common = sorted(set.intersection(*sets)) if sets else []
                if common:
                    found.append((weather.name, traj.name, cams, common))
        if not found:
            raise DatasetError(f"{self.root}/scene holds no <weather>/<trajectory>/<camera>/"
                               f"frameNNNNNN.png files")
        first = found[0]
        probe = _imread(scene / first[0] / first[1] / first[2][0] / f"frame{first[3][0]:06d}.png")
        h, w = size if size is not None else probe.shape[:2]
        self.height, self.width = int(h), int(w)
        f = (self.width / 2) / np.tan(np.radians(fov_deg) / 2)
        self.K = np.array([[f, 0, self.width / 2], [0, f, self.height / 2], [0, 0, 1.0]])
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        self.ray_norm = np.sqrt(((u - self.K[0, 2]) / f) ** 2 + ((v - self.K[1, 2]) / f) ** 2
                                + 1).astype(np.float32)
        n = len(found)
        n_test = int(round(n * test_fraction)) if n >= 3 else 0
        n_val = int(round(n * val_fraction)) if n >= 3 else 0
        splits = ["train"] * (n - n_val - n_test) + ["val"] * n_val + ["test"] * n_test
        self.episodes = [AirSimEpisode(self, w_, t_, c_, f_, s_)
                         for (w_, t_, c_, f_), s_ in zip(found, splits, strict=True)]
        self.communication_labels = self._read_comm_labels()

    @property
    def num_drones(self) -> int:
        return min(e.num_drones for e in self.episodes)

    def split(self, name: str) -> list[AirSimEpisode]:
        if name == "all":
            return list(self.episodes)
        eps = [e for e in self.episodes if e.split == name]
        if not eps:
            have = sorted({e.split for e in self.episodes})
            raise DatasetError(f"{self.root} has no episodes in split {name!r}; it has {have}")
        return eps

    def __len__(self) -> int:
        return len(self.episodes)

    def _read_comm_labels(self) -> dict[str, tuple[tuple[int, ...], tuple[int, ...]]]:
        """``gt_mimo_communicate.txt`` as {"<trajectory>/frameNNNNNN": (noise, link)}."""
        path = self.root / "gt_mimo_communicate.txt"
        if not path.exists():
            return {}
        out = {}
        pat = re.compile(r"\(([^)]*)\)\s*\(([^)]*)\)\s*(\S+)")
        for lineno, line in enumerate(path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            m = pat.match(line.strip())
            if not m:
                raise DatasetError(f"{path}:{lineno}: expected '(flags) (links) path', got "
                                   f"{line.strip()[:60]!r}")
            noise = tuple(int(x) for x in m.group(1).split(",") if x.strip())
            link = tuple(int(x) for x in m.group(2).split(",") if x.strip())
            parts = Path(m.group(3)).parts
            key = f"{parts[-3]}/{Path(parts[-1]).stem}" if len(parts) >= 3 else m.group(3)
            out[key] = (noise, link)
        return out
