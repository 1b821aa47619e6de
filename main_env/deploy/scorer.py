"""The world's role in a swarm run: it alone holds the recording and its ground truth.

Before the flight it writes each drone's own sensor stream (``deploy/onboard.py``) and
hands each drone process an ``Onboard``; after it, it scores what the drones published:
each drone's segmentation per step against the labels (mIoU over the frame and over the
drone's true degraded rectangle, as the environment scores), the local-only output a
reward is measured against (its own MAIN on the drone's camera alone: the counterfactual
only the world evaluates), the bytes the drones logged and the reward formula
(``env.config.compute_reward``), settled by the environment's own core
(``SwarmCore.settle``) from the plan the drones flew. The step record has the
environment's infos' fields (``env/infos.py``), each drone's own apart from the
privileged ones, so a swarm run and an environment run compare field by field.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from main_env.env.comm import StepBytes
from main_env.env.config import simulated_parts
from main_env.env.infos import INFO_FIELDS, PRIVILEGED_FIELDS, agent_infos
from main_env.env.perception import Job
from main_env.env.scenarios import scenario_name
from main_env.env.step import Plan
from main_env.errors import ConfigError


class Scorer:
    """The world of one swarm run: ``env`` (the environment, reset with ``seed``) is what
    it reads the recording, labels, degradations and coverage through."""

    def __init__(self, env_config: dict, seed: int) -> None:
        from main_env.env.swarm_env import SwarmPerceptionEnv

        self.env = env = SwarmPerceptionEnv(**env_config)
        cfg = env.config
        simulated = simulated_parts(cfg)
        named = scenario_name(cfg.scenario)
        if simulated and named is not None:
            raise ConfigError(f"scenario {named!r} simulates its link ({simulated}); "
                              f"the swarm runtime's link is real and cannot fly it: run it "
                              f"in the environment (parallel_env(scenario={named!r}))")
        if cfg.observe_feedback:
            raise ConfigError("observe_feedback: the swarm runtime's drones do not report "
                              "their replies' feedback to their policies; fly it with "
                              "observe_feedback=False, or evaluate feedback policies in "
                              "the environment")
        if simulated:
            raise ConfigError(f"the swarm runtime's link is real: {simulated} (the "
                              f"environment's simulated link) cannot apply to it; expected "
                              f"them unset")
        env.reset(seed=seed)
        self.world = env.world

    def write_streams(self, folder: str | Path) -> list:
        """Each drone's sensor stream, ``folder``/droneI.npz, and its ``Onboard``."""
        from main_env.deploy.onboard import Onboard, write_stream
        from main_env.env.agent_view import AgentView

        env, world = self.env, self.world
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        steps = [world.t0 + s for s in range(world.length)]
        geometry = env.config.registered  # (observe_poses needs a registered swarm)
        view = AgentView(env)
        boards = []
        for d in range(env.n):
            keys = [world.frame_key(d, t) for t in steps]
            records = [world.sensor(k, world.pose_draw) for k in keys] if geometry else None
            path = folder / f"drone{d}.npz"
            write_stream(path, np.stack([world.image(k) for k in keys]), np.array(steps),
                         records)
            boards.append(Onboard.of(d, view, env.config, str(path)))
        return boards

    def score(self, logs: list[dict | None], preds: list[np.ndarray | None]) -> list[dict]:
        """Per step, what the environment's step gives from what the drones logged and
        published (``logs[d]``/``preds[d]`` None: drone d published nothing, its mIoU is
        NaN): {"t", "rewards", "infos" (each drone's own ``INFO_FIELDS``), "privileged"}.
        The runtime grants every request (no budget) and delivers what arrived and
        decoded; a reply a peer sent that did not arrive in time counts as lost."""
        env, world, n = self.env, self.world, self.env.n
        agents = env.possible_agents
        out = []
        world.rewind()
        for s in range(world.length):
            t = world.t
            own = [world.frame_key(d, t) for d in range(n)]
            local = env.score_jobs([Job(k, ()) for k in own])
            fused = np.full((n, 2), np.nan)
            live = [d for d in range(n) if preds[d] is not None and len(preds[d]) > s]
            if live:
                fused[live] = world.score_predictions([own[d] for d in live],
                                                      np.stack([preds[d][s] for d in live]))
            req, delivered = np.zeros((n, n), bool), np.zeros((n, n), bool)
            rx, frx, tx, lost = (np.zeros(n, np.int64) for _ in range(4))
            step_logs = {d: logs[d]["steps"][s] for d in range(n)
                         if logs[d] is not None and len(logs[d]["steps"]) > s}
            for d, st in step_logs.items():
                req[d, st["asked"]] = True
                delivered[d, sorted(set(st["received"]) - set(st["malformed"]))] = True
                rx[d], frx[d], tx[d] = (st["bytes_received"], st["feature_bytes_received"],
                                        st["bytes_sent"])
            for b, st in step_logs.items():  # what b sent that its receiver never had
                for a, nbytes in st["replies_sent"].items():
                    if not delivered[int(a), b]:
                        lost[int(a)] += nbytes
            # the environment's core settles the flown step (its one copy: axis 1)
            nbytes = StepBytes(received=rx[None], feature_received=frx[None],
                               sent=tx[None], lost=lost[None], total=tx.sum()[None])
            res, arrays = env.core.settle(Plan.observed(req[None], delivered[None]),
                                          fused[None], local[None], nbytes=nbytes)
            arrays = {k: v[0] for k, v in arrays.items()}
            out.append({"t": int(t),
                        "rewards": {a: float(res.reward[0, i]) for i, a in enumerate(agents)},
                        "infos": _plain(agent_infos(arrays, agents, INFO_FIELDS)),
                        "privileged": _plain(agent_infos(arrays, agents, PRIVILEGED_FIELDS))})
            world.advance()
        world.rewind()
        return out


def _plain(infos: dict) -> dict:
    """Infos with their arrays as lists (JSON)."""
    return {a: {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in i.items()}
            for a, i in infos.items()}
