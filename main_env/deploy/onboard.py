"""What one drone process is given, and nothing more: its own sensor stream, the
configuration its MAIN and link run with, and the ``AgentView`` its policy may know.

The world (``deploy/scorer.py``) writes each drone's stream before the flight: per
timestep of the episode its camera image as the lens shows it (degraded where it is
dirty), and in a registered swarm its depth (unreadable where the lens is dirty), its own
pose estimate and its intrinsics: a ``SensorRecord`` per step. No labels, no true
degradation mask, no exact pose, no other drone's frame: a drone process that reads only
this file and the messages its peers send computes what the environment computes for it
(tests/test_swarm.py runs the drones with the dataset moved away).
"""

from __future__ import annotations

import dataclasses
import io
import os
from pathlib import Path

import numpy as np

from main_env.data.schema import SensorRecord
from main_env.env.agent_view import AgentView
from main_env.env.config import EnvConfig
from main_env.errors import DatasetError
from main_env.files import atomic_write_bytes

#: A stream's arrays: always the images and timesteps; with geometry, a registered
#: swarm's depth, pose estimates and intrinsics too.
IMAGE_FIELDS = ("rgb", "t")
GEOMETRY_FIELDS = ("depth", "pose", "K", "seconds")


@dataclasses.dataclass(frozen=True)
class Onboard:
    """One drone process's inputs: its index, its policy's view of the swarm, the
    environment configuration without any dataset, table or store (``data``,
    ``outcomes``, ``precomputed`` are None: a drone reads none), and its sensor stream."""

    index: int
    view: AgentView
    config: EnvConfig
    sensors: str

    @classmethod
    def of(cls, index: int, view: AgentView, config: EnvConfig, sensors: str) -> Onboard:
        return cls(index, view, dataclasses.replace(config, data=None, outcomes=None,
                                                    precomputed=None), str(sensors))


def write_stream(path: str | os.PathLike, images: np.ndarray, t: np.ndarray,
                 records: list[SensorRecord] | None = None) -> None:
    """Write one drone's stream: ``images`` uint8 (T, H, W, 3), ``t`` its timesteps, and
    (a registered swarm) one ``SensorRecord`` per step (their depth, pose and K)."""
    arrays = {"rgb": np.asarray(images, np.uint8), "t": np.asarray(t, np.int64)}
    if records is not None:
        arrays.update(depth=np.stack([r.depth for r in records]).astype(np.float32),
                      pose=np.stack([r.pose for r in records]).astype(np.float64),
                      K=np.stack([r.K for r in records]).astype(np.float64),
                      seconds=np.array([r.t for r in records], np.float64))
        if records and records[0].need is not None:  # a learned need map's estimates
            arrays["need"] = np.stack([r.need for r in records]).astype(bool)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(Path(path), buf.getvalue())


class SensorStream:
    """A drone's own sensor stream (``write_stream``), step by step."""

    def __init__(self, path: str | os.PathLike) -> None:
        try:
            with np.load(path) as z:
                self.arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError) as e:
            raise DatasetError(f"{path}: not a drone's sensor stream ({e})") from e
        have = set(self.arrays)
        if not set(IMAGE_FIELDS) <= have or have - set(IMAGE_FIELDS) not in (
                set(), set(GEOMETRY_FIELDS)):
            raise DatasetError(f"{path} holds {sorted(have)}; a sensor stream holds "
                            f"{list(IMAGE_FIELDS)} and, registered, {list(GEOMETRY_FIELDS)}")
        rgb = self.arrays["rgb"]
        if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
            raise DatasetError(f"{path}: images {rgb.dtype} {rgb.shape}; expected uint8 "
                            f"(T, H, W, 3)")
        self.geometry = "pose" in self.arrays
        self.t = self.arrays["t"]
        if any(len(a) != len(rgb) for a in self.arrays.values()):
            raise DatasetError(f"{path}: its arrays hold different numbers of steps")

    def __len__(self) -> int:
        return len(self.t)

    @property
    def shape(self) -> tuple[int, int]:
        return self.arrays["rgb"].shape[1:3]

    def image(self, step: int) -> np.ndarray:
        return self.arrays["rgb"][step]

    def record(self, step: int) -> SensorRecord:
        """The step's ``SensorRecord`` (a registered swarm's stream only)."""
        if not self.geometry:
            raise DatasetError("this sensor stream has no depth or pose: an unregistered "
                            "swarm's drones carry a camera only")
        a = self.arrays
        return SensorRecord(a["rgb"][step], a["depth"][step], a["pose"][step], a["K"][step],
                            float(a["seconds"][step]),
                            a["need"][step] if "need" in a else None)
