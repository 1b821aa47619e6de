"""The distributed swarm runtime: one process per drone, real messages between them.

Three roles (``run_swarm`` = ``prepare_swarm``, ``fly_swarm``, ``score_swarm``):

- The world (``deploy/scorer.py``) alone holds the recording and its ground truth. It
  writes each drone's own sensor stream (``deploy/onboard.py``: its camera as the lens
  shows it, and in a registered swarm its depth, pose estimate and intrinsics) and, after
  the flight, scores what the drones published.
- Each drone process holds its ``Onboard`` only: that stream, the configuration, its MAIN
  and its policy's ``AgentView``. It never opens the dataset; peers' data reaches it as
  messages. It has two ZeroMQ sockets on TCP (loopback by default): a ROUTER that takes
  peers' keys and answers their requests, and a DEALER per peer.

Per timestep a drone (``deploy/drone.py``'s ``DroneNode``; its server thread is
``deploy/server.py``)

1. encodes its image, publishes its features and pooling-switch codes for its server,
   and pushes its key (with ``observe_poses``, its pose estimate too) to every peer,
   unasked, as the environment broadcasts keys;
2. waits for the peers' keys (at most ``timeout_s``), builds the observation the
   environment would give it, and lets its policy choose whom to ask;
3. requests those peers' features, serialized with the environment's codec (fp32, fp16
   or int8; switch codes packed 2 bits each), waiting at most ``timeout_s``;
4. aligns what arrived with MAIN (in a registered swarm, ``alignment="pose"`` or
   ``"pose+learned"``: each reply also carries the sender's pose estimate, intrinsics and
   sub-sampled depth, and the drone warps it with its own pose estimate, the
   environment's ``registration.register``; with ``send="needed"`` the request carries
   the drone's pose, intrinsics and dirt-estimate mask, and the peer answers with only
   the cells its warp fills there, ``wire.needed_reply``), fuses (``perception.fuse``,
   the environment's own code), decodes locally and publishes its segmentation.

Every message is a 32-byte ``comm.Header`` (kind, codec, sender, receiver, timestep,
request id, shape, payload size) and its payload, the header the environment charges: the
bytes each drone logs as sent and received are the environment's counts for the same
step, exactly (tests/test_swarm.py). A server refuses and counts a message whose header
is malformed, not addressed to it, or (CURVE) names another sender than the drone whose
key signed it. A peer that does not answer in time (killed, hung) is skipped: the drone
fuses what did arrive, or keeps its local output.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from main_env.deploy.drone import DroneNode, run_drone
from main_env.deploy.links import SwarmKeys
from main_env.deploy.server import read_message
from main_env.errors import ConfigError

__all__ = ["SwarmConfig", "DroneNode", "run_swarm", "prepare_swarm", "fly_swarm",
           "score_swarm", "read_message"]


@dataclass(frozen=True)
class SwarmConfig:
    data: str | None = None  # a recorded dataset; None: the demo preset
    split: str = "test"
    seed: int = 0  # the environment's reset seed: episode, degraded drones, rectangles
    steps: int = 4
    policy: str = "allcomm"  # a deployable policy: nocomm, allcomm, handshake:DIR, ppo:DIR
    codec: str = "fp16"
    timeout_s: float = 5.0
    host: str = "127.0.0.1"
    # ZeroMQ CURVE on every link (authenticated and encrypted): "auto" turns it on when
    # the drones bind anything but loopback; "on" or "off" force it.
    curve: str = "auto"
    # A folder of the swarm's CURVE keys (made there on first use, then read: copy it to
    # every host of a multi-host run); None: fresh keys for this run only.
    keys: str | None = None
    # Fault injection: drone -> timestep at which its process dies (os._exit, no goodbye).
    kill: dict = field(default_factory=dict)
    env: dict = field(default_factory=dict)  # further EnvConfig keywords

    def env_config(self) -> dict:
        return {"data": self.data, "split": self.split, "max_cycles": self.steps,
                "codec": self.codec, **self.env}

    def uses_curve(self) -> bool:
        if self.curve not in ("auto", "on", "off"):
            raise ConfigError(f"curve must be auto, on or off, got {self.curve!r}")
        loopback = self.host in ("127.0.0.1", "localhost", "::1")
        return self.curve == "on" or (self.curve == "auto" and not loopback)


# ---------------------------------------------------------------------- the swarm
def prepare_swarm(cfg: SwarmConfig, out: str | os.PathLike, drones: int | None = None):
    """The world's part before a flight: checks the config, writes each drone's sensor
    stream into ``out``/sensors and returns (the ``Scorer``, each drone's ``Onboard``)."""
    from main_env.deploy.scorer import Scorer
    from policies.registry import make_policy

    make_policy(cfg.policy)  # unknown names and privileged ones (no env): ConfigError
    scorer = Scorer(cfg.env_config(), cfg.seed)
    n = scorer.env.n
    if drones is not None and drones != n:
        raise ConfigError(f"--drones {drones}: the dataset records {n} drones; expected "
                          f"{n} (one process per recorded drone)")
    bad = [d for d in cfg.kill if not 0 <= int(d) < n]
    if bad:
        raise ConfigError(f"kill names drones {bad}; expected indices in 0..{n - 1}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return scorer, scorer.write_streams(out / "sensors")


def fly_swarm(cfg: SwarmConfig, boards: list, out: str | os.PathLike) -> dict:
    """Start one process per drone, each given only its ``Onboard``; wait for them.
    Returns {"curve", "wall_seconds", "per_drone": [{drone, exitcode, killed_at, log}]}
    (the segmentations each published: ``out``/droneI.npy)."""
    n = len(boards)
    out = Path(out)
    keys = None
    if cfg.uses_curve():
        keys = SwarmKeys.in_folder(cfg.keys, n) if cfg.keys else SwarmKeys.generate(n)
    ctx = mp.get_context("spawn")
    port_q, ports_qs = ctx.Queue(), [ctx.Queue() for _ in range(n)]
    procs = [ctx.Process(target=run_drone, args=(cfg, ports_qs[i], port_q, str(out), keys),
                         name=f"drone{i}") for i in range(n)]
    t_start = time.perf_counter()
    for q, board in zip(ports_qs, boards, strict=True):
        q.put(board)
    for p in procs:
        p.start()
    ports = {}
    while len(ports) < n:
        i, port = port_q.get(timeout=300)
        ports[i] = port
    for q in ports_qs:
        q.put(ports)
    for p in procs:
        p.join()
    wall = time.perf_counter() - t_start
    per_drone = []
    for i, p in enumerate(procs):
        path = out / f"drone{i}.json"
        per_drone.append({"drone": i, "exitcode": p.exitcode, "killed_at": cfg.kill.get(i),
                          "log": json.loads(path.read_text()) if path.exists() else None})
    return {"curve": keys is not None, "wall_seconds": wall, "per_drone": per_drone}


def score_swarm(cfg: SwarmConfig, scorer, flight: dict, out: str | os.PathLike) -> dict:
    """The world's part after a flight: each step scored from what the drones published
    (``Scorer.score``), the summary written to ``out``/swarm.json and returned."""
    out = Path(out)
    logs = [d["log"] for d in flight["per_drone"]]
    preds = [np.load(out / f"drone{d['drone']}.npy") if d["log"] is not None else None
             for d in flight["per_drone"]]
    env, world = scorer.env, scorer.world
    for d in flight["per_drone"]:  # what only the world knows, beside each drone's log
        d["degraded"] = d["drone"] in world.degraded
    summary = {"config": {**asdict(cfg), "kill": {str(k): v for k, v in cfg.kill.items()}},
               "drones": env.n, "episode": world.episode.name, "t0": int(world.t0),
               **flight, "steps": scorer.score(logs, preds)}
    summary["totals"] = _totals(summary)
    (out / "swarm.json").write_text(json.dumps(summary, indent=1))
    return summary


def run_swarm(cfg: SwarmConfig, out: str | os.PathLike, drones: int | None = None) -> dict:
    """One recorded episode flown by one process per drone (``prepare_swarm``,
    ``fly_swarm``, ``score_swarm``): the summary, also in ``out``/swarm.json."""
    scorer, boards = prepare_swarm(cfg, out, drones)
    return score_swarm(cfg, scorer, fly_swarm(cfg, boards, out), out)


def _totals(summary: dict) -> dict:
    lat, rx, requests, timeouts = [], 0, 0, 0
    for d in summary["per_drone"]:
        if not d["log"]:
            continue
        for s in d["log"]["steps"]:
            lat += list(s["feature_latency_ms"].values())
            rx += s["bytes_received"]
            requests += len(s["asked"])
            timeouts += len(s["timed_out"])
    rewards = [r for s in summary["steps"] for r in s["rewards"].values()]
    return {"feature_requests": requests, "timeouts": timeouts, "bytes_received": rx,
            "mean_reward": float(np.nanmean(rewards)) if rewards else None,
            "feature_latency_ms_median": float(np.median(lat)) if lat else None,
            "feature_latency_ms_p90": float(np.percentile(lat, 90)) if lat else None}
