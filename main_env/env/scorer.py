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

import numpy as np

from main_env.data.sensors import dirty_cells
from main_env.env.feedback import job_rows
from main_env.errors import ConfigError
from main_env.models.registration import cell_stride


class LiveScorer:
    """Every score from MAIN (see the module docstring)."""

    def __init__(self, perception) -> None:
        self.perception = perception

    @property
    def live(self) -> LiveScorer:
        """What computes the scores a table cannot give: this scorer itself."""
        return self

    # ------------------------------------------------------------ observations
    def keys(self, copies: list) -> tuple[np.ndarray, np.ndarray]:
        """(keys, queries) float32 (C, N, D): what each copy's drones broadcast at their
        current frames, and what each compares its peers' keys against."""
        got = [self.perception.keys(c.frame_keys_now(), c.world.image, c.config.key_grid)
               for c in copies]
        return np.stack([k for k, _ in got]), np.stack([q for _, q in got])

    def needs(self, copies: list) -> np.ndarray:
        """bool (C, N, Hs, Ws): each drone's own estimate of its dirty cells now (its
        sensor record's ``dirty_cells``, the learned need map where the world has one)."""
        out = []
        for c in copies:
            stride = cell_stride(c.h, c.model.grid)
            out.append(np.stack([dirty_cells(c.world.sensor(k, c.world.pose_draw), stride)
                                 for k in c.frame_keys_now()]))
        return np.stack(out)

    def cells(self, copies: list, requests: np.ndarray) -> np.ndarray:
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

    def coverage(self, copies: list) -> np.ndarray:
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

    def step(self, copies: list, delivered: np.ndarray, feedback: bool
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

    # ------------------------------------------------------------ where
    def _episodes_axis(self, copies: list) -> dict | None:
        """The table's arrays the copies' steps are read from, with ``start``: each
        episode's first row on their timestep axis (and ``offset``: its first score
        row). One copy reads its own episode's arrays; many, every episode of their
        split concatenated once (a batched step gathers all copies in one index). None
        where the table lacks an episode the copies may fly."""
        if len(copies) == 1:
            ep = self.table.episode(copies[0].world.episode.name)
            if ep is None:
                return None
            return {**ep, "index": {copies[0].world.episode.name: 0},
                    "start": np.zeros(1, np.int64), "held": np.array([len(ep["keys"])])}
        if self._dense is None:
            self._dense = self._concatenate(copies[0].world.episodes)
        return self._dense or None

    def _concatenate(self, episodes: list) -> dict:
        parts = [self.table.episode(ep.name) for ep in episodes]
        if any(p is None for p in parts):
            return {}
        offsets = np.cumsum([0] + [len(p["scores"]) for p in parts[:-1]])
        out = {"index": {ep.name: i for i, ep in enumerate(episodes)},
               "start": np.cumsum([0] + [len(p["keys"]) for p in parts[:-1]]),
               "held": np.array([len(p["keys"]) for p in parts]),
               "rows": np.concatenate([np.where(r >= 0, r + o, r) for r, o in zip(
                   [np.asarray(p["rows"]).astype(np.int64) for p in parts], offsets,
                   strict=True)])}
        for name in ("scores", "coverage", "keys", "feedback", "queries", "need", "cells"):
            if all(name in p for p in parts):
                out[name] = np.concatenate([np.asarray(p[name]) for p in parts])
        return out

    def _where(self, copies: list, with_lag: bool = True) -> tuple:
        """(arrays, at int (C,), lag int (C,), configuration int (C,), ok bool (C,), the
        first miss's reason): where each copy's current step lies in the table's arrays,
        and whether the table can answer it (``with_lag=False``: its timestep and
        configuration alone, what keys and need maps depend on)."""
        c = len(copies)
        at, lag, conf = np.zeros(c, np.int64), np.zeros(c, np.int64), np.zeros(c, np.int64)
        ok = np.zeros(c, bool)
        arrays = self._episodes_axis(copies)
        reason = None
        for k, cp in enumerate(copies):
            w = cp.world
            why = self.table.step_reason(w, cp.t_send if with_lag else w.t)
            if why is None and arrays is None:
                why = self.table.step_reason(w, cp.t_send) or "it lacks an episode of the " \
                    "copies' split, so every batched step runs live"
            if why is not None:
                reason = reason or why
                continue
            ep = arrays["index"][w.episode.name]
            at[k] = arrays["start"][ep] + w.t
            lag[k] = w.t - cp.t_send
            conf[k] = self.table.config_index[w.configuration]
            ok[k] = True
        return arrays, at, lag, conf, ok, reason

    def _missed(self, reason: str | None, count: int = 0) -> None:
        if reason is not None:
            self.table.report_miss(reason)
            self.table.misses += count

    @staticmethod
    def _variants(copies: list, rows: np.ndarray) -> np.ndarray:
        """int (len(rows), N): each drone's key variant (0 clean, 1 + pool variant)."""
        out = np.zeros((len(rows), copies[0].n), np.int64)
        for r, k in enumerate(rows):
            for d, v in copies[k].world.variant.items():
                out[r, d] = 1 + v
        return out

    # ------------------------------------------------------------ observations
    def keys(self, copies: list) -> tuple[np.ndarray, np.ndarray]:
        arrays, at, _, _, ok, why = self._where(copies, with_lag=False)
        if not ok.all():
            self._missed(why)
            if not ok.any():
                return self.live.keys(copies)
        n = copies[0].n
        keys = np.empty((len(copies), n, copies[0].key_dim), np.float32)
        queries = np.empty_like(keys)
        have = np.flatnonzero(ok)
        if len(have):
            v = self._variants(copies, have)
            drones = np.arange(n)
            keys[have] = arrays["keys"][at[have, None], drones, v]
            queries[have] = arrays["queries" if "queries" in arrays else "keys"][
                at[have, None], drones, v]
        rest = np.flatnonzero(~ok)
        if len(rest):
            keys[rest], queries[rest] = self.live.keys([copies[k] for k in rest])
        return keys, queries

    def needs(self, copies: list) -> np.ndarray:
        arrays, at, _, _, ok, why = self._where(copies, with_lag=False)
        if arrays is not None and "need" not in arrays:
            ok[:] = False
            why = why or "the need maps are not in it (built without a learned need_map)"
        out = np.empty((len(copies), copies[0].n) + tuple(self.table.need_grid), bool)
        have = np.flatnonzero(ok)
        if len(have):
            packed = arrays["need"][at[have, None], np.arange(copies[0].n),
                                    self._variants(copies, have)]
            cells = self.table.need_grid[0] * self.table.need_grid[1]
            out[have] = np.unpackbits(packed, axis=-1)[..., :cells].astype(bool).reshape(
                (len(have), copies[0].n) + tuple(self.table.need_grid))
        rest = np.flatnonzero(~ok)
        if len(rest):
            self._missed(why)
            out[rest] = self.live.needs([copies[k] for k in rest])
        return out

    def cells(self, copies: list, requests: np.ndarray) -> np.ndarray:
        arrays, at, lag, conf, ok, why = self._where(copies)
        if arrays is not None and "cells" not in arrays:
            ok[:] = False
            why = why or "the cells of needed replies are not in it"
        out = np.zeros(requests.shape, np.int64)
        have = np.flatnonzero(ok)
        if len(have):
            out[have] = arrays["cells"][at[have], lag[have], conf[have]]
        rest = np.flatnonzero(~ok)
        if len(rest):
            self._missed(why)
            out[rest] = self.live.cells([copies[k] for k in rest], requests[rest])
        return out

    def coverage(self, copies: list) -> np.ndarray:
        arrays, at, lag, conf, ok, why = self._where(copies)
        out = np.empty((len(copies), copies[0].n, copies[0].n - 1), np.float32)
        have = np.flatnonzero(ok)
        if len(have):
            out[have] = arrays["coverage"][at[have], lag[have], conf[have]]
        rest = np.flatnonzero(~ok)
        if len(rest):
            self._missed(why)
            out[rest] = self.live.coverage([copies[k] for k in rest])
        return out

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

    def step(self, copies: list, delivered: np.ndarray, feedback: bool
             ) -> tuple[np.ndarray, np.ndarray | None, bool]:
        """``LiveScorer.step``'s result, looked up for every copy the table answers at
        once (its rows of this step, the delivered subsets' rows among them); the others
        job by job (``scores``), the rest live."""
        arrays, at, lag, conf, ok, why = self._where(copies)
        n = copies[0].n
        scores = np.empty((len(copies), 2 * n, 2))
        fusion = np.empty((len(copies), n, n - 1, 3), np.float32) if feedback else None
        have = np.flatnonzero(ok)
        if len(have):
            rows = arrays["rows"][at[have], lag[have], conf[have]]  # (B, N, 2^(N-1))
            off = ~np.eye(n, dtype=bool)
            bits = delivered[have][:, off].reshape(len(have), n, n - 1)
            mask = (bits * (1 << np.arange(n - 1))).sum(-1)
            picked = np.take_along_axis(rows, mask[..., None], 2)[..., 0]
            got = np.concatenate([picked, rows[:, :, 0]], 1)  # (B, 2N): fused, local
            filled = (got >= 0).all(1)
            if not filled.all():
                why = why or ("a step whose rows were never filled" if (rows[:, :, 0] < 0)
                              .any() else "a request subset it does not hold (a table of "
                              "askers='needing', asked by a drone that looks clean)")
            answered = have[filled]
            if len(answered):
                scores[answered] = arrays["scores"][got[filled]]
                if feedback:
                    if "feedback" not in arrays:
                        raise ConfigError(f"outcome table {self.table.root} holds no "
                                          f"feedback (built before tables recorded it, or "
                                          f"unregistered); observe_feedback needs one "
                                          f"rebuilt with `main-env env precompute "
                                          f"--outcomes`")
                    fusion[answered] = arrays["feedback"][picked[filled]]
                self.table.hits += 2 * n * len(answered)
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
