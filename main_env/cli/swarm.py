"""`main-env swarm run`: one recorded episode, one process per drone."""

from __future__ import annotations

import argparse

from main_env.cli.common import CODEC_CHOICES, REGISTRATION_KEYS, add_registration_args


def _cmd_swarm_run(args: argparse.Namespace) -> int:
    import numpy as np

    from main_env.deploy import SwarmConfig, run_swarm
    from main_env.errors import ConfigError

    kill = {}
    for spec in args.kill or []:
        d, sep, t = spec.partition("@")
        if not sep or not d.isdigit() or not t.isdigit():
            raise ConfigError(f"--kill {spec!r}: expected DRONE@STEP, e.g. 3@2")
        kill[int(d)] = int(t)
    cfg = SwarmConfig(data=args.data, split=args.split, seed=args.seed, steps=args.steps,
                      policy=args.policy, codec=args.codec, timeout_s=args.timeout,
                      host=args.host, kill=kill, curve=args.curve, keys=args.keys,
                      env={k: getattr(args, k) for k in REGISTRATION_KEYS
                           if getattr(args, k) is not None})
    doc = run_swarm(cfg, args.out, drones=args.drones)
    tot = doc["totals"]
    for d in doc["per_drone"]:
        log = d["log"]
        if log is None:
            print(f"drone {d['drone']}: exited {d['exitcode']} (killed at step "
                  f"{d['killed_at']})" if d["killed_at"] is not None else
                  f"drone {d['drone']}: FAILED, exit code {d['exitcode']}")
            continue
        lat = [v for s in log["steps"] for v in s["feature_latency_ms"].values()]
        rx = sum(s["bytes_received"] for s in log["steps"])
        to = sum(len(s["timed_out"]) for s in log["steps"])
        print(f"drone {d['drone']}{' (degraded)' if d['degraded'] else ''}: "
              f"{len(log['steps'])} steps, {rx / 1e6:.2f} MB received, "
              f"{log['bytes_sent'] / 1e6:.2f} MB sent, {to} timeouts, feature request "
              f"median {np.median(lat) if lat else float('nan'):.1f} ms")
    med = tot["feature_latency_ms_median"]
    print(f"{doc['drones']} drones, {doc['wall_seconds']:.1f} s: {tot['feature_requests']} "
          f"feature requests, {tot['timeouts']} timed out, "
          f"{tot['bytes_received'] / 1e6:.2f} MB on the wire, median latency "
          f"{med if med is not None else float('nan'):.1f} ms"
          f"{', CURVE-encrypted' if doc['curve'] else ''}; mean reward "
          f"{tot['mean_reward']:.4f} (scored by the world); wrote {args.out}/swarm.json")
    failed = [d for d in doc["per_drone"] if d["exitcode"] != 0 and d["killed_at"] is None]
    return 1 if failed else 0


def add(sub) -> None:
    """This group's subcommands, on the top-level parser's ``sub``."""
    sw = sub.add_parser("swarm", help="run the swarm as one process per drone, exchanging "
                        "real messages (ZeroMQ over TCP)")
    swsub = sw.add_subparsers(dest="swarm_cmd", required=True)
    sr = swsub.add_parser("run", help="one recorded episode, one process per drone")
    sr.add_argument("--drones", type=int, default=None,
                    help="check: the dataset's drone count (one process each)")
    sr.add_argument("--data", default=None, help="a recorded dataset (default: demo preset)")
    sr.add_argument("--split", default="test", choices=["train", "val", "test", "all"])
    sr.add_argument("--seed", type=int, default=0,
                    help="the environment's reset seed (episode, degradations)")
    sr.add_argument("--steps", type=int, default=8)
    sr.add_argument("--policy", default="allcomm",
                    help="nocomm, allcomm, randomK, handshake:DIR or ppo:DIR")
    sr.add_argument("--codec", default="fp16", choices=CODEC_CHOICES, metavar="CODEC",
                    help="%(choices)s (default: fp16)")
    sr.add_argument("--timeout", type=float, default=5.0,
                    help="seconds a drone waits for a peer's reply")
    sr.add_argument("--host", default="127.0.0.1", help="interface the drones bind")
    sr.add_argument("--curve", default="auto", choices=["auto", "on", "off"],
                    help="ZeroMQ CURVE (authenticated, encrypted links): auto = on unless "
                         "--host is loopback")
    sr.add_argument("--keys", default=None, metavar="DIR",
                    help="the swarm's CURVE keys (made there if absent; copy the folder to "
                         "every host); default: fresh keys per run")
    sr.add_argument("--kill", action="append", metavar="DRONE@STEP",
                    help="fault injection: that drone's process dies at that step")
    sr.add_argument("--out", default="runs/swarm")
    add_registration_args(sr)
    sr.set_defaults(func=_cmd_swarm_run)
