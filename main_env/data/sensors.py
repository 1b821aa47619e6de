"""A drone's on-board sensors: the one place pose and depth noise are applied.

A registered swarm's drones know their pose (GPS/IMU or VIO) and carry a depth camera,
neither exactly. ``sensor_record`` turns a recorded ``Frame`` (ground truth) into the
``SensorRecord`` the drone itself has: its pose perturbed by Gaussian noise on position
(metres, per world axis) and on yaw, pitch and roll (degrees, about the world's z, y and
x axes through the camera centre), and its depth scaled by ``1 + depth_rel * N(0, 1)``
per pixel. The depth camera is a sensor of its own: dirt on the colour camera's lens does
not reach it, so nothing in a sensor record but the image traces the true dirty
rectangle. What a drone sends of its geometry is what it vouches for (``vouched``): no
depth under the cells its own dirt estimate judges dirty. The draws come from the
generator the caller passes, one per drone and timestep: OpenCOOD's pose noise re-seeds
its generator on every call, so every agent gets the same draw; here the caller derives a
generator per (episode draw, drone, timestep) (``env/world.py``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from main_env.data.schema import Frame, SensorRecord
from main_env.errors import ConfigError


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviations of a drone's sensor errors: ``position_m`` metres per axis,
    ``rotation_deg`` degrees per angle (yaw, pitch, roll), ``depth_rel`` relative depth
    error per pixel. All zero: the recorded pose and depth exactly."""

    position_m: float = 0.0
    rotation_deg: float = 0.0
    depth_rel: float = 0.0

    def __post_init__(self) -> None:
        for name in ("position_m", "rotation_deg", "depth_rel"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) \
                    or not math.isfinite(v) or v < 0:
                raise ConfigError(f"sensor noise {name} must be a finite number >= 0, got "
                                  f"{v!r}")

    @property
    def exact(self) -> bool:
        return self.position_m == 0 and self.rotation_deg == 0 and self.depth_rel == 0


def rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """float64 (3, 3): Rz(yaw) Ry(pitch) Rx(roll), angles in radians (world axes)."""
    cz, sz, cy, sy, cx, sx = (math.cos(yaw), math.sin(yaw), math.cos(pitch),
                              math.sin(pitch), math.cos(roll), math.sin(roll))
    rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    return rz @ ry @ rx


def perturb_pose(pose: np.ndarray, noise: SensorNoise, rng: np.random.Generator
                 ) -> np.ndarray:
    """float64 (4, 4): ``pose`` (world-from-camera) as a drone with ``noise`` estimates it.
    Six normal draws from ``rng`` (position x, y, z, then yaw, pitch, roll), always made,
    so the stream's later draws do not depend on the noise level."""
    d = rng.standard_normal(6)
    out = np.array(pose, dtype=np.float64, copy=True)
    ang = np.deg2rad(d[3:] * noise.rotation_deg)
    out[:3, :3] = rotation(*ang) @ out[:3, :3]
    out[:3, 3] += d[:3] * noise.position_m
    return out


def sensor_record(frame: Frame, rgb: np.ndarray, noise: SensorNoise,
                  rng: np.random.Generator) -> SensorRecord:
    """What a drone has on board for the recorded ``frame``: its camera image ``rgb``
    uint8 (H, W, 3) (degraded or not), its pose estimate (``perturb_pose``) and its depth
    with relative noise (``nan`` where a reading falls past zero). Draws: the pose's six,
    then (``depth_rel > 0``) one normal per pixel."""
    pose = perturb_pose(frame.pose, noise, rng)
    depth = frame.depth.astype(np.float32, copy=True)
    if noise.depth_rel > 0:
        scale = rng.standard_normal(depth.shape).astype(np.float32)
        # a reading is never negative: a metre-scale error past zero reads as no return
        depth *= np.maximum(1.0 + noise.depth_rel * scale, 0.0)
        depth[depth <= 0] = np.nan
    return SensorRecord(rgb, depth, pose, np.asarray(frame.K, np.float64), float(frame.t))


#: The dirt estimator's thresholds on a cell's high-frequency energy (the mean, over its
#: pixels and colour channels, of |value - its 3 x 3 mean| on a 0..1 scale), chosen on the
#: demo preset's frames: a region is seeded where the energy averaged over 3 x 3 cells
#: passes ``DIRT_SEED``, kept if it spans ``DIRT_MIN_CELLS`` cells, and grown by one cell
#: into neighbours whose own energy passes ``DIRT_GROW`` (docs/environment.md gives its
#: precision and recall).
DIRT_SEED, DIRT_GROW, DIRT_MIN_CELLS = 0.15, 0.12, 16


def cell_energy(rgb: np.ndarray, stride: int) -> np.ndarray:
    """float32 (H/stride, W/stride): each cell's high-frequency energy (see DIRT_SEED)."""
    import cv2

    g = rgb.astype(np.float32) / 255.0
    hf = np.abs(g - cv2.blur(g, (3, 3), borderType=cv2.BORDER_REFLECT)).mean(-1)
    h, w = hf.shape
    return hf.reshape(h // stride, stride, w // stride, stride).mean((1, 3))


def vouched(record: SensorRecord, stride: int) -> SensorRecord:
    """``record`` as its drone vouches for it in a registered reply: its depth unread
    (``nan``) under the cells of ``stride`` pixels its own dirt estimate judges dirty, so
    a sender keeps what it cannot trust out of a receiver's warp (by what it knows, never
    the true rectangle); ``record`` itself where it judges no cell dirty."""
    dirt = dirty_cells(record, stride)
    if not dirt.any():
        return record
    depth = record.depth.copy()
    depth[np.repeat(np.repeat(dirt, stride, 0), stride, 1)] = np.nan
    return dataclasses.replace(record, depth=depth)


def dirty_cells(record: SensorRecord, stride: int) -> np.ndarray:
    """bool (H/stride, W/stride): the cells a drone judges dirty, as its own record holds
    them (a learned need map's estimate, ``record.need``), else ``dirt_estimate`` of its
    image: the one estimate every on-board use reads."""
    need = record.need
    if need is not None and need.shape == (record.rgb.shape[0] // stride,
                                           record.rgb.shape[1] // stride):
        return np.asarray(need, bool)
    return dirt_estimate(record.rgb, stride)


def dirt_estimate(rgb: np.ndarray, stride: int) -> np.ndarray:
    """bool (H/stride, W/stride): the cells a drone judges dirty from its own image
    uint8 (H, W, 3) alone (a noise-type dirty lens: colour noise is far richer in high
    frequencies than a scene; a blur, blackout or fog patch is not detected). What a
    registered request asks for (``send="needed"``), what the pose refinement leaves out
    and what a sender does not vouch for (``vouched``); the true rectangle is ground truth
    and never used on board."""
    import cv2

    raw = cell_energy(rgb, stride)
    seed = cv2.blur(raw, (3, 3), borderType=cv2.BORDER_REFLECT) > DIRT_SEED
    if not seed.any():
        return seed
    _, label, stats, _ = cv2.connectedComponentsWithStats(seed.astype(np.uint8),
                                                          connectivity=8)
    big = np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] >= DIRT_MIN_CELLS) + 1
    seed = np.isin(label, big)
    grow = cv2.dilate(seed.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    return seed | (grow & (raw > DIRT_GROW))
