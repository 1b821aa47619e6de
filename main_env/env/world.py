"""The recorded world the environment plays back: which episode and window, which drones
have a degraded camera this episode and where, what each drone's camera shows at each
timestep, the labels, the degradation masks and the ground-truth coverage between views.

It knows nothing of agents, actions, links or rewards (the task, ``swarm_env.py``), and
nothing of MAIN beyond the size of its feature grid. Every camera frame the environment
can show has a ``FrameKey``; the image a key names is a pure function of it, so MAIN's
results can be cached and precomputed per key (``perception.py``, ``precompute.py``).

    world = World(dataset, WorldConfig(split="test", num_drones=6, ...))
    world.start(rng, max_cycles=16, random_start=True)
    key = world.frame_key(d, world.t)          # what drone d's camera shows now
    img = world.image(key)                     # uint8 (H, W, 3), degraded if the key says
    world.labels(world.t)                      # uint8 (N, H, W) semantic ids
    world.coverage(world.t, world.t)           # float32 (N, N-1) ground-truth coverage
    world.sensor(key, world.pose_draw)         # SensorRecord: what drone d has on board
    done = world.advance()

In a registered swarm (``sensor_noise`` given) each episode also draws a *pose draw*
(``pose_pool`` variants per episode, as the degradation pool; 0: a fresh one every
episode): the drones' pose and depth errors are a pure function of (episode, draw,
drone, timestep), so one draw is one independent error per drone and timestep, and a
cached or tabulated result can name the errors it was computed with.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from main_env import metrics
from main_env.config import derive_rng, stable_hash
from main_env.data.correspond import cell_centres, covered_cells, episode_motion
from main_env.data.degrade import DegradationConfig, Rect, apply, sample_rect
from main_env.data.schema import Frame, SensorRecord
from main_env.data.sensors import SensorNoise, perturb_pose, sensor_record
from main_env.data.store import Dataset, Episode
from main_env.env.cache import ByteLRU
from main_env.errors import ConfigError
from main_env.models.registration import cell_stride


class FrameKey(NamedTuple):
    """Names one camera frame the environment can show. Clean frames have
    ``degradation`` None (and no variant or rectangle); a degraded frame's noise is a pure
    function of its key."""

    episode: str
    t: int
    drone: int
    degradation: str | None = None  # the degradation kind, None for the clean camera
    variant: int | None = None  # the episode's pool variant of the drone's rectangle
    rect: tuple[int, int, int, int] | None = None  # (y0, x0, y1, x1) pixels

    @property
    def degraded(self) -> bool:
        return self.degradation is not None


def window(num_steps: int, max_cycles: int | None, random_start: bool) -> tuple[int, bool]:
    """An episode window's length in a recording of ``num_steps``, and whether it may
    start later than the first step (``World.start`` draws where; an outcome table of
    first steps answers only windows that cannot)."""
    length = num_steps if max_cycles is None else min(max_cycles, num_steps)
    return length, bool(random_start and length < num_steps)


@dataclass(frozen=True)
class WorldConfig:
    """What a ``World`` plays back: the ``split``'s episodes with ``num_drones`` drones
    (None: the dataset's), the ``degradation`` of the ``degraded_agents`` (a count,
    probability or list), ``pool`` rectangle variants per episode and drone (0: fresh)
    drifting ``drift`` pixels a step; MAIN's feature ``grid`` (rows, cols) and no-match
    class ``no_match``, on whose cells ground-truth coverage is counted; ``cache_bytes``
    for recorded and degraded frames; a registered swarm's ``sensor_noise`` (None:
    unregistered) and ``pose_pool`` pose draws per episode (0: fresh)."""

    split: str
    num_drones: int | None
    degradation: DegradationConfig
    degraded_agents: object
    pool: int
    drift: float
    grid: tuple[int, int]
    no_match: int
    cache_bytes: int
    sensor_noise: SensorNoise | None = None
    pose_pool: int = 8
    # how many drones of a pose draw have a bad pose estimate, (min, max), and the range
    # of their error (metres and degrees alike, one level drawn per bad drone)
    bad_pose_drones: tuple[int, int] = (0, 0)
    bad_pose_noise: tuple[float, float] = (3.0, 5.0)
    # drones whose messages are broken: a tuple of drones, or a count drawn per episode
    # situation among the clean drones; and what they send (FAULT_KINDS)
    faulty: tuple[int, ...] | int = ()
    fault_kind: str = "nan"


#: How far from the step a ``"stale"`` sender's features come from: a distance drawn per
#: episode situation and faulty drone, in recorded steps, before the step where the
#: recording has them, else after it.
STALE_STEPS = (8, 16)


class World:
    """The recorded swarm, one episode at a time (see the module docstring)."""

    def __init__(self, dataset: Dataset, config: WorldConfig,
                 frames: ByteLRU | None = None) -> None:
        self.dataset = dataset
        self.config = cfg = config
        self.episodes = dataset.split(cfg.split)
        have = min(e.num_drones for e in self.episodes)
        n = have if cfg.num_drones is None else cfg.num_drones
        if not isinstance(n, (int, np.integer)) or not 2 <= n <= have:
            raise ConfigError(f"num_drones must be an integer in 2..{have} (the dataset's "
                              f"drones), got {n!r}")
        self.n = int(n)
        if cfg.bad_pose_drones[1] > self.n:
            raise ConfigError(f"bad_pose_drones {cfg.bad_pose_drones} exceeds the swarm's "
                              f"{self.n} drones")
        self.h, self.w = dataset.height, dataset.width
        self.degradation = cfg.degradation
        self.degraded_agents = cfg.degraded_agents
        self.pool = cfg.pool
        self.drift = cfg.drift
        self.grid = cfg.grid
        self.no_match = cfg.no_match
        self.cache_bytes = cfg.cache_bytes
        # Recorded timesteps, degraded images and ground-truth correspondences (and the
        # environment's per-job scores) share one bound; ``frames``: another world's of
        # the same recording and configuration (the copies of a batched swarm share one).
        self.frames = ByteLRU(cfg.cache_bytes) if frames is None else frames
        self.episode: Episode | None = None
        self.episode_index = -1
        self.t0 = self.t = self.length = self.cycle = 0
        self.degraded: set[int] = set()
        self.variant: dict[int, int] = {}
        self._configuration = self._degraded_mask = None  # (memos, see their properties)
        self.rects: dict[int, Rect] = {}
        # A registered swarm's sensor errors (None: unregistered, poses play no part).
        self.sensor_noise = cfg.sensor_noise
        self.pose_pool = cfg.pose_pool
        self.pose_draw: int | None = None
        # a learned need map (``models.needmap.NeedMap``) the drones judge their dirty
        # cells with (None: ``sensors.dirt_estimate``); set by the environment
        self.need_map = None

    # ------------------------------------------------------------------ episodes
    def start(self, rng: np.random.Generator, max_cycles: int | None,
              random_start: bool) -> None:
        """Draw an episode, its window, its degraded drones and their rectangles from
        ``rng`` (in that order), and put the cursor at the window's first step."""
        self.episode_index = int(rng.integers(len(self.episodes)))
        ep = self.episodes[self.episode_index]
        self.use_episode(ep)
        length, shifts = window(ep.num_steps, max_cycles, random_start)
        start = int(rng.integers(0, ep.num_steps - length + 1)) if shifts else 0
        self.t0, self.t, self.length, self.cycle = start, start, length, 0
        degraded = self._pick_degraded(rng)
        self.configure({d: (int(rng.integers(self.pool)) if self.pool > 0
                            else int(rng.integers(2**62)))
                        for d in degraded})
        rng.integers(2**31)  # the stream's place of a retired drift seed: same episodes

    def configure(self, variants: dict[int, int]) -> None:
        """Degrade exactly the drones of ``variants`` ({drone: pool variant}) in the
        current episode (``start`` draws them; the outcome-table builder walks them all)."""
        self.degraded = set(variants)
        self.variant = dict(variants)
        self.rects = {d: self._pool_rect(d, v) for d, v in variants.items()}

    @property
    def registered(self) -> bool:
        return self.sensor_noise is not None

    def draw_pose(self, rng: np.random.Generator) -> None:
        """Draw this episode's pose draw (registered swarms only; one draw from ``rng``,
        none otherwise, so an unregistered episode's stream is unchanged)."""
        if self.registered:
            self.pose_draw = (int(rng.integers(self.pose_pool)) if self.pose_pool > 0
                              else int(rng.integers(2**62)))

    @property
    def configuration(self) -> tuple[tuple, ...]:
        """The degraded drones and their pool variants, ((drone, variant), ...) sorted,
        and in a registered swarm the pose draw last, as ("pose", draw). (Kept until
        ``configure`` replaces ``variant`` or the pose draw changes: a batched step reads
        it for every copy.)"""
        memo = self._configuration
        if memo is not None and memo[0] is self.variant and memo[1] == self.pose_draw:
            return memo[2]
        deg = tuple(sorted(self.variant.items()))
        value = deg + (("pose", self.pose_draw),) if self.registered else deg
        self._configuration = (self.variant, self.pose_draw, value)
        return value

    def degraded_mask(self) -> np.ndarray:
        """bool (N,): which drones' cameras are degraded this episode (one array until
        ``configure`` replaces ``degraded``: do not write to it)."""
        memo = self._degraded_mask
        if memo is None or memo[0] is not self.degraded:
            mask = np.zeros(self.n, bool)
            mask[list(self.degraded)] = True
            self._degraded_mask = memo = (self.degraded, mask)
        return memo[1]

    def set_configuration(self, config: tuple[tuple, ...]) -> None:
        """Make ``config`` (as ``configuration`` names it) the current one."""
        self.configure({d: v for d, v in config if d != "pose"})
        if self.registered:
            self.pose_draw = next(v for d, v in config if d == "pose")

    # ------------------------------------------------------------------ broken senders
    def _situation_rng(self, what: str) -> np.random.Generator:
        """A stream that is a pure function of the episode and its current configuration
        (the degraded drones, their variants and the pose draw): what a broken sender
        does is fixed per episode situation, so an outcome table that walks the
        configurations holds it."""
        return derive_rng(stable_hash((self.episode.name, what, self.configuration)), 0)

    @property
    def faulty(self) -> frozenset[int]:
        """The drones whose messages are broken in the current situation: the config's
        drones, or a count drawn among the drones not degraded (``_situation_rng``)."""
        spec = self.config.faulty
        if not isinstance(spec, (int, np.integer)) or isinstance(spec, bool):
            return frozenset(int(d) for d in spec)
        memo = (self.episode.name, self.configuration)
        if getattr(self, "_faulty_memo", (None,))[0] != memo:
            clean = [d for d in range(self.n) if d not in self.degraded] or list(range(self.n))
            pick = self._situation_rng("faulty").choice(clean, min(int(spec), len(clean)),
                                                        replace=False)
            self._faulty_memo = (memo, frozenset(int(d) for d in pick))
        return self._faulty_memo[1]

    def fault(self, drone: int) -> str | None:
        """What ``drone``'s messages suffer in the current situation (None: nothing)."""
        return self.config.fault_kind if drone in self.faulty else None

    def carried(self, drone: int, t: int) -> FrameKey | None:
        """The frame whose features ``drone``'s message from ``t`` carries when it differs
        from its camera's at ``t``: a ``"stale"`` sender's own frame from ``STALE_STEPS``
        away (before ``t`` where the recording has it, else after); None otherwise."""
        if self.fault(drone) != "stale":
            return None
        lo, hi = STALE_STEPS
        r = derive_rng(stable_hash((self.episode.name, "stale", self.configuration)), drone)
        off = int(r.integers(lo, hi + 1))
        last = self.episode.num_steps - 1
        src = t - off if t - off >= 0 else min(t + off, last)
        if src == t:  # a recording too short to reach: its farthest frame
            src = 0 if t > last / 2 else last
        return self.frame_key(drone, src)

    def use_episode(self, ep: Episode) -> None:
        """Make ``ep`` current without drawing anything (the precompute walks episodes)."""
        self.episode = ep

    def rewind(self) -> None:
        """Back to the window's first step, in the same episode with the same draws."""
        self.t, self.cycle = self.t0, 0

    def advance(self) -> bool:
        """One step on; True when the window is over (the cursor then stays on its last
        recorded frame, which the final observation shows)."""
        self.t += 1
        self.cycle += 1
        done = self.cycle >= self.length
        if done:
            self.t -= 1
        return done

    @property
    def last_t(self) -> int:
        """The window's current frame, never past its end."""
        return min(self.t, self.t0 + self.length - 1)

    def _pick_degraded(self, rng) -> set[int]:
        spec = self.degraded_agents
        if isinstance(spec, (list, tuple)):
            bad = [d for d in spec if not isinstance(d, (int, np.integer)) or not 0 <= d < self.n]
            if bad:
                raise ConfigError(f"degraded_agents lists {bad}, expected drone indices in "
                                  f"0..{self.n - 1}")
            return set(int(d) for d in spec)
        if isinstance(spec, float) and 0.0 < spec < 1.0:
            return set(np.flatnonzero(rng.random(self.n) < spec).tolist())
        if isinstance(spec, (int, np.integer)) and 0 <= spec <= self.n:
            return set(rng.choice(self.n, int(spec), replace=False).tolist())
        raise ConfigError(f"degraded_agents must be a count in 0..{self.n}, a probability in "
                          f"(0, 1) or a list of drone indices, got {spec!r}")

    # ------------------------------------------------------------------ frame keys
    def _pool_rect(self, d: int, variant: int) -> Rect:
        """The degradation rectangle of drone ``d``'s pool ``variant`` in this episode."""
        r = derive_rng(stable_hash(self.episode.name), d, variant)
        return sample_rect(r, self.h, self.w, self.degradation)

    def pool_kind(self, d: int, variant: int) -> str:
        """The degradation kind of drone ``d``'s pool ``variant`` in this episode: the
        config's one kind, or one drawn among its kinds (a stream of its own, so the
        rectangles are those of a single kind)."""
        kinds = self.degradation.kinds
        if len(kinds) == 1:
            return kinds[0]
        r = derive_rng(stable_hash((self.episode.name, "kind")), d, variant)
        return kinds[int(r.integers(len(kinds)))]

    def _degraded_key(self, d: int, t: int, variant: int, rect: Rect) -> FrameKey:
        return FrameKey(self.episode.name, t, d, self.pool_kind(d, variant), variant,
                        (int(rect.y0), int(rect.x0), int(rect.y1), int(rect.x1)))

    def frame_key(self, d: int, t: int) -> FrameKey:
        """What drone ``d``'s camera shows at ``t`` of this episode."""
        if d in self.degraded:
            return self._degraded_key(d, t, self.variant[d], self.rect(d, t))
        return FrameKey(self.episode.name, t, d)

    def frame_keys(self, d: int, t: int) -> list[FrameKey]:
        """Every frame key drone ``d`` can show at ``t`` of the current episode (clean, and
        each pool variant's degraded frame where the config can degrade it; drift 0)."""
        spec, pool = self.degraded_agents, self.pool
        if isinstance(spec, (list, tuple)):
            clean, degraded = d not in spec, d in spec
        elif isinstance(spec, (int, np.integer)) and not isinstance(spec, bool):
            clean, degraded = spec < self.n, spec > 0
        else:
            clean = degraded = True
        keys = [FrameKey(self.episode.name, t, d)] if clean else []
        if degraded:
            keys += [self._degraded_key(d, t, v, self._pool_rect(d, v)) for v in range(pool)]
        return keys

    def pool_keys(self, d: int, t: int) -> list[FrameKey]:
        """Drone ``d``'s clean frame key at ``t`` and each pool variant's degraded one
        (whether or not the config can degrade ``d``; drift 0)."""
        return [FrameKey(self.episode.name, t, d)] + [
            self._degraded_key(d, t, v, self._pool_rect(d, v)) for v in range(self.pool)]

    def can_coexist(self, key_a: FrameKey, key_b: FrameKey) -> bool:
        """Whether two drones' frame keys can appear in one episode (two degraded frames
        only where the config can degrade more than one drone)."""
        if not key_a.degraded or not key_b.degraded:
            return True
        spec = self.degraded_agents
        if isinstance(spec, (int, np.integer)) and not isinstance(spec, bool):
            return spec >= 2
        return True

    def rect(self, d: int, t: int) -> Rect:
        """Degraded drone ``d``'s rectangle at ``t`` (drifting if the config says)."""
        rect = self.rects[d]
        if self.drift <= 0 or t == self.t0:
            return rect
        # A deterministic random walk from the episode start (pure function of t).
        steps = t - self.t0
        r = derive_rng(stable_hash((self.episode.name, d, self.variant[d])), 9)
        walk = np.cumsum(r.normal(0, self.drift, (steps, 2)), 0)[-1]
        return rect.shifted(int(round(walk[0])), int(round(walk[1])), self.h, self.w)

    # ------------------------------------------------------------------ what is seen
    def timestep(self, t: int) -> dict:
        """All drones' recorded arrays at t (rgb, semantic, depth, instance), cached."""
        key = ("ts", self.episode.name, t)
        hit = self.frames.get(key)
        if hit is None:
            hit = self.episode.timestep(t)
            self.frames.put(key, hit)
        return hit

    def positions(self, t: int) -> np.ndarray:
        """float64 (N, 3): every drone's true position at ``t``, metres (world frame)."""
        return np.asarray(self.episode.poses[t, :self.n, :3, 3], np.float64)

    def rgb(self, t: int) -> np.ndarray:
        """uint8 (N, H, W, 3): every drone's camera at ``t``, read alone (a step that looks
        its scores up needs no labels, depth or instances), cached."""
        key = ("rgb", self.episode.name, t)
        hit = self.frames.get(key)
        if hit is None:
            hit = self.episode.timestep(t, ("rgb",))["rgb"]
            self.frames.put(key, hit)
        return hit

    def labels(self, t: int) -> np.ndarray:
        """uint8 (N, H, W): every drone's semantic class ids at ``t``."""
        return self.timestep(t)["semantic"]

    def gt_frame(self, t: int, d: int) -> Frame:
        """Drone ``d``'s recorded frame at ``t`` (ground truth: depth, pose, labels)."""
        arr = self.timestep(t)
        ep = self.episode
        return Frame(arr["rgb"][d], arr["depth"][d], arr["semantic"][d], arr["instance"][d],
                     ep.poses[t, d], ep.intrinsics[d], float(ep.times[t]))

    def sensor(self, key: FrameKey, draw: int) -> SensorRecord:
        """What the drone of ``key`` has on board at its timestep under pose draw ``draw``:
        its camera image (degraded if the key says), its depth and pose estimate with
        this world's ``sensor_noise`` (``data/sensors.py``; the dirty rectangle reaches
        the image alone); a pure function of (key, draw), cached."""
        if not self.registered:
            raise ConfigError("sensor records need a registered swarm (sensor_noise)")
        cache = ("sensor", key, draw)
        hit = self.frames.get(cache)
        if hit is None:
            hit = sensor_record(self.gt_frame(key.t, key.drone), self.image(key),
                                self.noise_of(key.drone, draw), self._sensor_rng(key, draw))
            if self.need_map is not None:  # the drone's own learned estimate, on board
                hit = dataclasses.replace(hit, need=self.need_map(
                    hit.rgb, cell_stride(self.h, self.grid)))
            self.frames.put(cache, hit)
        return hit

    def _sensor_rng(self, key: FrameKey, draw: int) -> np.random.Generator:
        return derive_rng(stable_hash((self.episode.name, "sensor", int(draw))), key.drone,
                          key.t)

    def pose_estimate(self, key: FrameKey, draw: int) -> np.ndarray:
        """float64 (4, 4): ``sensor(key, draw).pose``, the same draws (a sensor record's
        first six), from the episode's poses alone: what a pose broadcast needs, without
        reading the frame's images and depth."""
        if not self.registered:
            raise ConfigError("pose estimates need a registered swarm (sensor_noise)")
        return perturb_pose(self.episode.poses[key.t, key.drone],
                            self.noise_of(key.drone, draw), self._sensor_rng(key, draw))

    def bad_poses(self, draw: int) -> dict[int, float]:
        """{drone: error level} of the drones whose pose estimate is bad under this
        episode's pose draw ``draw`` (``bad_pose_drones``; none by default): how many and
        which are drawn per draw, and each one's level (metres per axis and degrees per
        angle) from ``bad_pose_noise``; a pure function of (episode, draw)."""
        lo, hi = self.config.bad_pose_drones
        if hi <= 0:
            return {}
        r = derive_rng(stable_hash((self.episode.name, "bad-pose", int(draw))), 0)
        count = int(r.integers(lo, hi + 1))
        drones = r.choice(self.n, count, replace=False)
        levels = r.uniform(*self.config.bad_pose_noise, count)
        return {int(d): float(v) for d, v in zip(drones, levels, strict=True)}

    def noise_of(self, drone: int, draw: int) -> SensorNoise:
        """Drone ``drone``'s sensor errors under pose draw ``draw``: the swarm's
        ``sensor_noise``, or a bad pose estimate's level (``bad_poses``)."""
        level = self.bad_poses(draw).get(drone)
        if level is None:
            return self.sensor_noise
        return SensorNoise(level, level, self.sensor_noise.depth_rel)

    def images(self, t: int, drones: list[int], out: np.ndarray | None = None) -> np.ndarray:
        """uint8 (len(drones), H, W, 3): the cameras of ``drones`` at ``t`` (each as
        ``image`` gives it), the recorded frames with the dirty ones written over them;
        into ``out`` where given, else a fresh array."""
        # mode="clip": numpy buffers ``out`` under the default "raise" (drones are valid)
        out = np.take(self.rgb(t), drones, axis=0, out=out, mode="clip")
        for j, d in enumerate(drones):
            if d in self.degraded:
                out[j] = self.image(self.frame_key(d, t))
        return out

    def image(self, key: FrameKey) -> np.ndarray:
        """The camera image a frame key names: uint8 (H, W, 3), degraded if the key says.

        The noise of a degraded frame is a pure function of its key."""
        rgb = self.rgb(key.t)[key.drone]
        if not key.degraded:
            return rgb
        hit = self.frames.get(("img", key))
        if hit is None:
            # seeded by the key's fields as a plain tuple (the seed of every recorded
            # figure; a NamedTuple's repr would name its fields)
            hit, _ = apply(rgb, Rect(*key.rect), self.degradation.of_kind(key.degradation),
                           derive_rng(stable_hash(tuple(key)), 10))
            self.frames.put(("img", key), hit)
        return hit

    def mask(self, d: int, t: int) -> np.ndarray:
        """bool (H, W): drone ``d``'s degraded rectangle at ``t`` (all False if clean)."""
        if d not in self.degraded:
            return np.zeros((self.h, self.w), bool)
        return self.rect(d, t).mask(self.h, self.w)

    def key_mask(self, key: FrameKey) -> np.ndarray:
        """bool (H, W): the degraded rectangle a frame key names (all False if clean);
        equal to ``mask(key.drone, key.t)`` for the keys ``frame_key`` makes."""
        if not key.degraded:
            return np.zeros((self.h, self.w), bool)
        return Rect(*key.rect).mask(self.h, self.w)

    def coverage(self, t: int, t_send: int) -> np.ndarray:
        """float32 (N, N-1): share of each degraded drone's degraded cells (at ``t``) that
        each peer's view (at ``t_send``, peers in ascending order) covers, from
        ground-truth correspondences; zeros for clean drones."""
        out = np.zeros((self.n, self.n - 1), np.float32)
        for a in self.degraded:
            seen = self.peer_cells(t, t_send, a)
            if seen.shape[1]:
                out[a] = seen.mean(1)
        return out

    def peer_cells(self, t: int, t_send: int, a: int) -> np.ndarray:
        """bool (N-1, M): which of drone ``a``'s M degraded cells (at ``t``, the cells'
        centre pixels) each peer's view at ``t_send`` covers (a true correspondence),
        peers in ascending order; ground truth, cached per pair of views."""
        n, ep = self.n, self.episode
        stride = cell_stride(self.h, self.grid)
        mask = cell_centres(self.mask(a, t), stride)
        out = np.zeros((n - 1, int(mask.sum())), bool)
        if not mask.any():
            return out
        for k, b in enumerate(j for j in range(n) if j != a):
            key = ("cov", ep.name, t, a, t_send, b)
            seen = self.frames.get(key)
            if seen is None:
                seen = covered_cells(self.gt_frame(t, a), self.gt_frame(t_send, b),
                                     episode_motion(ep, t, t_send), stride)
                self.frames.put(key, seen)
            out[k] = seen[mask]
        return out

    def scores(self, jobs: list, segment: Callable[[list], list]) -> np.ndarray:
        """float64 (len(jobs), 2): the mIoU over the whole frame and over the receiver's
        degraded rectangle (the whole frame for a clean camera) of each job's
        segmentation, from the labels at the jobs' timestep. ``jobs`` are hashable records
        with a ``receiver`` FrameKey; ``segment`` maps a list of them to their label
        predictions and is called only for jobs not yet scored (scores are cached)."""
        out = np.empty((len(jobs), 2))
        todo = []
        for i, job in enumerate(jobs):
            hit = self.frames.get(("score", job))
            if hit is None:
                todo.append(i)
            else:
                out[i] = hit
        if todo:
            got = self.score_predictions([jobs[i].receiver for i in todo],
                                         np.stack(segment([jobs[i] for i in todo])))
            for k, i in enumerate(todo):
                out[i] = got[k]
                self.frames.put(("score", jobs[i]), out[i].copy())
        return out

    def score_predictions(self, receivers: list[FrameKey], preds: np.ndarray) -> np.ndarray:
        """float64 (M, 2): frame and region mIoU (as ``scores``) of label predictions
        ``preds`` (M, H, W) made for the frames ``receivers`` name: what the swarm
        runtime's scorer applies to the segmentations its drones publish."""
        labels = np.stack([self.labels(k.t)[k.drone] for k in receivers])
        region = np.stack([self.key_mask(k) for k in receivers])
        region[~region.any(axis=(1, 2))] = True  # clean cameras: the whole frame
        frame = np.nan_to_num(metrics.mean_iou(metrics.batch_confusion(preds, labels)))
        reg = np.nan_to_num(metrics.mean_iou(metrics.batch_confusion(preds, labels, region)))
        return np.stack([frame, reg], 1)

    def scored(self, job) -> bool:
        """Whether ``job``'s scores are cached (a step needing it decodes nothing)."""
        return self.frames.get(("score", job)) is not None

    def fresh_cache(self) -> None:
        """An empty frame cache of the same bound (after unpickling: caches are pure
        functions of their keys and are recomputed)."""
        self.frames = ByteLRU(self.cache_bytes)
