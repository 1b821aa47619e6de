"""Swarm flight plans, as in the paper: a non-rigid swarm flies to a sequence of road
intersections, each drone yawing at its own rate en route so views overlap dynamically,
and at each intersection every drone explores randomly for a while. With ``heading=
"focus"`` (swarm-city-v2) most drones keep their cameras on ground near the swarm's
centre, so their views overlap far more often than free-yawing ones do.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from main_env.errors import ConfigError

HEADINGS = ("free", "focus")
#: How the drones are placed: "cluster" (swarm-city-v1's: random slots in a disc of
#: ``formation_radius``, each drone yawing and exploring on its own) or "grid" (a mapping
#: formation: a ``grid_shape`` lattice of ``spacing`` metres, fixed in the world's axes,
#: flying street to street at one altitude with ``looks`` cameras).
FORMATIONS = ("cluster", "grid")
#: Where a grid formation's cameras look: "aligned" (every camera on the same heading,
#: at its own pitch: a nadir or forward-oblique mapping flight), "outward" (each camera
#: yawed away from the formation's centre) or "cross" (the oblique "Maltese cross" of
#: photogrammetry: drone k looks along k * 90 degrees, so neighbours see ground from
#: different sides).
LOOKS = ("aligned", "outward", "cross")


@dataclass(frozen=True)
class SwarmConfig:
    """Flight-plan parameters. Angles in degrees, distances in metres, times in seconds."""

    num_drones: int = 6
    dt: float = 0.5
    speed: float = 6.0
    altitude: tuple[float, float] = (28.0, 45.0)
    pitch_deg: tuple[float, float] = (40.0, 70.0)
    formation_radius: float = 10.0
    yaw_rate_deg: tuple[float, float] = (6.0, 30.0)
    explore_steps: tuple[int, int] = (6, 14)
    explore_radius: float = 12.0
    # "free": each drone yaws at its own rate (swarm-city-v1: random pairs overlap
    # little). "focus": a share ``focus_fraction`` of the drones (drawn per episode) keep
    # their camera on a point near the swarm's centre, each with its own offset of up to
    # ``focus_spread`` metres and a slow wobble, so their views share ground; the others
    # fly free (swarm-city-v2).
    heading: str = "free"
    focus_fraction: float = 0.67
    focus_spread: float = 10.0
    # A mapping flight (formation "grid"): the lattice, its spacing in metres, where the
    # cameras look, and the heading of the whole formation (degrees from +x).
    formation: str = "cluster"
    grid_shape: tuple[int, int] = (2, 3)
    spacing: float = 35.0
    looks: str = "aligned"
    grid_yaw_deg: float = 90.0

    def __post_init__(self) -> None:
        if self.heading not in HEADINGS:
            raise ConfigError(f"unknown heading {self.heading!r}; expected one of {HEADINGS}")
        if self.formation not in FORMATIONS:
            raise ConfigError(f"unknown formation {self.formation!r}; expected one of "
                              f"{FORMATIONS}")
        if self.looks not in LOOKS:
            raise ConfigError(f"unknown looks {self.looks!r}; expected one of {LOOKS}")
        if self.formation == "grid":
            rows, cols = self.grid_shape
            if rows * cols != self.num_drones:
                raise ConfigError(f"a grid_shape of {rows}x{cols} holds {rows * cols} "
                                  f"drones; num_drones is {self.num_drones}")
            if not self.spacing > 0:
                raise ConfigError(f"spacing must be positive (metres), got {self.spacing}")
        if not 0.0 <= self.focus_fraction <= 1.0:
            raise ConfigError(f"focus_fraction must be in [0, 1], got {self.focus_fraction}")
        if not isinstance(self.num_drones, (int, np.integer)) or self.num_drones < 1:
            raise ConfigError(f"num_drones must be a positive integer, got {self.num_drones!r}")
        if self.dt <= 0 or self.speed <= 0:
            raise ConfigError(f"dt and speed must be positive, got dt={self.dt}, "
                              f"speed={self.speed}")


def camera_pose(position: np.ndarray, yaw: float, pitch: float) -> np.ndarray:
    """World-from-camera (4, 4), OpenCV axes, from a heading ``yaw`` (radians from +x,
    counter-clockwise) and a downward ``pitch`` (radians below the horizon)."""
    cp, sp = np.cos(pitch), np.sin(pitch)
    forward = np.array([cp * np.cos(yaw), cp * np.sin(yaw), -sp])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.cross(forward, right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, down, forward, position
    return m


def _next_node(cur: tuple[int, int], before, grid, rng: np.random.Generator
               ) -> tuple[int, int]:
    """A neighbouring intersection of ``cur`` inside ``grid``, not back to ``before``
    where there is another choice (one draw from ``rng``)."""
    (i_lo, j_lo), (i_hi, j_hi) = grid
    options = [(cur[0] + di, cur[1] + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))]
    options = [o for o in options if i_lo <= o[0] <= i_hi and j_lo <= o[1] <= j_hi]
    if before is not None and len(options) > 1:
        options = [o for o in options if o != before]
    return options[int(rng.integers(len(options)))]


def _focus(look: np.ndarray, z: np.ndarray, focused: np.ndarray, yaw: np.ndarray,
           p: np.ndarray, wobble: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(yaw, pitch) aiming each focused drone's optical axis at its own point (``look``:
    from the drone to it, (N, 2)): yaw towards it, pitch down to it, kept between 35 and
    85 degrees below the horizon; a drone right above its point keeps its heading."""
    dist = np.linalg.norm(look, axis=1)
    aim = focused & (dist > 2.0)
    yaw = np.where(aim, np.arctan2(look[:, 1], look[:, 0]) + wobble, yaw)
    down = np.clip(np.arctan2(z, np.maximum(dist, 1e-6)), np.radians(35.0),
                   np.radians(85.0))
    return yaw, np.where(focused, down, p)


def fly(pitch: float, grid: tuple[tuple[int, int], tuple[int, int]], steps: int,
        cfg: SwarmConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Plan one episode.

    pitch: distance between street centre lines; intersection (i, j) is at (i, j) * pitch.
    grid: inclusive ((i_lo, j_lo), (i_hi, j_hi)) intersections the swarm may fly to.
    Returns (times float64 (T,), poses float64 (T, N, 4, 4)).
    """
    if cfg.formation == "grid":
        return fly_grid(pitch, grid, steps, cfg, rng)
    (i_lo, j_lo), (i_hi, j_hi) = grid
    n = cfg.num_drones
    node = (int(rng.integers(i_lo, i_hi + 1)), int(rng.integers(j_lo, j_hi + 1)))
    prev = None

    def xy(ij):
        return np.array(ij, dtype=np.float64) * pitch

    centre = xy(node).astype(float).copy()
    # Each drone: its formation slot, altitude, pitch and yaw rate are its own.
    ang = rng.uniform(0, 2 * np.pi, n)
    rad = cfg.formation_radius * np.sqrt(rng.uniform(0, 1, n))
    slot = np.stack([np.cos(ang), np.sin(ang)], 1) * rad[:, None]
    drift_phase = rng.uniform(0, 2 * np.pi, (n, 2))
    drift_freq = rng.uniform(0.05, 0.2, (n, 2))
    alt = rng.uniform(*cfg.altitude, n)
    tilt = np.radians(rng.uniform(*cfg.pitch_deg, n))
    yaw = rng.uniform(0, 2 * np.pi, n)
    rate = np.radians(rng.uniform(*cfg.yaw_rate_deg, n)) * rng.choice([-1.0, 1.0], n)
    pos = centre + slot
    explore_left = int(rng.integers(*cfg.explore_steps))  # start by exploring
    explore_goal = centre + rng.uniform(-1, 1, (n, 2)) * cfg.explore_radius
    target = None
    if cfg.heading == "focus":  # drawn after every v1 draw, so "free" plans are unchanged
        focus_offset = rng.uniform(-1, 1, (n, 2)) * cfg.focus_spread
        focused = rng.random(n) < cfg.focus_fraction
    times = np.arange(steps) * cfg.dt
    poses = np.empty((steps, n, 4, 4))
    max_step = cfg.speed * 1.4 * cfg.dt
    for k, t in enumerate(times):
        if explore_left > 0:
            explore_left -= 1
            resample = rng.random(n) < 0.25
            explore_goal[resample] = xy(node) + rng.uniform(-1, 1, (int(resample.sum()), 2)) * (
                cfg.explore_radius)
            goal = explore_goal
            yaw = yaw + rng.normal(0.0, np.radians(12.0), n)
            if explore_left == 0:
                prev, target = node, _next_node(node, prev, grid, rng)
        else:
            delta = xy(target) - centre
            dist = float(np.linalg.norm(delta))
            if dist <= cfg.speed * cfg.dt:
                centre = xy(target).astype(float).copy()
                node = target
                explore_left = int(rng.integers(*cfg.explore_steps))
                explore_goal = pos.copy()
            else:
                centre = centre + delta / dist * cfg.speed * cfg.dt
            drift = 3.0 * np.sin(2 * np.pi * drift_freq * t + drift_phase)
            goal = centre + slot + drift
            yaw = yaw + rate * cfg.dt
        step = goal - pos
        norm = np.linalg.norm(step, axis=1, keepdims=True)
        pos = pos + step * np.minimum(1.0, max_step / np.maximum(norm, 1e-9))
        z = alt + 1.5 * np.sin(0.3 * t + drift_phase[:, 0])
        p = tilt + np.radians(4.0) * np.sin(0.4 * t + drift_phase[:, 1])
        if cfg.heading == "focus":
            yaw, p = _focus(centre + focus_offset - pos, z, focused, yaw, p,
                            np.radians(10.0) * np.sin(0.5 * t + drift_phase[:, 1]))
        for d in range(n):
            poses[k, d] = camera_pose(np.array([pos[d, 0], pos[d, 1], z[d]]), yaw[d], p[d])
    return times, poses


def grid_slots(cfg: SwarmConfig) -> np.ndarray:
    """float64 (N, 2): each drone's place in a grid formation, metres from its centre,
    row-major over ``grid_shape``, rows along the formation's heading."""
    rows, cols = cfg.grid_shape
    r, c = np.meshgrid(np.arange(rows) - (rows - 1) / 2, np.arange(cols) - (cols - 1) / 2,
                       indexing="ij")
    along, across = r.ravel() * cfg.spacing, c.ravel() * cfg.spacing
    h = np.radians(cfg.grid_yaw_deg)
    fwd, left = np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])
    return along[:, None] * fwd + across[:, None] * left


def grid_yaws(cfg: SwarmConfig, slots: np.ndarray) -> np.ndarray:
    """float64 (N,): each grid drone's camera heading (radians) for ``cfg.looks``."""
    h = np.radians(cfg.grid_yaw_deg)
    n = len(slots)
    if cfg.looks == "aligned":
        return np.full(n, h)
    if cfg.looks == "outward":  # away from the centre (the centre drone, if any: ahead)
        far = np.linalg.norm(slots, axis=1) > 1e-9
        return np.where(far, np.arctan2(slots[:, 1], slots[:, 0]), h)
    return h + np.arange(n) * (np.pi / 2)  # cross


def fly_grid(pitch: float, grid: tuple[tuple[int, int], tuple[int, int]], steps: int,
             cfg: SwarmConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A mapping flight: the formation's centre flies street to street (from a random
    intersection, never straight back) at ``speed``, the drones holding their grid slots
    (``grid_slots``) with a small drift, one altitude drawn for the flight, each camera
    on its ``looks`` heading at a pitch drawn from ``pitch_deg``."""
    n = cfg.num_drones
    (i_lo, j_lo), (i_hi, j_hi) = grid
    node = (int(rng.integers(i_lo, i_hi + 1)), int(rng.integers(j_lo, j_hi + 1)))
    prev = None
    target = _next_node(node, prev, grid, rng)
    centre = np.array(node, np.float64) * pitch
    slots = grid_slots(cfg)
    alt = float(rng.uniform(*cfg.altitude))
    tilt = np.radians(rng.uniform(*cfg.pitch_deg, n))
    yaw = grid_yaws(cfg, slots)
    drift_phase = rng.uniform(0, 2 * np.pi, (n, 3))
    times = np.arange(steps) * cfg.dt
    poses = np.empty((steps, n, 4, 4))
    for k, t in enumerate(times):
        left = cfg.speed * cfg.dt
        while left > 0:  # along the streets, turning at intersections
            goal = np.array(target, np.float64) * pitch
            delta = goal - centre
            dist = float(np.linalg.norm(delta))
            if dist <= left:
                centre, left = goal, left - dist
                prev, node = node, target
                target = _next_node(node, prev, grid, rng)
            else:
                centre, left = centre + delta / dist * left, 0.0
        drift = 1.0 * np.sin(0.3 * t + drift_phase[:, :2])
        pos = centre + slots + drift
        z = alt + 0.5 * np.sin(0.3 * t + drift_phase[:, 2])
        for d in range(n):
            poses[k, d] = camera_pose(np.array([pos[d, 0], pos[d, 1], z[d]]), yaw[d],
                                      tilt[d])
    return times, poses
