"""`main-env env`: render an episode, precompute an alignment store or an outcome table."""

from __future__ import annotations

import argparse
from pathlib import Path

from main_env.cli.common import (
    CODEC_CHOICES,
    REGISTRATION_KEYS,
    _env_from_args,
    _write_png,
    add_key_args,
    add_registration_args,
)


def _cmd_env_render(args: argparse.Namespace) -> int:
    import numpy as np
    from tqdm.auto import tqdm

    from main_env.env.video import write_video
    from main_env.errors import ConfigError

    out = Path(args.out)
    if out.suffix.lower() not in (".mp4", ".gif", ".png"):
        raise ConfigError(f"--out {out} must end in .mp4 or .gif (the episode) or .png (the "
                          f"mosaic of step --step)")
    if args.step is not None and out.suffix.lower() != ".png":
        raise ConfigError("--step: the step of a .png mosaic (give --out FILE.png)")
    from policies.base import policy_actions, reset_policy, to_env_action
    from policies.registry import check_policy, make_policy

    check_policy(args.policy)  # an unknown name fails before the environment opens
    extra = {k: getattr(args, k) for k in REGISTRATION_KEYS if getattr(args, k) is not None}
    env = _env_from_args(args, split=args.split, render_mode="rgb_array",
                         max_cycles=args.max_cycles, **extra)
    policy = make_policy(args.policy, env)
    env.render_caption = args.policy + (
        f", alignment {env.config.aligner.name} (pose noise "
        f"{env.config.sensor_noise().position_m:g} m / "
        f"{env.config.sensor_noise().rotation_deg:g} deg)" if env.config.registered else "")
    obs, infos = env.reset(seed=args.seed)
    reset_policy(policy, env, seed=args.seed)
    frames = []
    total = env.world.length
    still = out.suffix.lower() == ".png"
    step = 0 if args.step is None else args.step
    if still and not 0 <= step < total:
        raise ConfigError(f"--step {step}: the episode has steps 0..{total - 1}")
    with tqdm(total=step + 1 if still else total, desc="render", unit="step",
              disable=args.quiet) as bar:
        while env.agents:
            bits = policy_actions(policy, obs, infos)
            obs, _, _, _, infos = env.step(
                {a: to_env_action(env, np.asarray(b)) for a, b in bits.items()})
            bar.update(1)
            if still and len(frames) < step:
                frames.append(None)  # a step before the one drawn
                continue
            frames.append(env.render())
            if still:
                break
    if still:
        _write_png(out, frames[-1])
        print(f"wrote {out} (step {step})")
        return 0
    write_video(out, frames, fps=env.metadata["render_fps"])
    print(f"wrote {out} ({len(frames)} frames)")
    return 0


def _cmd_env_precompute(args: argparse.Namespace) -> int:
    from main_env.env.precompute import precompute
    from main_env.errors import ConfigError

    # only what was given: the environment's defaults, or a --scenario's, fill the rest
    given = {"degradation_pool": args.degradation_pool, "codec": args.codec,
             "num_drones": args.num_drones}
    if args.outcomes:
        given.update(latency_steps=args.latency_steps, degraded_agents=args.degraded_agents,
                     precomputed=args.precomputed)
    for key in ("key_source", "key_model", "key_grid", *REGISTRATION_KEYS):
        given[key] = getattr(args, key)
    extra = {k: v for k, v in given.items() if v is not None}
    if args.max_steps is not None and not args.outcomes:
        raise ConfigError("--max-steps: an outcome-table option (give --outcomes)")
    env = _env_from_args(args, **extra)
    splits = tuple(args.split.split(",")) if args.split else None
    if args.outcomes:
        from main_env.env.outcomes import build_outcomes

        counts = build_outcomes(args.out, env, splits=splits, progress=not args.quiet,
                                scores_from=args.scores_from, max_steps=args.max_steps,
                                askers=args.askers)
        from main_env.env.scenarios import scenario_name

        cfg = env.config
        named = (f"scenario={scenario_name(cfg.scenario)!r}, " if cfg.scenario else "")
        print(f"{args.out}: {counts['episodes_written']} episodes written, "
              f"{counts['episodes_skipped']} already there, {counts['outcomes']} outcomes "
              f"from {counts['segmentations']} segmentations; use it with "
              f"parallel_env({named}outcomes={str(args.out)!r}, "
              f"degradation_pool={cfg.degradation_pool}, codec={cfg.codec!r}, "
              f"degraded_agents={cfg.degraded_agents}, latency_steps={cfg.latency_steps}"
              + (f", max_cycles={args.max_steps}, random_start=False" if args.max_steps else "")
              + ", ...)")
        return 0
    counts = precompute(args.out, env, splits=splits, progress=not args.quiet)
    print(f"{args.out}: {counts['episodes_written']} episodes written, "
          f"{counts['episodes_skipped']} already there, {counts['pairs']} alignments; use it "
          f"with parallel_env(precomputed={str(args.out)!r}, "
          f"degradation_pool={env.config.degradation_pool}, codec={env.config.codec!r}, ...)")
    return 0


def _cmd_env_scenarios(args: argparse.Namespace) -> int:
    from main_env.env.scenarios import describe

    rows = describe()
    if args.long:
        for r in rows:
            print(f"{r['name']}: {r['summary']}\n  alignment {r['alignment']}, send "
                  f"{r['send']}, the swarm runtime can fly it: {r['runtime']}\n  hides "
                  f"{r['hides']}: {r['hidden']}")
        return 0
    cols = ("name", "alignment", "send", "hides", "runtime", "summary")
    width = {c: max(len(c), *(len(r[c]) for r in rows)) for c in cols[:-1]}
    print("  ".join(c.ljust(width[c]) for c in cols[:-1]) + "  summary")
    for r in rows:
        print("  ".join(r[c].ljust(width[c]) for c in cols[:-1]) + "  " + r["summary"])
    return 0


def add(sub) -> None:
    """This group's subcommands, on the top-level parser's ``sub``."""
    en = sub.add_parser("env", help="run the swarm_perception_v0 environment")
    esub = en.add_subparsers(dest="env_command", metavar="ACTION")
    esub.required = True
    r = esub.add_parser("render", help="write one episode's mosaic as .mp4 or .gif")
    r.add_argument("--out", required=True, help="episode.mp4 or episode.gif")
    r.add_argument("--data", default=None, help="dataset (default: the cached demo preset)")
    r.add_argument("--model", default=None, help="MAIN checkpoint (default: the shipped one)")
    r.add_argument("--split", default="test",
                   help="the episodes to draw from: train, val, test or all (default test)")
    r.add_argument("--policy", default="oracle",
                   help="any policy name `policy eval` takes: nocomm, allcomm, randomK, "
                        "oracle[K], handshake[:PATH], ppo[:PATH] (default: %(default)s)")
    r.add_argument("--max-cycles", type=int, default=None)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--step", type=int, default=None,
                   help="with --out FILE.png: the step whose mosaic is drawn (default 0)")
    add_registration_args(r)
    r.add_argument("--quiet", action="store_true")
    r.set_defaults(func=_cmd_env_render)
    pc = esub.add_parser("precompute", help="align every frame pair of a dataset once, on "
                                            "disk, so environment steps run warm (resumable)")
    pc.add_argument("--out", required=True, help="the alignment store folder")
    pc.add_argument("--data", default=None, help="dataset (default: the cached demo preset)")
    pc.add_argument("--model", default=None, help="MAIN checkpoint (default: the shipped one)")
    pc.add_argument("--split", default=None,
                    help="comma-separated splits to cover: train, val, test or all "
                         "(default all); an environment whose split it lacks runs live MAIN "
                         "(it warns; strict_outcomes=True refuses)")
    pc.add_argument("--degradation-pool", type=int, default=None,
                    help="degradation_pool of the environments that will use it: theirs "
                         "must equal it (default 8)")
    pc.add_argument("--codec", default=None, choices=CODEC_CHOICES, metavar="CODEC",
                    help="%(choices)s (default: fp32)")
    pc.add_argument("--num-drones", type=int, default=None)
    pc.add_argument("--outcomes", action="store_true",
                    help="write an outcome table instead: every score a step can produce, "
                         "so steps run without MAIN (parallel_env(outcomes=OUT))")
    pc.add_argument("--degraded-agents", type=int, default=None,
                    help="--outcomes: degraded drones per episode (default 1)")
    pc.add_argument("--latency-steps", type=int, default=None,
                    help="--outcomes: latency_steps of the environments that will use it "
                         "(default 0)")
    pc.add_argument("--precomputed", default=None,
                    help="--outcomes: an alignment store to read alignments from")
    add_key_args(pc)
    add_registration_args(pc)
    pc.add_argument("--key-grid", dest="key_grid", type=int, default=None,
                    help="--outcomes: the observations' keys pooled to a GRID x GRID grid "
                         "(default 1)")
    pc.add_argument("--scores-from", default=None, metavar="TABLE",
                    help="--outcomes: copy the scores from TABLE (the same config with other "
                         "keys: source, model or grid) and compute only the keys: a "
                         "learned-key table in seconds")
    pc.add_argument("--max-steps", type=int, default=None, metavar="M",
                    help="--outcomes: only each episode's first M timesteps (for "
                         "environments with max_cycles <= M and random_start=False: short "
                         "windows of many cities for the cost of a few whole episodes)")
    pc.add_argument("--askers", default="all", choices=["all", "needing"],
                    help="--outcomes: every drone's request subsets (all, default), or only "
                         "those of drones whose own need map marks a cell (needing: about "
                         "N times smaller, for policies that ask nobody while they look "
                         "clean)")
    pc.add_argument("--quiet", action="store_true")
    pc.set_defaults(func=_cmd_env_precompute)
    sc = esub.add_parser("scenarios", help="list the named scenarios (parallel_env("
                                           "scenario=NAME), --scenario NAME)")
    sc.add_argument("--long", action="store_true",
                    help="also what each hides and why a rule cannot see it")
    sc.set_defaults(func=_cmd_env_scenarios)
