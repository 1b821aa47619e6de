"""The scores between ``plan`` and ``settle``, for many swarm copies at once.

A ``Scorer`` answers what a step reads of MAIN and of the ground truth, for a list of
``SwarmCopy`` objects (one, the ParallelEnv; C, ``BatchedSwarm``), each at its own
episode and timestep: the keys and queries its observation holds, its drones' need maps,
the cells of ``send="needed"`` replies, the ground-truth coverage, every drone's fused and
local-only scores for a delivered subset with their feedback, and any jobs a hindsight
search asks for. Two implementations, chosen at construction:

- ``LiveScorer``: MAIN through the perception service; the segmentations every copy
  needs are decoded in one batch (cached per job, so a warm step decodes nothing);
- ``TableScorer``: an outcome table (``env/outcomes.py``) as a cache in front of a
  ``LiveScorer``: what the table holds is looked up for every copy at once, and what it
  cannot answer falls through to the live scorer here, and only here, said out loud
  once (``OutcomeTable.report_miss``; ``strict_outcomes`` makes it an error).

A lookup returns exactly what the live scorer computes (``tests/test_outcomes.py``), so
the choice changes speed, never a number.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from main_env.data.sensors import dirty_cells
from main_env.env.feedback import job_rows
from main_env.errors import ConfigError
from main_env.models.registration import cell_stride


class Where(NamedTuple):
    """Where a table holds each of C copies' current steps (``TableScorer.locate``):
    the arrays, each copy's row on their timestep axis, lag and configuration (int
    (C,)), whether the table answers its step (bool (C,)) and the first miss's reason,
    the same for what depends on its timestep and configuration alone (the keys and
    need maps: ``now``, ``now_reason``), and each drone's key variant (int (C, N): 0
    clean, 1 + its pool variant)."""

    arrays: dict | None
    at: np.ndarray
    lag: np.ndarray
    conf: np.ndarray
    ok: np.ndarray
    reason: str | None
    variants: np.ndarray
    now: np.ndarray
    now_reason: str | None

    def at_now(self) -> Where:
        """This record for what depends on the timestep and configuration alone."""
        return self._replace(ok=self.now, reason=self.now_reason)

    def rows(self, rows: np.ndarray) -> Where:
        """This record of the copies ``rows`` alone (int (B,))."""
        return self._replace(at=self.at[rows], lag=self.lag[rows], conf=self.conf[rows],
                             ok=self.ok[rows], variants=self.variants[rows],
                             now=self.now[rows])


class LiveScorer:
    """Every score from MAIN (see the module docstring)."""

    def __init__(self, perception) -> None:
        self.perception = perception

    @property
    def live(self) -> LiveScorer:
        """What computes the scores a table cannot give: this scorer itself."""
        return self

    # ------------------------------------------------------------ observations
    def locate(self, copies: list) -> None:
        """Nothing to locate: every reading is computed (``TableScorer.locate``)."""
        return None

    def keys(self, copies: list, where=None) -> tuple[np.ndarray, np.ndarray]:
        """(keys, queries) float32 (C, N, D): what each copy's drones broadcast at their
        current frames, and what each compares its peers' keys against (``where``: a
        ``locate`` of these copies, which a table reads)."""
        got = [self.perception.keys(c.frame_keys_now(), c.world.image, c.config.key_grid)
               for c in copies]
        return np.stack([k for k, _ in got]), np.stack([q for _, q in got])

    def needs(self, copies: list, where=None) -> np.ndarray:
        """bool (C, N, Hs, Ws): each drone's own estimate of its dirty cells now (its
        sensor record's ``dirty_cells``, the learned need map where the world has one)."""
        out = []
        for c in copies:
            stride = cell_stride(c.h, c.model.grid)
            out.append(np.stack([dirty_cells(c.world.sensor(k, c.world.pose_draw), stride)
                                 for k in c.frame_keys_now()]))
        return np.stack(out)

    def cells(self, copies: list, requests: np.ndarray, where=None) -> np.ndarray:
        """int64 (C, N, N): the cells each requested ``send="needed"`` reply carries (the
        sender's warp among those the receiver asks for; 0 where not requested)."""
        out = np.zeros(requests.shape, np.int64)
        for k, c in enumerate(copies):
            n = c.n
            pairs = [(a, b) for a in range(n) for b in range(n) if a != b and requests[k, a, b]]
            if pairs:
                own, sent = c.messages(c.t_send)
                got = self.perception.sent_cells([(own[a], sent[b]) for a, b in pairs],
                                                 c.sensor_of)
                for (a, b), m in zip(pairs, got, strict=True):
                    out[k, a, b] = m
        return out

    def coverage(self, copies: list, where=None) -> np.ndarray:
        """float32 (C, N, N-1): ground-truth coverage of each copy's degraded drones'
        cells now by each peer's view at its ``t_send``."""
        return np.stack([c.world.coverage(c.world.t, c.t_send) for c in copies])

    # ------------------------------------------------------------ segmentations
    def segment(self, pairs: list) -> None:
        """Decode, in one batch, every job of ``pairs`` ((copy, Job), ...) whose scores
        are not cached: each job's frames are read through its own copy's world."""
        todo = [(c, j) for c, j in pairs if not c.world.scored(j)]
        if not todo:
            return
        owner = {}
        for c, j in todo:
            owner[j.receiver] = c
            for m in j.messages:
                owner[m.sender] = c
                owner[m.carried] = c  # a stale sender's features are another frame's
        sensors = None
        if todo[0][0].world.registered:
            def sensors(key, draw):
                return owner[key].world.sensor(key, draw)
        self.perception.segment([j for _, j in todo],
                                lambda key: owner[key].world.image(key), sensors)

    def job_scores(self, copy, jobs: list) -> np.ndarray:
        """float64 (len(jobs), 2): frame and reward-region mIoU of each of one copy's
        jobs, by MAIN (cached per job)."""
        return copy.world.scores(jobs, lambda todo: self.perception.segment(
            todo, copy.world.image, copy.sensor_of))

    def scores(self, pairs: list) -> np.ndarray:
        """float64 (len(pairs), 2): the scores of ``pairs`` ((copy, Job), ...), every
        missing segmentation decoded in one batch."""
        self.segment(pairs)
        out = np.empty((len(pairs), 2))
        for c in dict.fromkeys(c for c, _ in pairs):
            idx = [i for i, (d, _) in enumerate(pairs) if d is c]
            out[idx] = self.job_scores(c, [pairs[i][1] for i in idx])
        return out

    def step(self, copies: list, delivered: np.ndarray, feedback: bool, where=None
             ) -> tuple[np.ndarray, np.ndarray | None, bool]:
        """(scores float64 (C, 2N, 2): each copy's fused jobs for ``delivered`` bool
        (C, N, N), then its local-only ones; fusion float32 (C, N, N-1, 3) or None: the
        (used, confirmed, refused) of each fused job where ``feedback``; whether a table
        answered every copy: False here)."""
        jobs = [sum(c.jobs_for(d, c.t_send), []) for c, d in zip(copies, delivered,
                                                                  strict=True)]
        self.segment([(c, j) for c, mine in zip(copies, jobs, strict=True) for j in mine])
        scores = np.stack([self.job_scores(c, mine) for c, mine in zip(copies, jobs,
                                                                      strict=True)])
        fusion = None
        if feedback:
            fusion = np.stack([self.jobs_feedback(c, mine[:c.n]) for c, mine
                               in zip(copies, jobs, strict=True)])
        return scores, fusion, False

    def jobs_feedback(self, copy, jobs: list) -> np.ndarray:
        """float32 (len(jobs), N-1, 3): per fused job of one copy and peer, the (used,
        confirmed, refused) of its reply (``env/feedback.py``), computed by MAIN (a job
        whose fusion left the cache is decoded again)."""
        n, p = copy.n, self.perception
        got = [p.job_feedback(j) for j in jobs]
        todo = [j for j, g in zip(jobs, got, strict=True) if g is None and j.messages]
        if todo:
            p.segment(todo, copy.world.image, copy.sensor_of)
            got = [p.job_feedback(j) if g is None else g for j, g in zip(jobs, got,
                                                                           strict=True)]
        out = np.empty((len(jobs), n - 1, 3), np.float32)
        for i, (job, fb) in enumerate(zip(jobs, got, strict=True)):
            sent = np.zeros(n, bool)
            sent[[m.sender.drone for m in job.messages]] = True
            out[i] = job_rows(fb, n, job.receiver.drone, sent)
        return out


class TableScorer:
    """An outcome table in front of a ``LiveScorer`` (see the module docstring)."""

    def __init__(self, table, live: LiveScorer) -> None:
        self.table = table
        self.live = live
        self.perception = live.perception
        self._dense: dict | None = None  # every episode of the copies' split, on one axis
        self._single: dict = {}  # each episode's arrays, for one copy

    # ------------------------------------------------------------ where
    def _episodes_axis(self, copies: list) -> dict | None:
        """The table's arrays the copies' steps are read from, with ``index`` (episode
        name -> its place), ``start`` (each episode's first row on their timestep axis)
        and ``held`` (its timesteps). One copy reads its own episode's arrays; many,
        every episode of their split concatenated once (a batched step gathers all
        copies in one index). None where the table lacks an episode the copies may fly."""
        if len(copies) == 1:
            name = copies[0].world.episode.name
            if name not in self._single:
                ep = self.table.episode(name)
                self._single[name] = None if ep is None else {
                    **ep, "index": {name: 0}, "start": [0], "held": [len(ep["keys"])]}
            return self._single[name]
        if self._dense is None:
            self._dense = self._concatenate(copies[0].world.episodes)
        return self._dense or None

    def _concatenate(self, episodes: list) -> dict:
        parts = [self.table.episode(ep.name) for ep in episodes]
        if any(p is None for p in parts):
            return {}
        offsets = np.cumsum([0] + [len(p["scores"]) for p in parts[:-1]])
        out = {"index": {ep.name: i for i, ep in enumerate(episodes)},
               "start": np.cumsum([0] + [len(p["keys"]) for p in parts[:-1]]).tolist(),
               "held": [len(p["keys"]) for p in parts],
               "rows": np.concatenate([np.where(r >= 0, r + o, r) for r, o in zip(
                   [np.asarray(p["rows"]).astype(np.int64) for p in parts], offsets,
                   strict=True)])}
        for name in ("scores", "coverage", "keys", "feedback", "queries", "need", "cells"):
            if all(name in p for p in parts):
                out[name] = np.concatenate([np.asarray(p[name]) for p in parts])
        return out

    def locate(self, copies: list) -> Where:
        """Where each copy's current step lies in the table's arrays and whether the
        table can answer it, with its latency's lag and without (what keys and need
        maps depend on); the first miss's reasons. A step's readings share one:
        ``SwarmCore`` locates at each observation, and the step that follows reads it."""
        c, n = len(copies), copies[0].n
        at, lag, conf = np.zeros(c, np.int64), np.zeros(c, np.int64), np.zeros(c, np.int64)
        ok, now, variants = np.zeros(c, bool), np.zeros(c, bool), np.zeros((c, n), np.int64)
        arrays = self._episodes_axis(copies)
        index, lags = self.table.config_index, self.table.lags
        reason = now_reason = None
        for k, cp in enumerate(copies):
            w = cp.world
            t = w.t
            e = None if arrays is None else arrays["index"].get(w.episode.name)
            cf = index.get(w.configuration)
            if e is None or cf is None or t >= arrays["held"][e]:
                now_reason = now_reason or self._reason(w, t)
                reason = reason or now_reason
                continue
            at[k], conf[k], now[k] = arrays["start"][e] + t, cf, True
            for d, v in w.variant.items():
                variants[k, d] = 1 + v
            lag[k] = t - cp.t_send
            if lag[k] < lags:
                ok[k] = True
            else:
                reason = reason or self._reason(w, cp.t_send)
        return Where(arrays, at, lag, conf, ok, reason, variants, now, now_reason)

    def _reason(self, world, t_send: int) -> str:
        return self.table.step_reason(world, t_send) or (
            "it lacks an episode of the copies' split, so every batched step runs live")

    def _missed(self, reason: str | None, count: int = 0) -> None:
        if reason is not None:
            self.table.report_miss(reason)
            self.table.misses += count

    # ------------------------------------------------------------ observations
    def keys(self, copies: list, where: Where | None = None) -> tuple[np.ndarray, np.ndarray]:
        where = (where or self.locate(copies)).at_now()
        arrays, ok = where.arrays, where.ok
        n = copies[0].n
        drones = np.arange(n)

        def gather(rows):  # (keys, queries) of the copies ``rows``, looked up
            at, v = where.at[rows, None], where.variants[rows]
            return (arrays["keys"][at, drones, v],
                    arrays["queries" if "queries" in arrays else "keys"][at, drones, v])

        if ok.all():  # the common case
            return gather(slice(None))
        self._missed(where.reason)
        if not ok.any():
            return self.live.keys(copies)
        keys = np.empty((len(copies), n, copies[0].key_dim), np.float32)
        queries = np.empty_like(keys)
        have, rest = np.flatnonzero(ok), np.flatnonzero(~ok)
        keys[have], queries[have] = gather(have)
        keys[rest], queries[rest] = self.live.keys([copies[k] for k in rest])
        return keys, queries

    def _looked_up(self, where: Where, name: str, out: np.ndarray, pick, live,
                   absent: str) -> np.ndarray:
        """``out`` filled, for each copy, from the table's array ``name`` where the table
        answers the copy's step (``pick(array, at, lag, configuration, rows)``: the
        copies' values), else from ``live(rows)`` (the miss said; ``absent``: why, where
        the table holds no such array)."""
        arrays, at, lag, conf, why = where.arrays, where.at, where.lag, where.conf, where.reason
        if arrays is not None and name in arrays and where.ok.all():  # the common case
            out[:] = pick(arrays[name], at, lag, conf, slice(None))
            return out
        ok = where.ok.copy()
        if arrays is not None and name not in arrays:
            ok[:] = False
            why = why or absent
        have = np.flatnonzero(ok)
        if len(have):
            out[have] = pick(arrays[name], at[have], lag[have], conf[have], have)
        rest = np.flatnonzero(~ok)
        if len(rest):
            self._missed(why)
            out[rest] = live(rest)
        return out

    def needs(self, copies: list, where: Where | None = None) -> np.ndarray:
        where = (where or self.locate(copies)).at_now()
        n, grid = copies[0].n, tuple(self.table.need_grid)

        def unpack(need, at, lag, conf, rows):
            packed = need[at[:, None], np.arange(n), where.variants[rows]]
            cells = grid[0] * grid[1]
            return np.unpackbits(packed, axis=-1)[..., :cells].astype(bool).reshape(
                (len(packed), n) + grid)

        return self._looked_up(
            where, "need", np.empty((len(copies), n) + grid, bool), unpack,
            lambda rest: self.live.needs([copies[k] for k in rest]),
            "the need maps are not in it (built without a learned need_map)")

    def cells(self, copies: list, requests: np.ndarray,
              where: Where | None = None) -> np.ndarray:
        return self._looked_up(
            where or self.locate(copies), "cells", np.zeros(requests.shape, np.int64), _at_step,
            lambda rest: self.live.cells([copies[k] for k in rest], requests[rest]),
            "the cells of needed replies are not in it")

    def coverage(self, copies: list, where: Where | None = None) -> np.ndarray:
        n = copies[0].n
        return self._looked_up(
            where or self.locate(copies), "coverage",
            np.empty((len(copies), n, n - 1), np.float32), _at_step,
            lambda rest: self.live.coverage([copies[k] for k in rest]), "no coverage")

    # ------------------------------------------------------------ segmentations
    def scores(self, pairs: list) -> np.ndarray:
        """The scores of ``pairs`` ((copy, Job), ...): looked up job by job where the
        table holds the job, the rest by the live scorer in one batch."""
        out = np.empty((len(pairs), 2))
        missing = []
        for i, (c, job) in enumerate(pairs):
            hit = self.table.lookup(job, c.world)
            if hit is None:
                missing.append(i)
            else:
                out[i] = hit
        self.table.hits += len(pairs) - len(missing)
        if missing:
            c, job = pairs[missing[0]]
            self._missed(self.table.job_reason(job, c.world), len(missing))
            out[missing] = self.live.scores([pairs[i] for i in missing])
        return out

    def step(self, copies: list, delivered: np.ndarray, feedback: bool,
             where: Where | None = None) -> tuple[np.ndarray, np.ndarray | None, bool]:
        """``LiveScorer.step``'s result, looked up for every copy the table answers at
        once (its rows of this step, the delivered subsets' rows among them); the others
        job by job (``scores``), the rest live."""
        where = where or self.locate(copies)
        if where.ok.all():  # the common case, in a few array operations
            got = self._step_rows(where, delivered)
            if (got[0] >= 0).all():
                scores, fusion = self._scored(where.arrays, got, feedback)
                return scores, fusion, True
        return self._step_each(copies, delivered, feedback, where)

    def _step_rows(self, where: Where, delivered: np.ndarray) -> tuple:
        """(rows int (C, 2N): each copy's fused then local-only rows of this step,
        picked int (C, N): the fused ones, rows int (C, N, 2^(N-1)): all of its step's),
        for copies the table holds (-1: a row it never filled)."""
        c, n = delivered.shape[:2]
        rows = where.arrays["rows"][where.at, where.lag, where.conf]  # (C, N, 2^(N-1))
        off, weights = _peer_bits(n)
        mask = (delivered[:, off].reshape(c, n, n - 1) * weights).sum(-1)
        picked = np.take_along_axis(rows, mask[..., None], 2)[..., 0]
        return np.concatenate([picked, rows[:, :, 0]], 1), picked, rows

    def _scored(self, arrays: dict, got: tuple, feedback: bool) -> tuple:
        """(scores (C, 2N, 2), fusion (C, N, N-1, 3) or None) of rows ``got``
        (``_step_rows``), every one filled."""
        rows, picked, _ = got
        fusion = None
        if feedback:
            if "feedback" not in arrays:
                raise ConfigError(f"outcome table {self.table.root} holds no feedback (an "
                                  f"unregistered swarm's table); observe_feedback needs a "
                                  f"registered one built with `main-env env precompute "
                                  f"--outcomes`")
            fusion = arrays["feedback"][picked]
        self.table.hits += rows.size
        return arrays["scores"][rows], fusion

    def _step_each(self, copies: list, delivered: np.ndarray, feedback: bool,
                   where: Where) -> tuple:
        """``step`` where some copy's step is not all in the table: the copies it holds
        looked up, the others job by job (``scores``: the table's jobs, the rest
        live)."""
        arrays, why = where.arrays, where.reason
        ok = where.ok.copy()
        n = copies[0].n
        scores = np.empty((len(copies), 2 * n, 2))
        fusion = np.empty((len(copies), n, n - 1, 3), np.float32) if feedback else None
        have = np.flatnonzero(ok)
        if len(have):
            got = self._step_rows(where.rows(have), delivered[have])
            filled = (got[0] >= 0).all(1)
            if not filled.all():
                why = why or ("a step whose rows were never filled" if (got[2][:, :, 0] < 0)
                              .any() else "a request subset it does not hold (a table of "
                              "askers='needing', asked by a drone that looks clean)")
            answered = have[filled]
            if len(answered):
                got_scores, got_fusion = self._scored(arrays, tuple(g[filled] for g in got),
                                                      feedback)
                scores[answered] = got_scores
                if feedback:
                    fusion[answered] = got_fusion
            ok[have[~filled]] = False
        rest = np.flatnonzero(~ok)
        if len(rest):
            if why is not None:
                self.table.report_miss(why)
            sub = [copies[k] for k in rest]
            jobs = [sum(c.jobs_for(d, c.t_send), []) for c, d in zip(sub, delivered[rest],
                                                                      strict=True)]
            flat = self.scores([(c, j) for c, mine in zip(sub, jobs, strict=True)
                                for j in mine])
            scores[rest] = flat.reshape(len(rest), 2 * n, 2)
            if feedback:
                fusion[rest] = np.stack([self.live.jobs_feedback(c, mine[:n])
                                         for c, mine in zip(sub, jobs, strict=True)])
        return scores, fusion, not len(rest)

    def jobs_feedback(self, copy, jobs: list) -> np.ndarray:
        return self.live.jobs_feedback(copy, jobs)

    def segment(self, pairs: list) -> None:
        self.live.segment(pairs)

    def job_scores(self, copy, jobs: list) -> np.ndarray:
        return self.scores([(copy, j) for j in jobs])


def _at_step(array: np.ndarray, at, lag, conf, rows) -> np.ndarray:
    """A table array's entries (timestep, lag, configuration) of the copies' steps."""
    return array[at, lag, conf]


_BITS: dict = {}


def _peer_bits(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(off-diagonal mask bool (N, N), bit k's weight int (N-1,)): a delivered row's peers
    in peer order, and their subset index (bit k: the k-th peer)."""
    if n not in _BITS:
        _BITS[n] = (~np.eye(n, dtype=bool), 1 << np.arange(n - 1))
    return _BITS[n]

