"""Many copies of ``swarm_perception_v0`` stepped together: arrays in, arrays out.

``BatchedSwarm(copies, seed, **config)`` holds ``copies`` environments of N drones (each
its own seed, ``seed + k``, its own episodes and link draws; one MAIN and one cache for
all) and steps them with one array of actions. With an outcome table
(``outcomes=ROOT``) a step is array lookups: the link rule, the table's scores and
coverage, the reward formula and the byte accounting run vectorised over every copy
and agent, and MAIN does not run. Without a table, or for a step the table cannot
answer, the copies' segmentations are computed in one batch and each copy steps as a
ParallelEnv would. Either way the numbers are those of ``parallel_env(**config)`` copies
reset with ``seed + k`` and then without a seed (``tests/test_batched.py``).

    venv = BatchedSwarm(copies=64, seed=0, outcomes="runs/outcomes", split="train")
    obs = venv.reset()                          # dict of arrays (copies, N, ...)
    obs, rew, term, trunc, info = venv.step(actions)  # actions int (copies, N, N-1)

``step`` resets a copy whose episode ended (same-step autoreset): its row of ``obs`` is the
new episode's first observation and ``info["final_obs"]`` holds the last one of every
copy (rows of copies that did not end are the current observation). ``info`` is a dict
of arrays (copies, N, ...) with the ParallelEnv infos' fields, dtypes and peer order
(``env/infos.py``) plus ``done`` bool (copies,); ``reset_infos`` holds the same fields
as each copy's latest reset gave them (nothing measured yet). What only the simulator
knows of the last step (the true degraded drones, coverage, the oracle's peers) is
``venv.privileged``, and in ``info["privileged"]`` only with ``privileged_infos=True``.
"""

from __future__ import annotations

import numpy as np

from main_env.env import memory
from main_env.env.actions import array_requests, peer_table
from main_env.env.comm import apply_key_codec
from main_env.env.feedback import feedback_arrays
from main_env.env.infos import PRIVILEGED_FIELDS, batched_infos, reset_info_arrays
from main_env.env.observation import budget_level, build_observation
from main_env.env.step import Plan, Scores, plan, settle
from main_env.errors import ActionError, ConfigError


class BatchedSwarm:
    """``copies`` environments stepped with arrays (see the module docstring)."""

    def __init__(self, copies: int = 8, seed: int = 0, **config) -> None:
        from main_env import swarm_perception_v0

        if not isinstance(copies, (int, np.integer)) or copies < 1:
            raise ConfigError(f"copies must be a positive integer, got {copies!r}")
        first = swarm_perception_v0.parallel_env(**config)
        config = dict(config, model=first.model)
        self.envs = [first] + [swarm_perception_v0.parallel_env(**config)
                               for _ in range(copies - 1)]
        for e in self.envs[1:]:  # one cache, one table (its memory maps opened once)
            e.perception = first.perception
            e.outcomes = first.outcomes
            e.world.frames = first.world.frames  # recorded frames: read once for all
        self.copies, self.n = int(copies), first.n
        self.seed = seed
        self.config = first.config
        self.possible_agents = list(first.possible_agents)
        self.observation_space = first.observation_space(self.possible_agents[0])
        self.action_space = first.action_space(self.possible_agents[0])
        n = self.n
        self._peers = peer_table(n)
        self._offdiag = ~np.eye(n, dtype=bool)
        self._bit = 1 << np.arange(n - 1)
        self.table = first.outcomes
        self._arrays: dict | None = None
        self.lookups = 0  # steps answered by the table
        self.live_steps = 0  # steps that ran MAIN (no table, or one it could not answer)
        self._obs: dict | None = None
        self.reset_infos: dict[str, np.ndarray] = {}  # filled by reset()
        # what only the simulator knows of the last step (or reset), arrays (copies, N,
        # ...): env/infos.py's PRIVILEGED_FIELDS; for evaluation, never for a policy
        self.privileged: dict[str, np.ndarray] = {}

    # ------------------------------------------------------------------ episodes
    def reset(self, seed: int | None = None, seeds: list | None = None,
              options: list | None = None) -> dict[str, np.ndarray]:
        """Reset every copy and return the first observations, arrays (copies, N, ...).
        Copy k is seeded with ``seed + k`` (default: the constructor's seed), or with
        ``seeds[k]`` when a list is given (None: the copy's stream goes on)."""
        if seeds is None:
            base = self.seed if seed is None else seed
            seeds = [base + k for k in range(self.copies)]
        if len(seeds) != self.copies:
            raise ConfigError(f"seeds must hold one entry per copy ({self.copies}), got "
                              f"{len(seeds)}")
        memory.trim()  # (each copy's start is its ParallelEnv's reset without the dicts)
        for k, e in enumerate(self.envs):
            e.start(seeds[k])
        # the infos at reset, with the fields and shapes of every step's (env/infos.py)
        fresh = reset_info_arrays(np.stack([e.degraded_mask() for e in self.envs]))
        self.reset_infos = self._split(fresh)
        self._obs = self._observe()
        return self._obs

    def _observe(self, which: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The observations of the copies ``which`` (default all), as each ParallelEnv's
        ``_observe`` makes them: the keys looked up for all of them at once where the
        table holds every one's step."""
        envs = self.envs if which is None else [self.envs[k] for k in which]
        b, n = len(envs), self.n
        env0 = self.envs[0]
        image = np.empty((b, n, env0.h, env0.w, 3), np.uint8)
        drones = list(range(n))
        for c, e in enumerate(envs):
            e.world.images(e.world.t, drones, out=image[c])
        keys = None
        if self.config.observe_poses or (both := self._table_keys(envs)) is None:
            keys = [[e.world.frame_key(d, e.world.t) for d in range(n)] for e in envs]
            both = [np.stack(x) for x in zip(*[e.descriptors(k) for e, k
                                               in zip(envs, keys, strict=True)],
                                             strict=True)]
        sent, queries = both
        heard = apply_key_codec(sent, self.config.key_codec)
        poses = None
        if self.config.observe_poses:
            poses = np.stack([e.broadcast_poses(k) for e, k in zip(envs, keys,
                                                                   strict=True)])
        return build_observation(
            image, heard[:, self._peers], queries,
            budget_level(env0.link.bandwidth_budget, env0.max_step_bytes),
            poses, None if poses is None else poses[:, self._peers], copy=False,
            feedback=np.stack([e.feedback for e in envs])
            if self.config.observe_feedback else None,
            need=np.stack([e.needs([e.world.frame_key(d, e.world.t) for d in range(n)])
                           for e in envs]) if self.config.need_map else None)

    # ------------------------------------------------------------------ step
    def _requests(self, actions) -> np.ndarray:
        """bool (copies, N, N) requests of an action array, checked."""
        return array_requests(actions, self.n, self.config.single_request, (self.copies,))

    def step(self, actions) -> tuple:
        """Step every copy; see the module docstring for what comes back."""
        if self._obs is None:
            raise ActionError("call reset() before step()")
        req = self._requests(actions)
        out = self._step_table(req) if self.table is not None else None
        if out is None or isinstance(out, Plan):  # (a plan made before the table missed)
            out = self._step_live(req, out)
            self.live_steps += 1
        else:
            self.lookups += 1
        rewards, infos = out
        done = np.array([e.world.advance() for e in self.envs])
        final = self._observe()
        obs = final
        ended = np.flatnonzero(done)
        if len(ended):
            for k in ended:
                self.envs[k].start()  # no seed: the copy's own stream goes on
            fresh = reset_info_arrays(np.stack([self.envs[k].degraded_mask()
                                                for k in ended]))
            for name, v in batched_infos(fresh).items():
                self.reset_infos[name][ended] = v
            if self.config.privileged_infos:
                for name, v in batched_infos(fresh, PRIVILEGED_FIELDS).items():
                    self.reset_infos["privileged"][name][ended] = v
            # the ended copies' first observations over a copy of the final ones
            obs = {k: v.copy() for k, v in final.items()}
            for k, v in self._observe(ended).items():
                obs[k][ended] = v
        infos["done"] = done
        infos["final_obs"] = final
        self._obs = obs
        term = np.zeros((self.copies, self.n), bool)
        trunc = np.repeat(done[:, None], self.n, 1)
        return obs, rewards, term, trunc, infos

    def _plan(self, req: np.ndarray) -> Plan:
        """The step core's plan for every copy (``env/step.py``)."""
        env0 = self.envs[0]
        # one size for every message, or (send="needed") each copy's per pair
        sizes = env0.message_bytes if env0.config.send != "needed" else np.stack(
            [e.pair_bytes(r, e.t_send) for e, r in zip(self.envs, req, strict=True)])
        positions = None
        if env0.link.model.needs_positions:
            positions = np.stack([e.positions(1)[0] for e in self.envs])
        return plan(req, sizes, env0.rule, [e.link_state for e in self.envs], positions)

    def _table_arrays(self) -> dict | None:
        """The table's episodes as dense arrays over every episode of the copies' split
        (None when it lacks one of them: such steps run live)."""
        if self._arrays is None:
            eps = self.envs[0].episodes
            parts = [self.table.episode(ep.name) for ep in eps]
            if any(p is None for p in parts):
                self._arrays = {}
            else:
                offsets = np.cumsum([0] + [len(p["scores"]) for p in parts[:-1]])
                rows = [np.asarray(p["rows"]).astype(np.int64) for p in parts]
                self._arrays = {
                    "index": {ep.name: i for i, ep in enumerate(eps)},
                    # every episode's rows (into the scores of all) and coverage on one
                    # timestep axis, from row_start[episode]
                    "row_start": np.cumsum([0] + [len(r) for r in rows[:-1]]),
                    "rows": np.concatenate([np.where(r >= 0, r + o, r)
                                            for r, o in zip(rows, offsets, strict=True)]),
                    "scores": np.concatenate([np.asarray(p["scores"]) for p in parts]),
                    "coverage": np.concatenate([np.asarray(p["coverage"]) for p in parts]),
                    # every episode's keys (and queries) on one timestep axis
                    "start": np.cumsum([0] + [len(p["keys"]) for p in parts[:-1]]),
                    "held": np.array([len(p["keys"]) for p in parts]),
                    "keys": np.concatenate([np.asarray(p["keys"]) for p in parts])}
                if all("feedback" in p for p in parts):
                    self._arrays["feedback"] = np.concatenate([np.asarray(p["feedback"])
                                                               for p in parts])
                self._arrays["queries"] = (self._arrays["keys"] if "queries" not in parts[0]
                                           else np.concatenate([np.asarray(p["queries"])
                                                                for p in parts]))
        return self._arrays or None

    def _table_keys(self, envs: list) -> tuple[np.ndarray, np.ndarray] | None:
        """(keys, queries) float32 (copies, N, D) of the copies ``envs``' current frames,
        looked up at once (``OutcomeTable.keys`` for each); None unless the table holds
        every one's configuration and step."""
        arrays = self._table_arrays() if self.table is not None else None
        if arrays is None:
            return None
        n, index = self.n, self.table.config_index
        at = np.empty((len(envs), n), np.int64)
        variant = np.zeros((len(envs), n), np.int64)
        for c, e in enumerate(envs):
            w = e.world
            ep = arrays["index"][w.episode.name]
            if w.t >= arrays["held"][ep] or w.configuration not in index:
                return None
            at[c] = arrays["start"][ep] + w.t
            for d, v in w.variant.items():
                variant[c, d] = 1 + v
        drones = np.arange(n)
        return (arrays["keys"][at, drones, variant],
                arrays["queries"][at, drones, variant])

    def _step_table(self, req: np.ndarray) -> tuple | None:
        arrays = self._table_arrays()
        if arrays is None:
            lacking = [ep.name for ep in self.envs[0].episodes
                       if self.table.episode(ep.name) is None]
            more = ", ..." if len(lacking) > 3 else ""
            self.table.report_miss(f"it lacks {len(lacking)} episodes of the copies' split "
                                   f"({', '.join(lacking[:3])}{more}), so every batched "
                                   f"step runs live")
            return None
        n = self.n
        index = self.table.config_index
        spots = []
        for e in self.envs:
            w = e.world
            c = index.get(w.configuration)
            why = self.table.step_reason(w, e.t_send)
            if c is None or why is not None:
                self.table.report_miss(why or "a configuration it was not built with")
                return None
            spots.append((arrays["row_start"][arrays["index"][w.episode.name]] + w.t,
                          w.t - e.t_send, c))
        at, lag, c = np.array(spots).T
        rows = arrays["rows"][at, lag, c]  # (B, N, M)
        if (rows[:, :, 0] < 0).any():
            self.table.report_miss("a step whose rows were never filled")
            return None
        p = self._plan(req)
        bits = p.delivered[:, self._offdiag].reshape(self.copies, n, n - 1)
        mask = (bits * self._bit).sum(-1)
        picked = np.take_along_axis(rows, mask[..., None], 2)[..., 0]
        if (picked < 0).any():
            self.table.report_miss("a request subset it does not hold (a table of "
                                   "askers='needing', asked by a drone that looks clean)")
            return p  # the link has drawn this step: the live step goes on from it
        fused = arrays["scores"][picked]
        local = arrays["scores"][rows[:, :, 0]]
        coverage = arrays["coverage"][at, lag, c]
        fusion = None
        if self.config.observe_feedback:
            if "feedback" not in arrays:
                raise ConfigError(f"outcome table {self.table.root} holds no feedback; "
                                  f"observe_feedback needs one rebuilt with `main-env env "
                                  f"precompute --outcomes`")
            fusion = arrays["feedback"][picked]
        for e in self.envs:
            e.outcomes.hits += 2 * n
        return self._finish(p, fused, local, coverage, fusion)

    def _step_live(self, req: np.ndarray, p: Plan | None = None) -> tuple:
        """Every copy's segmentations in one batch, then each copy's own scoring (``p``:
        this step's plan where it is already made)."""
        p = self._plan(req) if p is None else p
        fused, local, coverage, jobs = [], [], [], []
        plans = []
        for e, d in zip(self.envs, p.delivered, strict=True):
            mine = sum(e.jobs_for(d, e.t_send), [])
            plans.append((e, mine))
            jobs += [(e, j) for j in mine if not e.world.scored(j)]
        if jobs:
            owner = {}
            for e, j in jobs:
                owner[j.receiver] = e
                for m in j.messages:
                    owner[m.sender] = e
                    owner[m.carried] = e  # a stale sender's features are another frame's
            sensors = None
            if self.envs[0].world.registered:
                def sensors(key, draw):
                    return owner[key].world.sensor(key, draw)
            self.envs[0].perception.segment([j for _, j in jobs],
                                            lambda key: owner[key].world.image(key), sensors)
        fusion = []
        for (e, mine), d in zip(plans, p.delivered, strict=True):
            s = e.scores(mine)
            fused.append(s[:self.n])
            local.append(s[self.n:])
            coverage.append(e.coverage(e.world.t, e.t_send))
            if self.config.observe_feedback:
                fusion.append(e.step_feedback(d, e.t_send, mine[:self.n]))
        return self._finish(p, np.stack(fused), np.stack(local), np.stack(coverage),
                            np.stack(fusion) if fusion else None)

    def _finish(self, p: Plan, fused, local, coverage, fusion=None) -> tuple:
        """Rewards and infos from the scores (copies, N, 2), by the step core; with
        ``observe_feedback`` each copy's feedback from ``fusion`` (copies, N, N-1, 3)."""
        if fusion is not None:
            got = feedback_arrays(p.requests, p.delivered, p.sizes,
                                  self.envs[0].message_bytes, fusion)
            for e, f in zip(self.envs, got, strict=True):
                e.feedback = f
        res = settle(p, Scores.of(fused), Scores.of(local), self.envs[0].rule)
        degraded = np.stack([e.degraded_mask() for e in self.envs])
        infos = self._split(res.info_arrays(degraded, coverage,
                                            [e.world.t for e in self.envs]))
        return res.reward, infos

    def _split(self, arrays: dict) -> dict:
        """The agents' infos of ``arrays``; the privileged fields kept as
        ``self.privileged`` (and, with ``privileged_infos``, in ``infos["privileged"]``)."""
        self.privileged = batched_infos(arrays, PRIVILEGED_FIELDS)
        infos = batched_infos(arrays)
        if self.config.privileged_infos:
            infos["privileged"] = self.privileged
        return infos

    # ------------------------------------------------------------------ extras
    def close(self) -> None:
        for e in self.envs:
            e.close()
