"""Outcome tables: every score a step can produce, computed once, then looked up.

With a degradation pool, a fixed rectangle and a fixed MAIN, the environment's randomness
is finite. Per recorded timestep it is the *configuration* (which drones are degraded,
with which pool variant), the latency *lag* of the features that arrive, and per agent
the subset of peers whose features are delivered (requests, budgets and drops only ever
choose a subset). An outcome table holds, per episode, the frame and reward-region mIoU of
the segmentation of every (timestep, lag, configuration, receiver, delivered subset), and
the ground-truth coverage of every (timestep, lag, configuration), and the keys the
observations hold; an environment made
with ``outcomes=ROOT`` looks them up instead of running MAIN. Rewards, bytes and the other
infos are computed as always from these, so a step with a table is the step without it
(``tests/test_outcomes.py`` checks bit-identity). A job the table cannot answer (another
episode, a configuration or lag it was not built for) runs live and is counted in
``OutcomeTable.misses``.

Layout: ``ROOT/outcomes.json`` (what the table was made with: MAIN fingerprint, dataset
checksums and every config field the scores depend on) and per episode
``EP.rows.npy`` int32 (T, L+1, C, N, 2^(N-1)): the row of ``EP.scores.npy`` float64
(U, 2) (frame mIoU, region mIoU) of each outcome, -1 where the lag reaches before the
recording; ``EP.coverage.npy`` float32 (T, L+1, C, N, N-1); ``EP.keys.npy`` float32
(T, N, pool+1, D), every drone's pooled key, clean and per pool variant (so observations
need no encoder either); ``EP.outcomes.json`` (the arrays' sha256, written last: an
episode without it is rebuilt on resume). Subset bit k
is the receiver's k-th peer in ascending drone order, as in an action.
"""

from __future__ import annotations

import itertools
import os
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from main_env.data.sensors import dirt_estimate, dirty_cells
from main_env.env.actions import peer_order
from main_env.env.aligner import ALIGNERS, PoseLearned
from main_env.env.perception import Job, sent_messages
from main_env.env.precompute import (
    claim_folder,
    dataset_fingerprint,
    identity_diff,
    kind_identity,
    model_fingerprint,
)
from main_env.env.world import window
from main_env.errors import ConfigError, DatasetError
from main_env.files import atomic_write_json, read_json, sha256_file
from main_env.models.registration import cell_stride

TABLE = "outcomes.json"
FORMAT = "main-env-outcomes"
VERSION = 2  # 2: the observation keys
ARRAYS = ("rows", "scores", "coverage", "keys")
# Identity fields a table records only when they differ from these (a pooled-key table's
# identity is the one tables had before learned keys existed); compared with them filled in.
IDENTITY_DEFAULTS = {"key_source": "pooled", "key_model": None, "alignment": "learned",
                     "pose_noise": None, "depth_noise": 0.0, "pose_noise_pool": None,
                     "window_radius": None, "send": "all", "refine": "pnp", "depth": None,
                     "bad_pose_drones": None, "bad_pose_noise": None, "need_map": None,
                     "aligner": None}


def table_identity(env) -> dict:
    """Every field an outcome table must share with an environment to answer its steps:
    the scores depend on MAIN, the recording, the codec, the degradation and its pool,
    who can be degraded, the latency and the broken drones, the keys on the key grid;
    the reward's own settings
    (reward, region, lambda_bytes, budgets, drops, team reward) are applied on top."""
    cfg = env.config
    spec = cfg.degraded_agents
    return {"format": FORMAT, "version": VERSION,
            "model": model_fingerprint(env.model), "dataset": dataset_fingerprint(env.dataset),
            "num_drones": env.n, "image": [env.h, env.w], "codec": cfg.codec,
            "degradation": kind_identity(cfg.degradation),
            "degradation_size": [float(v) for v in cfg.degradation_size],
            "degradation_pool": cfg.degradation_pool,
            "degraded_agents": sorted(int(d) for d in spec) if isinstance(spec, (list, tuple))
            else int(spec),
            "latency_steps": int(cfg.latency_steps), "key_grid": int(cfg.key_grid),
            "faulty_drones": cfg.faulty_spec() if isinstance(cfg.faulty_spec(), int)
            else sorted(cfg.faulty_spec()),
            "fault_kind": cfg.fault_kind if cfg.has_faults else None,
            **({"key_source": "learned", "key_model": env.key_model_id}
               if cfg.key_source == "learned" else {}),
            **(_registration_identity(env) if cfg.registered else {})}


def _registration_identity(env) -> dict:
    """A registered swarm's identity fields: the alignment, the sensor errors drawn and
    what a sender's depth holds ("vouched": the depth camera everywhere but under the
    sender's own dirt estimate; a table without the field had no depth under the true
    rectangle, and is refused)."""
    noise = env.config.sensor_noise()
    aligner = env.config.aligner
    return {"alignment": aligner.name, "depth": "vouched",
            **({"aligner": {"class": f"{type(aligner).__module__}.{type(aligner).__qualname__}",
                            **aligner.describe()}}
               if type(aligner) not in ALIGNERS.values() else {}),
            "pose_noise": [float(noise.position_m), float(noise.rotation_deg)],
            "depth_noise": float(noise.depth_rel),
            "pose_noise_pool": int(env.config.pose_noise_pool),
            **({"window_radius": aligner.window_radius} if isinstance(aligner, PoseLearned)
               else {}),
            **({"refine": aligner.refine} if isinstance(aligner, PoseLearned)
               and aligner.refine != "pnp" else {}),
            **({"send": "needed"} if env.config.send == "needed" else {}),
            **({"bad_pose_drones": list(env.config.bad_pose_range()),
                "bad_pose_noise": [float(v) for v in env.config.bad_pose_noise]}
               if env.config.bad_pose_range()[1] > 0 else {}),
            **({"need_map": env.world.need_map.digest} if env.world.need_map is not None
               else {})}


#: Whose request subsets a table holds: every drone's, or only of those needing help.
ASKERS = ("all", "needing")


def _arrays(ident: dict) -> tuple[str, ...]:
    """The arrays an episode of a table with identity ``ident`` holds (learned keys come
    with the drones' queries)."""
    learned = ident.get("key_source", IDENTITY_DEFAULTS["key_source"]) == "learned"
    out = ARRAYS + ("queries",) if learned else ARRAYS
    # send="needed": each reply's size depends on the cells it fills
    out = out + ("cells",) if ident.get("send") == "needed" else out
    # a registered reply's feedback (env/feedback.py), per outcome
    registered = ident.get("alignment", IDENTITY_DEFAULTS["alignment"]) != "learned"
    out = out + ("feedback",) if registered else out
    # a learned need map's estimates, per frame (what observations show)
    return out + ("need",) if ident.get("need_map") is not None else out


def check_tabulable(env) -> None:
    """Refuse a config whose outcomes are not a finite set (or not one worth listing)."""
    cfg = env.config
    if cfg.degradation_pool <= 0:
        raise ConfigError("outcome tables need degradation_pool > 0 (with a fresh "
                          "degradation every episode the frames are not finite)")
    if cfg.degradation_drift > 0:
        raise ConfigError("outcome tables need degradation_drift = 0 (a drifting rectangle "
                          "makes new frames every step)")
    if cfg.registered and cfg.pose_noise_pool <= 0:
        raise ConfigError("outcome tables of a registered swarm need pose_noise_pool > 0 "
                          "(with fresh pose errors every episode the outcomes are not "
                          "finite)")
    spec = cfg.degraded_agents
    if isinstance(spec, float) and not isinstance(spec, bool):
        raise ConfigError(f"outcome tables need degraded_agents as a count or a list of "
                          f"drones, got the probability {spec} (every subset of drones "
                          f"could be degraded)")


def configurations(env) -> list[tuple[tuple[int, int], ...]]:
    """Every degraded configuration ((drone, variant), ...) the environment can draw, and
    in a registered swarm each with every pose draw (("pose", draw) last), in the table's
    order (``World.configuration`` names the current one)."""
    spec, n, pool = env.config.degraded_agents, env.n, env.config.degradation_pool
    if isinstance(spec, (list, tuple)):
        groups = [tuple(sorted(int(d) for d in spec))]
    else:
        groups = list(itertools.combinations(range(n), int(spec)))
    configs = [tuple(zip(ds, vs, strict=True)) for ds in groups
               for vs in itertools.product(range(pool), repeat=len(ds))]
    if env.config.registered:
        configs = [c + (("pose", v),) for c in configs
                   for v in range(env.config.pose_noise_pool)]
    return configs


def _asking(env, keys: list) -> np.ndarray:
    """bool (N,): which drones of frames ``keys`` judge some cell of their own dirty
    (their need map, or the noise detector): the drones a table of ``askers="needing"``
    holds every request subset of."""
    stride = cell_stride(env.h, env.model.grid)
    if env.world.registered:
        return np.array([dirty_cells(env.world.sensor(k, env.world.pose_draw), stride).any()
                         for k in keys])
    return np.array([dirt_estimate(env.world.image(k), stride).any() for k in keys])


def _episode_jobs(env, t: int, configs: list, askers: str = "all") -> tuple:
    """The distinct jobs of timestep ``t`` (Job -> row), the rows int32 (L+1, C, N, 2^(N-1)),
    the coverage float32 (L+1, C, N, N-1) of every outcome at ``t``, and with
    ``send="needed"`` the cells int16 (L+1, C, N, N) each reply carries (else -1). With
    ``askers="needing"`` a drone that judges itself clean has its local job only (-1 for
    every request: a policy that asks nobody while it looks clean never needs them)."""
    cfg, world, n = env.config, env.world, env.n
    lags = cfg.latency_steps + 1
    rows = np.full((lags, len(configs), n, 2 ** (n - 1)), -1, np.int32)
    cover = np.zeros((lags, len(configs), n, n - 1), np.float32)
    cells = np.full((lags, len(configs), n, n), -1, np.int16)
    jobs: dict = {}
    for lag in range(lags):
        ts = t - lag
        if ts < 0:
            continue
        for c, assignment in enumerate(configs):
            world.set_configuration(assignment)
            own = [world.frame_key(d, t) for d in range(n)]
            sent = sent_messages(world, cfg, ts)
            asking = _asking(env, own) if askers == "needing" else np.ones(n, bool)
            for a in range(n):
                peers = peer_order(n, a)
                for mask in range(2 ** (n - 1) if asking[a] else 1):
                    job = Job(own[a], tuple(sent[b] for k, b in enumerate(peers)
                                            if mask >> k & 1))
                    rows[lag, c, a, mask] = jobs.setdefault(job, len(jobs))
            cover[lag, c] = world.coverage(t, ts)
            if cfg.send == "needed":
                pairs = [(a, b) for a in range(n) for b in range(n) if a != b]
                got = env.perception.sent_cells([(own[a], sent[b]) for a, b in pairs],
                                                env.sensor_of)
                for (a, b), k in zip(pairs, got, strict=True):
                    cells[lag, c, a, b] = k
    return jobs, rows, cover, cells


def _step_keys(env, t: int) -> tuple[np.ndarray, np.ndarray]:
    """(keys, queries) float32 (N, pool + 1, D): every drone's key and query at ``t``,
    clean (index 0) and degraded by each pool variant (index 1 + v), as the observation
    computes them (a pooled key is its own query)."""
    world = env.world
    frames = [k for d in range(env.n) for k in world.pool_keys(d, t)]
    keys, queries = env.perception.keys(frames, world.image, env.config.key_grid)
    shape = (env.n, env.config.degradation_pool + 1, -1)
    return keys.reshape(shape), queries.reshape(shape)


def _step_needs(env, t: int) -> np.ndarray:
    """uint8 (N, pool + 1, bytes): every drone's own need map at ``t``, clean (index 0)
    and degraded by each pool variant (index 1 + v), bit-packed row-major."""
    world = env.world
    stride = cell_stride(env.h, env.model.grid)
    maps = [[world.need_map(world.image(k), stride) for k in world.pool_keys(d, t)]
            for d in range(env.n)]
    return np.packbits(np.asarray(maps, bool).reshape(env.n, len(maps[0]), -1), axis=-1)


# The identity fields only the keys depend on (a table's scores are the same whatever
# keys the observations hold, so ``scores_from`` may differ in them).
KEY_FIELDS = ("key_source", "key_model", "key_grid")


def _keyless(ident: dict) -> dict:
    return {k: v for k, v in ident.items() if k not in KEY_FIELDS}


def _read_episode(root: Path, name: str, arrays: tuple[str, ...],
                  mmap_mode: str | None = None) -> dict | None:
    """``arrays`` of episode ``name`` of the table at ``root``, each checked against its
    recorded sha256; None if the table holds no finished ``name``."""
    meta = root / f"{name}.outcomes.json"
    if not meta.exists():
        return None
    info = read_json(meta, DatasetError)
    out = {}
    for a in arrays:
        f = root / f"{name}.{a}.npy"
        want = info["sha256"].get(a)
        if want is None:
            raise DatasetError(f"outcome table episode {meta} holds no {a} array, which "
                               f"its identity needs (built by an older main-env); rebuild "
                               f"the table with `main-env env precompute --outcomes`")
        if not f.exists() or sha256_file(f) != want:
            raise DatasetError(f"outcome table file {f} is missing or does not match its "
                               f"recorded sha256 {want}; rebuild the episode (delete {meta} "
                               f"and run `main-env env precompute --outcomes` again)")
        out[a] = np.load(f, mmap_mode=mmap_mode)
    return out


def _source_scores(src: Path, name: str, ident: dict) -> dict:
    """rows, scores and coverage (and the feedback, in a registered swarm) of episode
    ``name`` of the table at ``src`` (a table of identity ``ident`` but its keys),
    checked."""
    out = _read_episode(src, name, tuple(a for a in ("rows", "scores", "coverage",
                                                      "feedback") if a in _arrays(ident)))
    if out is None:
        raise ConfigError(f"scores_from={src} holds no finished {name}; build that table "
                          f"for the split first")
    return out


def build_outcomes(root: str | os.PathLike, env, splits: tuple[str, ...] | None = None,
                   batch: int = 64, progress: bool = True,
                   scores_from: str | os.PathLike | None = None,
                   max_steps: int | None = None, askers: str = "all") -> dict:
    """Fill ``root`` with the outcome table of ``env``'s config over the episodes of
    ``splits`` (names of ``Dataset.split``, "all" included; default: every split); an
    unknown name or a table of no episode is refused before anything is written;
    resumable per episode. Every score is computed
    by the environment's own scoring path (MAIN through the perception service, the
    alignment store if the env has one), so a lookup returns what a live step computes.
    Scores do not depend on the keys, so with ``scores_from`` (a table of the same config
    with other keys, e.g. pooled ones) they are copied from it and only the keys and
    queries are computed: a learned-key table in seconds. ``max_steps`` tabulates only
    each episode's first ``max_steps`` timesteps (for environments with ``max_cycles <=
    max_steps`` and ``random_start=False``: many short windows of many cities for the
    cost of a few whole episodes); an episode already held with fewer steps is rebuilt.
    ``askers="needing"`` holds every request subset only of the drones that judge some
    cell of theirs dirty, and of the others the local job (about N times fewer
    segmentations with one dirty drone): for policies that ask nobody while they look
    clean (``poseoverlap``, ``guarded``, ``suite``); another policy's request there is a
    miss.

    Returns counts: episodes written and skipped, outcomes, distinct segmentations."""
    check_tabulable(env)
    if askers not in ASKERS:
        raise ConfigError(f"askers must be one of {ASKERS}, got {askers!r}")
    if max_steps is not None and (not isinstance(max_steps, (int, np.integer))
                                  or max_steps < 1):
        raise ConfigError(f"max_steps must be a positive integer or None, got {max_steps!r}")
    root = Path(root)
    ident = table_identity(env)
    src = None if scores_from is None else _checked_source(Path(scores_from), ident)
    # every name checked, and a table that would hold nothing refused, before a write
    episodes = env.dataset.splits(splits)
    if not episodes:
        raise ConfigError(f"an outcome table of splits {list(splits or ['all'])} would hold "
                          f"no episode of {env.dataset.root}")
    claim_folder(root, TABLE, ident, "an outcome table", "an outcome table",
                 defaults=IDENTITY_DEFAULTS)
    if "feedback" in _arrays(ident):
        env.perception.confirming()
    configs = configurations(env)
    counts = {"episodes_written": 0, "episodes_skipped": 0, "outcomes": 0, "segmentations": 0}

    def length(ep) -> int:
        return ep.num_steps if max_steps is None else min(max_steps, ep.num_steps)

    bar = tqdm(total=sum(length(e) for e in episodes), desc="outcomes", unit="step",
               disable=not progress)
    for ep in episodes:
        meta = root / f"{ep.name}.outcomes.json"
        if meta.exists() and read_json(meta, DatasetError).get("steps", 0) >= length(ep):
            counts["episodes_skipped"] += 1
            bar.update(length(ep))
            continue
        started = time.perf_counter()
        arrays, segs = _episode_arrays(env, ep, length(ep), configs, src, ident, batch, bar,
                                       askers)
        _write_episode(root, ep, arrays, {
            "steps": length(ep), "segmentations": segs,
            "build_seconds": round(time.perf_counter() - started, 1),
            "torch_threads": torch.get_num_threads(),
            "configurations": [list(map(list, c)) for c in configs], "askers": askers,
            **({"scores_from": str(src)} if src is not None else {})})
        counts["episodes_written"] += 1
        counts["outcomes"] += int((arrays["rows"] >= 0).sum())
        counts["segmentations"] += segs
    bar.close()
    return counts


def _checked_source(src: Path, ident: dict) -> Path:
    """``scores_from``: a table whose scores are this config's (its identity but keys)."""
    if not (src / TABLE).exists():
        raise ConfigError(f"scores_from={src} is not an outcome table (no {TABLE})")
    diff = identity_diff(_keyless(read_json(src / TABLE, ConfigError)), _keyless(ident))
    if diff:
        raise ConfigError(f"scores_from={src} was made with other {', '.join(diff)} than this "
                          f"environment uses; its scores are not this config's")
    return src


def _episode_arrays(env, ep, steps: int, configs: list, src: Path | None, ident: dict,
                    batch: int, bar, askers: str = "all") -> tuple[dict, int]:
    """The table's arrays of episode ``ep``'s first ``steps`` timesteps and the distinct
    segmentations computed for them (scores copied from ``src`` where given)."""
    env.world.use_episode(ep)
    all_rows, all_cover, all_scores, all_keys, all_queries, all_cells = [], [], [], [], [], []
    all_feedback, all_needs = [], []
    offset = 0
    copied = _source_scores(src, ep.name, ident) if src is not None else None
    if copied is not None and copied["rows"].shape[0] < steps:
        raise ConfigError(f"scores_from={src} holds {copied['rows'].shape[0]} steps of "
                          f"{ep.name}, fewer than the {steps} asked for")
    held = _arrays(ident)
    need, feedback = "need" in held, "feedback" in held
    for t in range(steps):
        keys, queries = _step_keys(env, t)
        all_keys.append(keys)
        all_queries.append(queries)
        if need:
            all_needs.append(_step_needs(env, t))
        if copied is not None:
            bar.update(1)
            continue
        jobs, rows, cover, cells = _episode_jobs(env, t, configs, askers)
        all_cells.append(cells)
        order = list(jobs)
        for s in range(0, len(order), batch):
            all_scores.append(env.score_jobs(order[s:s + batch]))
            if feedback:
                all_feedback.append(env.jobs_feedback(order[s:s + batch]))
        all_rows.append(np.where(rows >= 0, rows + offset, -1).astype(np.int32))
        all_cover.append(cover)
        offset += len(order)
        bar.update(1)
    if copied is not None:
        # rows and coverage per timestep; scores and feedback per outcome row
        copied = {k: v[:steps] if k not in ("scores", "feedback") else v
                  for k, v in copied.items()}
    arrays = ({**copied, "keys": np.stack(all_keys)} if copied is not None else
              {"rows": np.stack(all_rows), "scores": np.concatenate(all_scores),
               "coverage": np.stack(all_cover), "keys": np.stack(all_keys)})
    if "queries" in held:
        arrays["queries"] = np.stack(all_queries)
    if need:
        arrays["need"] = np.stack(all_needs)
    if feedback and copied is None:
        arrays["feedback"] = np.concatenate(all_feedback)
    if "cells" in held:
        if copied is not None:
            raise ConfigError("scores_from copies scores between key sources; a "
                              "send='needed' table is built whole")
        arrays["cells"] = np.stack(all_cells)
    return arrays, offset


def _write_episode(root: Path, ep, arrays: dict, record: dict) -> None:
    """Episode ``ep``'s arrays, each written atomically, then its record with their
    digests (the record last: an episode counts as built only once it exists)."""
    # An episode rebuilt for more steps stops counting as built while its arrays are
    # replaced (its old digests would name the new arrays damaged if this stopped).
    meta = root / f"{ep.name}.outcomes.json"
    meta.unlink(missing_ok=True)
    digests = {}
    for name, arr in arrays.items():
        tmp = root / f".{ep.name}.{name}.tmp.npy"
        np.save(tmp, arr)
        os.replace(tmp, root / f"{ep.name}.{name}.npy")
        digests[name] = sha256_file(root / f"{ep.name}.{name}.npy")
    atomic_write_json(meta, {"episode": ep.name, "steps": record["steps"],
                             "episode_steps": ep.num_steps, "sha256": digests,
                             **{k: v for k, v in record.items() if k != "steps"}})


class OutcomeMissWarning(UserWarning):
    """An environment with an outcome table ran a step the table cannot answer."""


class OutcomeTable:
    """Read side of an outcome table (memory-mapped; each episode's arrays are checked
    against their sha256 when first read): its episodes' arrays, whether it can answer a
    step (``step_reason``) or a job (``lookup``), and its misses said out loud. The
    lookups of whole steps, for many copies at once, are ``scorer.TableScorer``'s.
    ``hits`` and ``misses`` count the jobs it answered and the ones that ran live."""

    def __init__(self, root: str | os.PathLike, env) -> None:
        self.root = Path(root)
        path = self.root / TABLE
        if not path.exists():
            raise ConfigError(f"outcomes={self.root} is not an outcome table (no {TABLE}); "
                              f"make one with `main-env env precompute --outcomes --out "
                              f"{self.root}`")
        check_tabulable(env)
        have = read_json(path, ConfigError)
        want = table_identity(env)
        diff = identity_diff(have, want, IDENTITY_DEFAULTS)
        if diff:
            raise ConfigError(f"outcome table {self.root} was made with other "
                              f"{', '.join(diff)} than this environment uses; build one for "
                              f"this config")
        self.n = env.n
        self.lags = env.config.latency_steps + 1
        self.codec = env.config.codec
        self.config_index = {c: i for i, c in enumerate(configurations(env))}
        self.need_grid = tuple(env.model.grid)
        self.arrays = _arrays(want)
        self._episodes: dict[str, dict | None] = {}
        self.hits = 0
        self.misses = 0
        # A miss runs live MAIN (a lookup's thousand-fold cost): said once, or an error
        self.strict = bool(env.config.strict_outcomes)
        self.warned = False

    def episode(self, name: str) -> dict | None:
        """The arrays of episode ``name`` (None if the table does not hold it)."""
        if name not in self._episodes:
            self._episodes[name] = _read_episode(self.root, name, self.arrays, "r")
        return self._episodes[name]

    def uncovered(self, env) -> list[str]:
        """The episodes of ``env``'s split whose steps the table cannot all answer (not
        built, or built for fewer timesteps than ``env``'s windows reach), each named
        with what it holds; empty when every step ``env`` can take is looked up."""
        cfg, out = env.config, []
        for ep in env.world.episodes:
            arrays = self.episode(ep.name)
            if arrays is None:
                out.append(f"{ep.name} (not built)")
                continue
            held = arrays["rows"].shape[0]
            length, shifts = window(ep.num_steps, cfg.max_cycles, cfg.random_start)
            reach = ep.num_steps if shifts else length
            if reach > held:
                out.append(f"{ep.name} (holds {held} of the {reach} steps its windows reach)")
        return out

    def step_reason(self, world, t_send: int) -> str | None:
        """Why the table cannot answer the world's current step (sent at ``t_send``), or
        None where it can: the episode, the timestep, the latency or the configuration
        (degradation or pose draw) it lacks, with what it holds."""
        name, t = world.episode.name, world.t
        ep = self.episode(name)
        if ep is None:
            held = sorted(p.name.removesuffix(".outcomes.json")
                          for p in self.root.glob("*.outcomes.json"))
            more = ", ..." if len(held) > 4 else ""
            return (f"episode {name} (split {world.episode.split!r}) is not in it; it holds "
                    f"{len(held)} episodes ({', '.join(held[:4])}{more}): build it for this "
                    f"split")
        if t >= ep["rows"].shape[0]:
            return (f"step t={t} of {name} is past the {ep['rows'].shape[0]} steps it holds "
                    f"(built with a smaller max_steps)")
        if not 0 <= t - t_send < self.lags:
            return (f"a message {t - t_send} steps late at t={t} exceeds its latency_steps "
                    f"{self.lags - 1}")
        if world.configuration not in self.config_index:
            return (f"configuration {world.configuration} at t={t} of {name} is not one of "
                    f"its {len(self.config_index)} (another degradation_pool or "
                    f"pose_noise_pool, or an unpooled degradation)")
        return None

    def job_reason(self, job: Job, world) -> str:
        """Why ``lookup`` gave nothing for ``job`` (``step_reason``, or the message)."""
        recv = job.receiver
        t_send = job.messages[0].sender.t if job.messages else recv.t
        if recv.episode == world.episode.name:
            why = self.step_reason(world, t_send)
            if why is not None:
                return why
        return (f"the job of drone {recv.drone} at t={recv.t} of {recv.episode} (a variant, "
                f"codec, fault or pose draw the table was not built with)")

    def report_miss(self, reason: str) -> None:
        """Say a miss out loud: a ``ConfigError`` under ``strict_outcomes``, else one
        warning per table (``misses`` keeps counting)."""
        msg = (f"outcome table {self.root} cannot answer a step: {reason}; it runs live MAIN "
               f"instead (thousands of times slower than a lookup)")
        if self.strict:
            raise ConfigError(msg + "; strict_outcomes=True makes that an error")
        if not self.warned:
            self.warned = True
            warnings.warn(msg + " (said once; strict_outcomes=True makes it an error)",
                          OutcomeMissWarning, stacklevel=4)

    def lookup(self, job: Job, world) -> np.ndarray | None:
        """float64 (2,): ``job``'s frame and region mIoU in the world's current
        configuration, or None when the job is not one the table holds (it is checked
        field by field)."""
        recv = job.receiver
        if recv.episode != world.episode.name:
            return None
        msgs = job.messages
        t_send = msgs[0].sender.t if msgs else recv.t
        ep = self.episode(world.episode.name)
        c = self.config_index.get(world.configuration)
        t, lag = recv.t, recv.t - t_send
        if ep is None or c is None or not 0 <= lag < self.lags or t >= ep["rows"].shape[0]:
            return None
        variant = world.variant
        a = recv.drone
        if recv.variant != variant.get(a) or (recv.degraded and recv.rect is None):
            return None
        mask = 0
        for m in msgs:
            s = m.sender
            if (s.t != t_send or s.episode != recv.episode or s.drone == a
                    or s.variant != variant.get(s.drone) or m.codec != self.codec
                    or m.fault != world.fault(s.drone) or m.pose_draw != world.pose_draw):
                return None
            mask |= 1 << (s.drone - (s.drone > a))
        r = int(ep["rows"][t, lag, c, a, mask])
        return None if r < 0 else ep["scores"][r]

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_episodes"] = {}  # memory maps are reopened after unpickling
        return state

