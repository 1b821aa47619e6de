"""`main-env demo`: the demo dataset, every policy on its test episodes, the pictures."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from main_env.cli.common import _write_png


def _cmd_demo(args: argparse.Namespace) -> int:
    import numpy as np

    from main_env import swarm_perception_v0
    from main_env.data.generate import ensure_preset
    from main_env.data.store import Dataset
    from main_env.data.view import timestep_picture
    from main_env.files import atomic_write_bytes
    from policies.base import policy_actions, reset_policy, to_env_action
    from policies.evaluate import evaluate_policies, markdown, pareto_png
    from policies.registry import make_policy, shipped

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    root = Path(args.data) if args.data else ensure_preset("demo", seed=args.seed)
    ds = Dataset(root)
    print(f"dataset: {root} ({len(ds)} episodes, {sum(e.num_steps for e in ds)} timesteps, "
          f"{ds.num_drones} drones)")
    ep = ds.split("test")[0] if any(e.split == "test" for e in ds) else ds.episodes[0]
    _write_png(out / "dataset.png", timestep_picture(ep, ep.num_steps // 2))
    names = ["nocomm", "allcomm", "oracle"]
    if shipped("handshake") is not None:
        names.append("handshake")
    ppo = shipped("ppo")
    if ppo is not None:
        names.append("ppo")
    cfg = {"data": ds, "max_cycles": args.max_cycles, "split": "test"}
    doc = evaluate_policies(names, cfg, budgets=[None], episodes=args.episodes,
                            seeds=(args.seed,), progress=not args.quiet)
    print(markdown(doc), end="")
    atomic_write_bytes(out / "pareto.png", pareto_png(doc))
    # One step of the best deployable policy, drawn as the environment renders it.
    env = swarm_perception_v0.parallel_env(**cfg, render_mode="rgb_array")
    policy = make_policy(names[-1] if ppo is not None else "allcomm")
    env.render_caption = names[-1] if ppo is not None else "allcomm"
    obs, infos = env.reset(seed=args.seed)
    reset_policy(policy, env, seed=args.seed)
    bits = policy_actions(policy, obs, infos)
    env.step({a: to_env_action(env, np.asarray(b)) for a, b in bits.items()})
    _write_png(out / "mosaic.png", env.render())
    print(f"demo finished in {time.perf_counter() - t0:.1f} s; wrote {out / 'mosaic.png'}, "
          f"{out / 'pareto.png'} and {out / 'dataset.png'}")
    return 0


def add(sub) -> None:
    """This group's subcommands, on the top-level parser's ``sub``."""
    d = sub.add_parser("demo", help="record the demo dataset (cached), run the environment "
                                    "with NoComm, AllComm, Oracle and the shipped handshake "
                                    "and PPO policies, print IoU (with standard errors) and "
                                    "bytes, draw the mosaic and the Pareto plot")
    d.add_argument("--out", default="demo", help="output folder (default: demo)")
    d.add_argument("--data", default=None, help="use this dataset instead of the demo preset")
    d.add_argument("--seed", type=int, default=0, help="seed of the dataset and the episodes")
    d.add_argument("--episodes", type=int, default=2, help="test episodes per policy")
    d.add_argument("--max-cycles", type=int, default=8, help="steps per episode")
    d.add_argument("--quiet", action="store_true")
    d.set_defaults(func=_cmd_demo)
