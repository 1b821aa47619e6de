"""The environment's configuration: every key with its type and default, the checks made
before anything is opened, the dataset and MAIN a config names, and the reward formula.

The table of keys with their meaning is ``EnvConfig``'s docstring (checked against its
fields by tests/test_env.py).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from main_env.data.degrade import DegradationConfig
from main_env.data.sensors import SensorNoise
from main_env.data.store import Dataset
from main_env.env.aligner import ALIGNERS, Aligner, aligner_of
from main_env.env.comm import LinkConfig
from main_env.env.world import WorldConfig
from main_env.errors import ConfigError

if TYPE_CHECKING:
    from main_env.models.main import MAIN

REWARDS = ("iou_gain", "iou")
REGIONS = ("degraded", "frame")
#: What a broken drone sends: non-finite values, zeros, or (``"stale"``) its own real
#: features from another timestep behind its current geometry (``World.carried``).
FAULT_KINDS = ("nan", "zero", "stale")
KEY_SOURCES = ("pooled", "learned")
#: The aligners a config names (``env/aligner.py``): MAIN's learned cross-drone matching
#: (the paper's, unregistered), the registered warp by pose and depth, or that warp
#: refined by MAIN's features.
ALIGNMENTS = tuple(ALIGNERS)
#: pose_noise of a registered swarm when none is given: 0.2 m / 0.2 degrees, the default
#: of V2X-ViT's and CoAlign's pose-error benchmarks.
DEFAULT_POSE_NOISE = (0.2, 0.2)
#: What a granted registered request brings back: the sender's whole feature map, or only
#: the cells its warp sends into the cells the receiver asked for.
SENDS = ("all", "needed")


@dataclass(frozen=True)
class EnvConfig:
    """Every configuration key of the environment (docs/environment.md tells more);
    tests/test_env.py checks this table against the fields:

    ==================  ============  ========================================================
    key                 default       meaning
    ==================  ============  ========================================================
    scenario            None          a Scenario, its name or module path (scenarios.py)
    data                None          dataset folder or ``Dataset``; None: the demo preset
    model               None          MAIN checkpoint stem or module; None: the shipped MAIN
    num_drones          None          2 .. the dataset's drones; None: all
    split               'train'       episodes drawn from: train, val, test or all
    max_cycles          None          steps per episode; None: the recorded length
    random_start        True          a shorter window starts at a random offset
    degraded_agents     1             a count, a probability in (0, 1) or a list of drones
    degradation         'noise'       noise, blur, blackout, fog, smudge; a tuple: drawn among
    degradation_size    (0.3, 0.6)    rectangle side range, fraction of the image side
    degradation_drift   0.0           pixels per step of the rectangle's random walk
    degradation_pool    8             rectangle variants per episode and drone; 0: fresh
    reward              'iou_gain'    iou_gain (over the local-only output) or iou
    reward_region       'degraded'    degraded (the rectangle; clean: whole frame) or frame
    lambda_bytes        0.0           reward cost per megabyte (10^6 bytes) received
    team_reward         False         every agent gets the mean reward
    single_request      False         Discrete(N) actions: ask one peer or none
    codec               'fp32'        feature codec: fp32, fp16 or int8
    key_codec           'fp16'        key codec
    key_grid            1             keys average-pooled to key_grid x key_grid
    key_source          'pooled'      pooled (features averaged) or learned (a key model)
    key_model           None          learned key model stem (needed with learned)
    bandwidth_budget    None          bytes an agent may receive per step (keys first)
    swarm_budget        None          bytes the swarm may move per step (keys first)
    swarm_replies       None          feature messages the swarm may move per step
    grant_order         'index'       receivers the swarm budgets serve first: index, random
    drop_prob           0.0           probability a granted feature message is lost
    gilbert_elliott     None          bursty losses: (p good>bad, p bad>good, loss g, loss b)
    link_model          None          a LinkModel or 'distance' (env/linkmodel.py)
    latency_steps       0             features arrive from this many steps earlier
    faulty_drones       ()            drones whose messages are broken; a count: drawn
    fault_kind          'nan'         nan, zero or stale: what a broken drone sends
    cache_mb            256.0         bound (MiB) on every cached MAIN result and frame
    precomputed         None          an alignment store (``main-env env precompute``)
    outcomes            None          an outcome table (``env precompute --outcomes``)
    strict_outcomes     False         a step the table cannot answer: True raises, False warns
    privileged_infos    False         ground truth in infos["privileged"] (analysis only)
    render_mode         None          'rgb_array' for ``render()``
    alignment           'learned'     an Aligner, or learned (MAIN's), pose or pose+learned
    pose_noise          None          (metres, degrees) pose error; None: (0.2, 0.2) if registered
    depth_noise         0.0           relative depth error of the depth cameras (registered)
    pose_noise_pool     8             pose draws per episode (registered); 0: fresh
    bad_pose_drones     0             drones per pose draw with a bad pose: count or range
    bad_pose_noise      (3.0, 5.0)    a bad pose's error range (metres and degrees alike)
    window_radius       8             pose+learned: search radius (cells) around the warp
    refine              'pnp'         pose+learned: pnp, window (learned) or pnp+window
    send                'all'         all (whole feature maps) or needed (pose: asked cells)
    observe_poses       False         registered: own_pose and peer_poses in the observation
    observe_feedback    False         registered: what each last reply did (env/feedback.py)
    need_map            None          registered: 'learned' or a need-map checkpoint
    ==================  ============  ========================================================
    """

    # a named configuration whose options fill in what the keywords leave (scenarios.py)
    scenario: Any = None  # a Scenario, a registered name or a module path MODULE:NAME
    data: str | os.PathLike | Dataset | None = None  # None: the cached `demo` preset
    model: str | os.PathLike | MAIN | None = None  # None: the shipped lite MAIN
    num_drones: int | None = None
    split: str = "train"
    max_cycles: int | None = None
    random_start: bool = True
    # A count, a probability in (0, 1), or a list of drone indices.
    degraded_agents: int | float | tuple[int, ...] | list[int] = 1
    degradation: str | tuple[str, ...] = "noise"  # a tuple: each rectangle's kind drawn
    degradation_size: tuple[float, float] = (0.3, 0.6)
    degradation_drift: float = 0.0  # pixels per step (random walk of the rectangle)
    degradation_pool: int = 8  # variants per (episode, drone), so caches warm up; 0: fresh
    reward: str = "iou_gain"
    reward_region: str = "degraded"
    lambda_bytes: float = 0.0  # reward penalty per megabyte received
    team_reward: bool = False
    single_request: bool = False
    codec: str = "fp32"
    key_codec: str = "fp16"
    key_grid: int = 1
    key_source: str = "pooled"  # pooled (encoder features averaged) or learned (a KeyNet)
    key_model: str | os.PathLike | None = None  # the KeyNet for learned (none ships yet)
    bandwidth_budget: float | None = None
    swarm_budget: float | None = None
    swarm_replies: int | None = None  # feature replies granted in the swarm per step
    grant_order: str = "index"  # or "random": the swarm budgets' order, drawn each step
    drop_prob: float = 0.0
    # bursty losses per ordered pair (comm.py): (p good->bad, p bad->good, loss good, bad)
    gilbert_elliott: tuple[float, float, float, float] | None = None
    # what a granted message meets, a plug-in: a LinkModel, or "distance" (linkmodel.py)
    link_model: Any = None
    latency_steps: int = 0
    # a tuple of drones, or a count drawn per episode situation among the clean drones
    faulty_drones: tuple[int, ...] | int = ()
    fault_kind: str = "nan"
    cache_mb: float = 256.0
    precomputed: str | os.PathLike | None = None  # an alignment store (`env precompute`)
    outcomes: str | os.PathLike | None = None  # an outcome table (`env precompute --outcomes`)
    # a step the table cannot answer: False warns once and runs live MAIN, True raises
    strict_outcomes: bool = False
    # ground truth copied into every agent's infos["privileged"], for analysis only: a
    # policy that reads it learns the answer (docs/environment.md, "What a drone knows")
    privileged_infos: bool = False
    render_mode: str | None = None
    # The registered swarm: how peers are aligned, and the drones' sensor errors.
    # an Aligner (env/aligner.py), or learned (the paper's MAIN), pose or pose+learned
    alignment: Any = "learned"
    pose_noise: tuple[float, float] | None = None  # (metres, degrees); None: 0.2, 0.2
    depth_noise: float = 0.0  # relative depth error (sigma) of the depth cameras
    pose_noise_pool: int = 8  # pose draws per episode (as degradation_pool); 0: fresh
    # drones per pose draw whose pose estimate is bad (a count or a (min, max) range), and
    # the range their error is drawn from (metres per axis and degrees per angle alike)
    bad_pose_drones: int | tuple[int, int] = 0
    bad_pose_noise: tuple[float, float] = (3.0, 5.0)
    window_radius: int = 8  # pose+learned: cells searched around the warp's prediction
    # pose+learned's correction: pnp (explicit refinement), window (MAIN's windowed volume
    # and learned smoothing) or pnp+window (models/registration.py REFINES)
    refine: str = "pnp"
    send: str = "all"  # all (the whole feature map) or needed (alignment="pose" only)
    observe_poses: bool = False  # registered: observations hold the broadcast pose estimates
    # registered: observations hold what each peer's last reply did (env/feedback.py)
    observe_feedback: bool = False
    # registered: the drones judge their dirty cells with a learned need map ("learned":
    # the shipped one, or a checkpoint path) instead of the noise detector (None)
    need_map: str | os.PathLike | None = None

    def degradation_config(self) -> DegradationConfig:
        kind = self.degradation
        return DegradationConfig(kind=kind if isinstance(kind, str) else tuple(kind),
                                 size=tuple(self.degradation_size))

    @property
    def aligner(self) -> Aligner:
        """The aligner ``alignment`` names or is, with ``pose+learned``'s options
        (``env/aligner.py``)."""
        return aligner_of(self.alignment, self.window_radius, self.refine)

    @property
    def registered(self) -> bool:
        """Whether the drones carry pose and depth sensors (the aligner reads them)."""
        return self.aligner.registered

    def link_config(self) -> LinkConfig:
        """The simulated link's part of this config (``env/comm.py``)."""
        return LinkConfig(codec=self.codec, key_codec=self.key_codec,
                          bandwidth_budget=self.bandwidth_budget,
                          swarm_budget=self.swarm_budget, drop_prob=self.drop_prob,
                          latency_steps=self.latency_steps,
                          swarm_replies=self.swarm_replies, grant_order=self.grant_order,
                          gilbert_elliott=None if self.gilbert_elliott is None
                          else tuple(self.gilbert_elliott), link_model=self.link_model)

    def world_config(self, model: MAIN) -> WorldConfig:
        """The recorded world's part of this config, on ``model``'s feature grid (a
        quarter of ``cache_mb`` bounds its frames; MAIN's results take the rest)."""
        return WorldConfig(self.split, self.num_drones, self.degradation_config(),
                           self.degraded_agents, self.degradation_pool,
                           self.degradation_drift, model.grid, model.no_match,
                           int(self.cache_mb * 0.25 * 2**20), self.sensor_noise(),
                           self.pose_noise_pool, self.bad_pose_range(),
                           tuple(float(v) for v in self.bad_pose_noise),
                           self.faulty_spec(), self.fault_kind)

    def faulty_spec(self) -> tuple[int, ...] | int:
        """``faulty_drones`` as the world takes it: a count, or a tuple of drones."""
        spec = self.faulty_drones
        if isinstance(spec, (int, np.integer)) and not isinstance(spec, bool):
            return int(spec)
        return tuple(int(d) for d in spec)

    @property
    def has_faults(self) -> bool:
        """Whether any drone's messages can be broken."""
        spec = self.faulty_spec()
        return spec > 0 if isinstance(spec, int) else bool(spec)

    def bad_pose_range(self) -> tuple[int, int]:
        """(min, max) drones per pose draw with a bad pose estimate."""
        spec = self.bad_pose_drones
        if isinstance(spec, (int, np.integer)) and not isinstance(spec, bool):
            return int(spec), int(spec)
        return int(spec[0]), int(spec[1])

    def sensor_noise(self) -> SensorNoise | None:
        """The drones' sensor errors of a registered swarm (None when unregistered)."""
        if not self.registered:
            return None
        metres, degrees = DEFAULT_POSE_NOISE if self.pose_noise is None else self.pose_noise
        return SensorNoise(position_m=metres, rotation_deg=degrees, depth_rel=self.depth_noise)


#: Options of the environment's link that a real link (the swarm runtime's) has no
#: counterpart for: budgets, latency and broken senders. Whether its losses are simulated
#: is the link model's to say (``LinkModel.simulated``).
SIMULATED_OPTIONS = ("bandwidth_budget", "swarm_budget", "swarm_replies", "latency_steps",
                     "faulty_drones")


def simulated_parts(cfg: EnvConfig) -> list[str]:
    """What of ``cfg``'s link only the environment simulates (empty: a real link can
    fly it): the options of ``SIMULATED_OPTIONS`` it sets, and its link model where that
    model is simulated (named by the keyword that chose it)."""
    out = [k for k in SIMULATED_OPTIONS if getattr(cfg, k) not in (None, 0, 0.0, (), [])]
    model = cfg.link_config().model
    if model.simulated:
        key = ("link_model" if cfg.link_model is not None else "gilbert_elliott"
               if cfg.gilbert_elliott is not None else "drop_prob")
        out.insert(0, key)
    return out


def config_keys() -> list[str]:
    return [f.name for f in fields(EnvConfig)]


def check(cfg: EnvConfig) -> None:
    """Reject a config whose values cannot work, before the dataset or MAIN is opened
    (the link's and the world's own fields are checked where they are used)."""
    if cfg.reward not in REWARDS:
        raise ConfigError(f"reward must be one of {REWARDS}, got {cfg.reward!r}")
    if cfg.reward_region not in REGIONS:
        raise ConfigError(f"reward_region must be one of {REGIONS}, got {cfg.reward_region!r}")
    if cfg.render_mode not in (None, "rgb_array"):
        raise ConfigError(f"render_mode must be None or 'rgb_array', got {cfg.render_mode!r}")
    if cfg.max_cycles is not None and (not isinstance(cfg.max_cycles, (int, np.integer))
                                       or cfg.max_cycles < 1):
        raise ConfigError(f"max_cycles must be a positive integer, got {cfg.max_cycles!r}")
    if cfg.fault_kind not in FAULT_KINDS:
        raise ConfigError(f"fault_kind must be one of {FAULT_KINDS}, got {cfg.fault_kind!r}")
    spec = cfg.faulty_drones
    if isinstance(spec, bool) or not (
            (isinstance(spec, (int, np.integer)) and spec >= 0)
            or (isinstance(spec, (tuple, list)) and all(
                isinstance(d, (int, np.integer)) and not isinstance(d, bool) for d in spec))):
        raise ConfigError(f"faulty_drones must be a tuple of drone indices or a count >= 0 "
                          f"(drawn per episode among the clean drones), got {spec!r}")
    if cfg.key_grid < 1:
        raise ConfigError(f"key_grid must be >= 1, got {cfg.key_grid}")
    if cfg.key_source not in KEY_SOURCES:
        raise ConfigError(f"key_source must be one of {KEY_SOURCES}, got {cfg.key_source!r}")
    if cfg.key_source == "learned" and cfg.key_grid != 1:
        raise ConfigError(f"key_grid {cfg.key_grid} pools the encoder's features; learned "
                          f"keys have their own size (the key model's key_dim): use "
                          f"key_grid=1 with key_source='learned'")
    if cfg.key_model is not None and cfg.key_source != "learned":
        raise ConfigError("key_model names a learned key model; set key_source='learned' "
                          "to use it")
    if cfg.cache_mb <= 0:
        raise ConfigError(f"cache_mb must be positive, got {cfg.cache_mb}")
    cfg.degradation_config()  # raises on an unknown kind or a bad size range
    for flag in ("strict_outcomes", "privileged_infos"):
        if not isinstance(getattr(cfg, flag), (bool, np.bool_)):
            raise ConfigError(f"{flag} must be True or False, got "
                              f"{getattr(cfg, flag)!r}")
    if cfg.strict_outcomes and cfg.outcomes is None:
        raise ConfigError("strict_outcomes=True makes an outcome table's misses errors; "
                          "give outcomes=TABLE too")
    _check_registration(cfg)


def check_budget(cfg: EnvConfig, n: int, key_message_bytes: int) -> None:
    """Refuse a per-agent budget below the N-1 keys every agent receives first."""
    keys = (n - 1) * key_message_bytes
    if cfg.bandwidth_budget is not None and 0 < cfg.bandwidth_budget < keys:
        raise ConfigError(f"bandwidth_budget {cfg.bandwidth_budget} bytes is below the "
                          f"{n - 1} keys every agent receives first ({keys} bytes); "
                          f"use 0 for keys only (no features) or at least {keys}")


def _check_registration(cfg: EnvConfig) -> None:
    aligner = aligner_of(cfg.alignment, cfg.window_radius, cfg.refine)
    if cfg.pose_noise is not None:
        pn = cfg.pose_noise
        if isinstance(pn, (str, bytes)) or not hasattr(pn, "__len__") or len(pn) != 2:
            raise ConfigError(f"pose_noise must be (metres, degrees), two numbers >= 0, got "
                              f"{pn!r}")
    if not isinstance(cfg.pose_noise_pool, (int, np.integer)) or isinstance(
            cfg.pose_noise_pool, bool) or cfg.pose_noise_pool < 0:
        raise ConfigError(f"pose_noise_pool must be an integer >= 0, got "
                          f"{cfg.pose_noise_pool!r}")
    if cfg.send not in SENDS:
        raise ConfigError(f"send must be one of {SENDS}, got {cfg.send!r}")
    if cfg.send == "needed" and not aligner.needed_replies:
        why = ("without poses a sender cannot know which of its cells land in the "
               "receiver's dirty ones" if not aligner.registered else
               "it reads the sender's features around the cells it fills, which a reply "
               "of the needed cells lacks" if aligner.reads_features else
               "it does not answer a request's cells alone")
        raise ConfigError(f"send='needed' needs alignment='pose' (an aligner that answers "
                          f"a request's cells alone), got alignment={aligner.name!r}: {why}")
    if not isinstance(cfg.observe_poses, (bool, np.bool_)):
        raise ConfigError(f"observe_poses must be True or False, got {cfg.observe_poses!r}")
    if cfg.observe_poses and not aligner.registered:
        raise ConfigError("observe_poses: the unregistered swarm knows no poses; set "
                          "alignment='pose' or 'pose+learned'")
    if not isinstance(cfg.observe_feedback, (bool, np.bool_)):
        raise ConfigError(f"observe_feedback must be True or False, got "
                          f"{cfg.observe_feedback!r}")
    if cfg.need_map is not None and not aligner.registered:
        raise ConfigError("need_map: the drones' dirty-cell estimate serves a registered "
                          "swarm (its needed requests, its refinement, what a sender "
                          "vouches for); set alignment='pose' or 'pose+learned'")
    if cfg.observe_feedback and not aligner.registered:
        raise ConfigError("observe_feedback reports what a registered reply did (its "
                          "alignment's confirmation, its share of the fused cells); the "
                          "unregistered swarm's MAIN fuses without one: set "
                          "alignment='pose' or 'pose+learned'")
    _check_bad_poses(cfg)
    if not aligner.registered:
        # the unregistered MAIN reads no pose or depth: noise there would silently do nothing
        if cfg.bad_pose_range()[1] > 0:
            raise ConfigError(f"bad_pose_drones applies to a registered swarm; "
                              f"alignment={aligner.name!r} reads no pose (set "
                              f"alignment='pose' or 'pose+learned' to use it)")
        if cfg.pose_noise is not None or cfg.depth_noise != 0:
            raise ConfigError(f"pose_noise and depth_noise apply to a registered swarm; "
                              f"alignment={aligner.name!r} reads no pose or depth (set "
                              f"alignment='pose' to use them)")
        return
    if cfg.precomputed is not None:
        raise ConfigError("precomputed alignment stores hold MAIN's learned alignments; a "
                          "registered alignment is computed from the drones' poses (drop "
                          "precomputed)")
    metres, degrees = DEFAULT_POSE_NOISE if cfg.pose_noise is None else cfg.pose_noise
    for name, v in (("pose_noise[0] (metres)", metres), ("pose_noise[1] (degrees)", degrees),
                    ("depth_noise", cfg.depth_noise)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
                or not np.isfinite(v) or v < 0:
            raise ConfigError(f"{name} must be a finite number >= 0, got {v!r}")


def _check_bad_poses(cfg: EnvConfig) -> None:
    spec = cfg.bad_pose_drones
    ints = (int, np.integer)
    ok = (isinstance(spec, ints) and not isinstance(spec, bool) and spec >= 0) or (
        isinstance(spec, (tuple, list)) and len(spec) == 2
        and all(isinstance(v, ints) and not isinstance(v, bool) for v in spec)
        and 0 <= spec[0] <= spec[1])
    if not ok:
        raise ConfigError(f"bad_pose_drones must be a count >= 0 or a range (min, max) of "
                          f"counts, got {spec!r}")
    lo_hi = cfg.bad_pose_noise
    if isinstance(lo_hi, (str, bytes)) or not hasattr(lo_hi, "__len__") or len(lo_hi) != 2 \
            or not all(isinstance(v, (int, float, np.integer, np.floating))
                       and not isinstance(v, bool) and np.isfinite(v) for v in lo_hi) \
            or not 0 <= lo_hi[0] <= lo_hi[1]:
        raise ConfigError(f"bad_pose_noise must be a range (min, max) of errors, "
                          f"0 <= min <= max (metres and degrees alike), got {lo_hi!r}")


def open_data(data: str | os.PathLike | Dataset | None) -> Dataset:
    """The dataset a config names (None: the demo preset, generated once and cached)."""
    if data is None:
        from main_env.data.generate import ensure_preset

        return Dataset(ensure_preset("demo"))
    return data if isinstance(data, Dataset) else Dataset(data)


def open_model(model: str | os.PathLike | MAIN | None) -> MAIN:
    """The MAIN a config names: a module (put in eval mode), a checkpoint stem, or None for
    the shipped one. Any other model is refused: the environment fuses with MAIN."""
    import torch

    from main_env.models.main import MAIN

    if isinstance(model, MAIN):
        return model.eval()
    if isinstance(model, torch.nn.Module):
        raise ConfigError(f"model is a {type(model).__name__}; the environment fuses with "
                          f"MAIN (pass a MAIN module or a MAIN checkpoint)")
    from main_env.models.checkpoint import load_checkpoint, shipped_checkpoint

    stem = shipped_checkpoint("main") if model is None else model
    loaded, _ = load_checkpoint(stem)
    if not isinstance(loaded, MAIN):
        raise ConfigError(f"model {stem} is a {loaded.variant} checkpoint; the environment "
                          f"fuses with MAIN")
    return loaded


def compute_reward(cfg: EnvConfig, frame, region, frame_local, region_local,
                   received, team: bool = True) -> np.ndarray:
    """The reward formula, the one place it is written (the ParallelEnv's step,
    ``BatchedSwarm`` and ``subset_rewards`` use it): the fused output's mIoU over
    ``reward_region``, less the local-only output's for ``iou_gain``, less
    ``lambda_bytes`` per megabyte (10^6 bytes) received; with ``team_reward`` every agent
    (the last axis) gets the mean. Arrays broadcast together. ``team=False`` gives each
    agent's own term (``subset_rewards``, which ranks one agent's requests)."""
    if cfg.reward_region == "degraded":
        value, base = region, region_local
    else:
        value, base = frame, frame_local
    score = value - base if cfg.reward == "iou_gain" else value
    reward = score - cfg.lambda_bytes * received / 1e6
    if team and cfg.team_reward:
        reward = np.broadcast_to(reward.mean(-1, keepdims=True), reward.shape).copy()
    return reward
