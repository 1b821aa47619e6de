"""`main-env dataset`: generate, verify, summarise and view a recorded dataset."""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from main_env.cli.common import PRESET_CHOICES, _write_png


def _cmd_generate(args: argparse.Namespace) -> int:
    from main_env.data.generate import generate, preset_config

    cfg = preset_config(args.preset, episodes=args.episodes)
    t0 = time.perf_counter()
    root = generate(args.out, cfg, seed=args.seed, workers=args.workers,
                    progress=not args.quiet)
    frames = cfg.total_episodes * cfg.steps * cfg.swarm.num_drones
    print(f"{root}: {cfg.total_episodes} episodes, {frames} drone-frames "
          f"({time.perf_counter() - t0:.1f} s)")
    return 0


def _cmd_verify(args: argparse.Namespace) -> int:
    from main_env.data.store import verify

    summary = verify(args.dir)
    print(f"{args.dir}: OK ({summary['episodes']} episodes, {summary['frames']} drone-frames, "
          f"every checksum and schema checked)")
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    from main_env.data.store import Dataset
    from main_env.data.view import summarize

    info = summarize(Dataset(args.dir), overlap_samples=args.samples)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"dataset   {info['root']}  (preset {info['preset']}, seed {info['seed']})")
    print(f"episodes  {info['episodes']}  {info['splits']}")
    print(f"frames    {info['frames']} drone-frames, {info['drones']} drones, "
          f"{info['image'][0]}x{info['image'][1]} px, {info['bytes'] / 1e6:.1f} MB")
    print("classes   " + ", ".join(f"{k} {100 * v:.1f}%"
                                   for k, v in info["class_frequency"].items()))
    ov = info["cross_overlap"]
    print(f"overlap   cross-drone pairs at the same t ({ov['pairs_sampled']} sampled): mean "
          f"{100 * ov['mean']:.0f}% of cells matched; none {100 * ov['none (<5%)']:.0f}%, "
          f"partial {100 * ov['partial (5-50%)']:.0f}%, heavy {100 * ov['heavy (>=50%)']:.0f}%")
    print(f"          per drone: best peer sees {100 * ov['best_peer_mean']:.0f}% of its view "
          f"on average; {100 * ov['drones with a heavy peer']:.0f}% have a peer seeing half "
          f"of it, {100 * ov['drones with a heavy and a light peer']:.0f}% such a peer and "
          f"one that does not")
    return 0


def _cmd_coverage(args: argparse.Namespace) -> int:
    from main_env.data.coverage import LARGE_GAIN, rectangle_coverage, summary
    from main_env.data.store import Dataset

    ds = Dataset(args.dir)
    s = summary(rectangle_coverage(ds, args.split, tuple(args.size), args.rects, args.every,
                                   seed=args.seed))
    if args.json:  # what was measured, on what, beside the figures
        command = (f"main-env dataset coverage DATA --split {args.split} --size "
                   f"{args.size[0]:g} {args.size[1]:g} --rects {args.rects} --every "
                   f"{args.every} --seed {args.seed} --json")
        print(json.dumps({"command": command, "preset": ds.manifest.get("preset"),
                          "seed": ds.manifest.get("seed"),
                          "split": args.split, "size": list(args.size), "rects": args.rects,
                          "every": args.every, "rect_seed": args.seed, **s}, indent=2))
        return 0
    print(f"{args.dir} ({args.split}): {s['drone_steps']} degraded drone-steps, "
          f"{s['situations']} situations (episode, drone, rectangle of side "
          f"{args.size[0]:g}-{args.size[1]:g})")
    print(f"best single peer  mean {s['best_mean']:.1f} %, median {s['best_median']:.1f} %")
    print(f"all peers (union) mean {s['union_mean']:.1f} %, median {s['union_median']:.1f} %")
    print(f"union - best      mean {s['gain_mean']:.1f} points, median "
          f"{s['gain_median']:.1f}; {100 * s['gain_large_share']:.1f} % of drone-steps gain "
          f">= {LARGE_GAIN:g}")
    return 0


def _cmd_view(args: argparse.Namespace) -> int:
    from main_env.data.store import Dataset
    from main_env.data.view import timestep_picture
    from main_env.errors import ConfigError

    ds = Dataset(args.dir)
    if not 0 <= args.episode < len(ds):
        raise ConfigError(f"--episode {args.episode} is outside 0..{len(ds) - 1}")
    ep = ds.episodes[args.episode]
    t = ep.num_steps // 2 if args.t is None else args.t
    if not 0 <= t < ep.num_steps:
        raise ConfigError(f"--t {t} is outside 0..{ep.num_steps - 1} for {ep.name}")
    out = Path(args.out)
    if out.suffix.lower() != ".png":
        raise ConfigError(f"--out {out} must end in .png")
    _write_png(out, timestep_picture(ep, t))
    print(f"wrote {out} ({ep.name}, t={t})")
    return 0


def add(sub) -> None:
    """This group's subcommands, on the top-level parser's ``sub``."""
    ds = sub.add_parser("dataset", help="generate, verify, summarise or view a dataset")
    dsub = ds.add_subparsers(dest="dataset_command", metavar="ACTION")
    dsub.required = True
    g = dsub.add_parser("generate", help="record a dataset (resumable)")
    g.add_argument("--out", required=True, help="dataset folder to write (created)")
    g.add_argument("--preset", default="swarm-city-v1", choices=PRESET_CHOICES,
                   metavar="PRESET", help="dataset preset: %(choices)s (default: "
                                          "swarm-city-v1)")
    g.add_argument("--episodes", type=int, default=None,
                   help="total episodes, spread over the splits (default: the preset's)")
    g.add_argument("--seed", type=int, default=0, help="seed (default: 0)")
    g.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="worker processes (default: min(2, CPUs))")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    g.set_defaults(func=_cmd_generate)
    v = dsub.add_parser("verify", help="check every checksum and the schema")
    v.add_argument("dir")
    v.set_defaults(func=_cmd_verify)
    i = dsub.add_parser("info", help="print a summary of a dataset")
    i.add_argument("dir")
    i.add_argument("--samples", type=int, default=24,
                   help="timesteps sampled for the overlap statistics (default: 24)")
    i.add_argument("--json", action="store_true", help="print JSON")
    i.set_defaults(func=_cmd_info)
    c = dsub.add_parser("coverage", help="how much of a dirty rectangle the best peer and "
                                         "all peers see (ground truth)")
    c.add_argument("dir")
    c.add_argument("--split", default="test", help="split to measure (default: test)")
    c.add_argument("--size", type=float, nargs=2, default=[0.3, 0.6], metavar=("MIN", "MAX"),
                   help="rectangle sides as fractions of the image's (default: 0.3 0.6)")
    c.add_argument("--rects", type=int, default=4,
                   help="rectangles per drone and episode (default: 4)")
    c.add_argument("--every", type=int, default=2, help="every k-th step (default: 2)")
    c.add_argument("--seed", type=int, default=0, help="the rectangles' seed (default: 0)")
    c.add_argument("--json", action="store_true", help="print JSON")
    c.set_defaults(func=_cmd_coverage)
    w = dsub.add_parser("view", help="draw one timestep: rgb, semantic, depth, matches")
    w.add_argument("dir")
    w.add_argument("--out", required=True, help="PNG file to write")
    w.add_argument("--episode", type=int, default=0, help="episode index (default: 0)")
    w.add_argument("--t", type=int, default=None, help="timestep (default: the middle)")
    w.set_defaults(func=_cmd_view)
