"""The frame schema and the class table: the one place both are defined.

A *frame* is one drone at one timestep. Semantic labels use the AirSim-MAP ids so results
line up with the collaborative-perception literature. This module imports nothing from the
project, so the simulator may use the class ids without depending on the rest of ``data``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SCHEMA_VERSION = 1

#: (id, name, RGB colour for pictures). Ids are AirSim-MAP's.
CLASS_TABLE: tuple[tuple[int, str, tuple[int, int, int]], ...] = (
    (0, "unlabeled", (0, 0, 0)),
    (1, "person", (220, 20, 60)),
    (2, "sidewalk", (244, 35, 232)),
    (3, "road", (128, 64, 128)),
    (4, "sky", (70, 130, 180)),
    (5, "pole", (153, 153, 153)),
    (6, "building", (70, 70, 70)),
    (7, "car", (0, 0, 142)),
    (8, "bus", (0, 60, 100)),
    (9, "truck", (0, 0, 70)),
    (10, "vegetation", (107, 142, 35)),
)
NUM_CLASSES = len(CLASS_TABLE)
CLASS_NAMES: tuple[str, ...] = tuple(name for _, name, _ in CLASS_TABLE)
CLASS_ID: dict[str, int] = {name: cid for cid, name, _ in CLASS_TABLE}
#: uint8 (NUM_CLASSES, 3) palette indexed by class id.
CLASS_COLORS = np.array([c for _, _, c in CLASS_TABLE], dtype=np.uint8)

UNLABELED, PERSON, SIDEWALK, ROAD, SKY, POLE, BUILDING, CAR, BUS, TRUCK, VEGETATION = range(11)

#: instance id of pixels that hit nothing (sky).
NO_INSTANCE = 0


def class_table_json() -> list[dict]:
    """The class table as stored in a manifest."""
    return [{"id": cid, "name": name, "color": list(color)} for cid, name, color in CLASS_TABLE]


def colorize(semantic: np.ndarray) -> np.ndarray:
    """semantic: uint8 (H, W) class ids -> uint8 (H, W, 3) RGB picture (unknown ids black)."""
    ids = np.where(semantic < NUM_CLASSES, semantic, 0)
    return CLASS_COLORS[ids]


@dataclass(frozen=True)
class Frame:
    """One drone at one timestep.

    rgb: uint8 (H, W, 3); depth: float32 (H, W) z-depth in metres, ``inf`` where the ray
    hits nothing (sky); semantic: uint8 (H, W) AirSim-MAP ids; instance: int32 (H, W)
    object ids (0 = sky); pose: float64 (4, 4) world-from-camera with OpenCV camera axes
    (x right, y down, z forward) and a z-up world; K: float64 (3, 3) pinhole intrinsics
    in pixels (pixel centres at integer + 0.5); t: seconds since the episode started.
    """

    rgb: np.ndarray
    depth: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray
    pose: np.ndarray
    K: np.ndarray
    t: float

    @property
    def shape(self) -> tuple[int, int]:
        return self.rgb.shape[0], self.rgb.shape[1]


@dataclass(frozen=True)
class SensorRecord:
    """What one drone has on board at one timestep, apart from ground truth: its camera
    image ``rgb`` uint8 (H, W, 3) (degraded where its lens is dirty), ``depth`` float32
    (H, W) metres from its depth camera (``inf`` where nothing is hit, ``nan`` where the
    reading is not to be trusted), ``pose`` float64 (4, 4) world-from-camera as the drone
    itself estimates it (OpenCV axes, as ``Frame.pose``), ``K`` float64 (3, 3) and ``t``
    seconds. Labels, instances, exact poses and correspondences are ground truth and
    never part of it (``data/sensors.py`` makes one from a ``Frame``)."""

    rgb: np.ndarray
    depth: np.ndarray
    pose: np.ndarray
    K: np.ndarray
    t: float
    # the drone's own estimate of its dirty feature cells (bool (Hs, Ws)) where a learned
    # need map made it; None: ``sensors.dirt_estimate`` of ``rgb`` (``sensors.dirty_cells``)
    need: np.ndarray | None = None


#: Per-timestep arrays of a shard: name -> (dtype, shape after the leading drone axis).
#: ``H`` and ``W`` are substituted by the camera size.
TIMESTEP_FIELDS: dict[str, tuple[str, tuple]] = {
    "rgb": ("uint8", ("H", "W", 3)),
    "depth": ("float32", ("H", "W")),
    "semantic": ("uint8", ("H", "W")),
    "instance": ("int32", ("H", "W")),
}
#: Per-episode arrays of a shard: name -> (dtype, shape with T timesteps, N drones,
#: O dynamic objects).
EPISODE_FIELDS: dict[str, tuple[str, tuple]] = {
    "times": ("float64", ("T",)),
    "poses": ("float64", ("T", "N", 4, 4)),
    "intrinsics": ("float64", ("N", 3, 3)),
    "object_ids": ("int32", ("O",)),
    "object_classes": ("uint8", ("O",)),
    "object_poses": ("float64", ("T", "O", 4, 4)),
}
