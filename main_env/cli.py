"""The ``main-env`` command: argument parsing only; the work is done by the layers.

Errors the user can fix are printed as one line (``--debug`` shows the traceback).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
import traceback
from pathlib import Path

from main_env import __version__
from main_env.errors import MainEnvError


def _cmd_demo(args: argparse.Namespace) -> int:
    import numpy as np

    from main_env import swarm_perception_v0
    from main_env.data.generate import ensure_preset
    from main_env.data.store import Dataset
    from main_env.data.view import timestep_picture
    from main_env.files import atomic_write_bytes
    from main_env.policies.base import policy_actions, reset_policy, to_env_action
    from main_env.policies.evaluate import evaluate_policies, markdown, pareto_png
    from main_env.policies.registry import make_policy, shipped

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


def _write_png(path: Path, rgb) -> None:
    import cv2

    from main_env.files import atomic_write_bytes

    ok, buf = cv2.imencode(".png", rgb[..., ::-1])
    if not ok:
        raise MainEnvError(f"could not encode a PNG for {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.tobytes())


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


def _cmd_model_train(args: argparse.Namespace) -> int:
    from main_env.data.degrade import DegradationConfig
    from main_env.learn.train import TrainConfig, train

    cfg = TrainConfig(variant=args.variant, split=args.split, size=args.size,
                      iterations=args.iterations, batch_size=args.batch_size, lr=args.lr,
                      seed=args.seed, corr_weight=args.corr_weight,
                      corr_degraded_weight=args.corr_degraded_weight,
                      min_overlap=args.min_overlap, checkpoint_every=args.checkpoint_every,
                      views=args.views, smoother=args.smoother or "",
                      init=str(args.init) if args.init else None,
                      backbone=str(args.backbone) if args.backbone else None,
                      class_weighting=args.class_weighting if args.backbone else "none",
                      degradation=DegradationConfig(kind=args.degradation))
    weights = train(cfg, args.data, args.out, progress=not args.quiet,
                    vgg_weights=args.vgg_weights, max_iterations_this_run=args.max_iterations,
                    device=args.device, workers=args.workers)
    from main_env.learn.train import distributed
    if distributed()[0] != 0:
        return 0
    print(f"checkpoint: {weights} (+ {weights.with_suffix('.json').name})")
    return 0


def _cmd_model_pretrain(args: argparse.Namespace) -> int:
    import torch

    from main_env.data.degrade import DegradationConfig
    from main_env.data.store import Dataset
    from main_env.files import atomic_write_bytes, atomic_write_json
    from main_env.learn.pretrain import (
        PretrainConfig,
        backbone_markdown,
        evaluate_backbone,
        pretrain,
    )
    from main_env.models.checkpoint import load_checkpoint

    cfg = PretrainConfig(size=args.size, iterations=args.iterations,
                         batch_size=args.batch_size, lr=args.lr,
                         class_weighting=args.class_weighting,
                         degraded_fraction=args.degraded_fraction, seed=args.seed,
                         checkpoint_every=args.checkpoint_every,
                         degradation=DegradationConfig(kind=args.degradation))
    ds = Dataset(args.data)
    weights = pretrain(cfg, ds, args.out, progress=not args.quiet,
                       max_iterations_this_run=args.max_iterations, device=args.device)
    print(f"checkpoint: {weights} (+ {weights.with_suffix('.json').name})")
    model, meta = load_checkpoint(args.out, "backbone")
    if args.eval_samples <= 0 or int(meta.get("iteration", 0)) < cfg.iterations:
        return 0
    if args.device != "cpu" and torch.cuda.is_available():
        model.to(args.device if args.device != "auto" else "cuda")
    result = evaluate_backbone(model, ds, "test", args.eval_samples, progress=not args.quiet)
    result.update({"checkpoint": str(weights), "iterations": meta.get("iteration"),
                   "train_config": meta.get("train_config")})
    text = backbone_markdown(result, f"Backbone {weights.stem}")
    print(text)
    stem = weights.with_suffix("")
    atomic_write_json(stem.with_name(stem.name + "-eval.json"), result)
    atomic_write_bytes(stem.with_name(stem.name + "-eval.md"), text.encode())
    return 0


def _cmd_model_eval(args: argparse.Namespace) -> int:
    from main_env.files import atomic_write_bytes, atomic_write_json
    from main_env.learn.evaluate import evaluate_checkpoint, markdown

    result = evaluate_checkpoint(args.ckpt, args.data, split=args.split, part=args.part,
                                 max_samples=args.samples, progress=not args.quiet,
                                 min_overlap=args.min_overlap)
    text = markdown(result)
    print(text)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        stem = f"{result['variant']}-{args.split}" + (
            f"-overlap{round(100 * args.min_overlap)}" if args.min_overlap else "")
        atomic_write_json(out / f"{stem}.json", result)
        atomic_write_bytes(out / f"{stem}.md", text.encode())
        print(f"wrote {out / stem}.json and .md")
    return 0


def _cmd_model_table(args: argparse.Namespace) -> int:
    from main_env.learn.table import QUICK, TableConfig, run_table, select_rows

    cfg = QUICK if args.quick else TableConfig()
    if args.iterations is not None or args.samples is not None:
        cfg = dataclasses.replace(
            cfg, iterations=args.iterations if args.iterations is not None else cfg.iterations,
            eval_samples=args.samples if args.samples is not None else cfg.eval_samples)
    cfg = dataclasses.replace(cfg, size=args.size, backbone=args.backbone,
                              class_weighting=args.class_weighting if args.backbone else "none")
    rows = select_rows(args.rows.split(",")) if args.rows else None
    run_table(args.data, cfg, args.work, args.out, progress=not args.quiet, rows=rows,
              device=args.device, workers=args.workers)
    print(f"wrote {Path(args.out) / 'table1.md'} and table1.json")
    return 0


def _cmd_model_figure(args: argparse.Namespace) -> int:
    from main_env.errors import ConfigError
    from main_env.learn.figure import qualitative

    ckpts = {}
    for spec in args.model:
        name, sep, path = spec.partition("=")
        if not sep or not name or not path:
            raise ConfigError(f"--model {spec!r}: expected TITLE=CHECKPOINT, e.g. "
                              f"MAIN=runs/table1/main-sequence")
        ckpts[name] = path
    doc = qualitative(ckpts, args.data, args.out, split=args.split, samples=args.samples,
                      min_overlap=args.min_overlap)
    for name, vals in doc["degraded_region_miou"].items():
        print(f"{name}: " + ", ".join(f"{v:.1f}" for v in vals))
    print(f"wrote {args.out}")
    return 0


def _env_from_args(args: argparse.Namespace, **extra):
    from main_env import swarm_perception_v0

    config = {"data": args.data, "model": args.model, **extra}
    return swarm_perception_v0.parallel_env(**config)


def _cmd_env_render(args: argparse.Namespace) -> int:
    import numpy as np
    from tqdm.auto import tqdm

    from main_env.env.video import write_video
    from main_env.errors import ConfigError

    out = Path(args.out)
    if out.suffix.lower() not in (".mp4", ".gif"):
        raise ConfigError(f"--out {out} must end in .mp4 or .gif")
    from main_env.policies.base import policy_actions, reset_policy, to_env_action
    from main_env.policies.registry import make_policy

    policy = make_policy(args.policy)
    env = _env_from_args(args, split=args.split, render_mode="rgb_array",
                         max_cycles=args.max_cycles)
    env.render_caption = args.policy
    obs, infos = env.reset(seed=args.seed)
    reset_policy(policy, env, seed=args.seed)
    frames = []
    total = env.world.length
    with tqdm(total=total, desc="render", unit="step", disable=args.quiet) as bar:
        while env.agents:
            bits = policy_actions(policy, obs, infos)
            obs, _, _, _, infos = env.step(
                {a: to_env_action(env, np.asarray(b)) for a, b in bits.items()})
            frames.append(env.render())
            bar.update(1)
    write_video(out, frames, fps=env.metadata["render_fps"])
    print(f"wrote {out} ({len(frames)} frames)")
    return 0


def _cmd_env_precompute(args: argparse.Namespace) -> int:
    from main_env.env.precompute import precompute

    extra = {"degradation_pool": args.pool, "codec": args.codec}
    if args.num_drones is not None:
        extra["num_drones"] = args.num_drones
    env = _env_from_args(args, **extra)
    splits = tuple(args.split.split(",")) if args.split else None
    counts = precompute(args.out, env, splits=splits, progress=not args.quiet)
    print(f"{args.out}: {counts['episodes_written']} episodes written, "
          f"{counts['episodes_skipped']} already there, {counts['pairs']} alignments; use it "
          f"with parallel_env(precomputed={str(args.out)!r}, degradation_pool={args.pool}, "
          f"codec={args.codec!r}, ...)")
    return 0


def _env_config(args: argparse.Namespace) -> dict:
    cfg = {"data": args.data, "model": args.model}
    for key in ("num_drones", "lambda_bytes", "precomputed", "max_cycles", "codec",
                "degradation_pool", "key_grid"):
        value = getattr(args, key, None)
        if value is not None:
            cfg[key] = value
    return cfg


def _cmd_policy_train(args: argparse.Namespace) -> int:
    from main_env.errors import ConfigError
    from main_env.policies.train import PPOConfig, train_ppo

    if args.algo == "handshake":
        ppo_only = [f"--{k.replace('_', '-')}" for k in ("gamma", "ent_coef", "prior")
                    if getattr(args, k) is not None]
        if ppo_only:
            raise ConfigError(f"{', '.join(ppo_only)}: PPO options, not used by --algo "
                              f"handshake")
        from main_env import swarm_perception_v0
        from main_env.policies.handshake import HandshakeConfig, train_handshake

        env = swarm_perception_v0.parallel_env(**_env_config(args), split="train")
        fit = train_handshake(env, HandshakeConfig(episodes=args.episodes, seed=args.seed),
                              args.out, progress=not args.quiet)
        rule = fit["rule"]
        print(f"wrote {Path(args.out) / 'handshake.safetensors'} (use it as "
              f"handshake:{args.out}); fit on {fit['samples']} agent-steps, train accuracy "
              f"{100 * fit['train_accuracy']:.1f}%; rule: ask peers with p > "
              f"{rule['threshold']} and p >= {rule['relative']} x the best")
        return 0
    tune = {k: getattr(args, k) for k in ("gamma", "ent_coef") if getattr(args, k) is not None}
    if args.prior is not None:
        from main_env.policies.registry import shipped

        prior = shipped("handshake") if args.prior == "handshake" else args.prior
        if prior is None:
            raise ConfigError("--prior handshake: this installation ships no handshake "
                              "scorer; give its folder")
        tune["prior"] = str(Path(prior).resolve())  # one spelling, so resumes match
    cfg = PPOConfig(timesteps=args.timesteps, copies=args.copies, seed=args.seed,
                    save_every=args.save_every, env={**_env_config(args), "split": "train"},
                    **tune)
    out = train_ppo(cfg, args.out, progress=not args.quiet, tensorboard=args.tensorboard,
                    max_seconds=args.max_minutes * 60 if args.max_minutes else None)
    print(f"wrote {out / 'policy.safetensors'} (use it as ppo:{out})")
    return 0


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
                      host=args.host, kill=kill)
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
        print(f"drone {d['drone']}{' (degraded)' if log['degraded'] else ''}: "
              f"{len(log['steps'])} steps, {rx / 1e6:.2f} MB received, "
              f"{log['bytes_sent'] / 1e6:.2f} MB sent, {to} timeouts, feature request "
              f"median {np.median(lat) if lat else float('nan'):.1f} ms")
    med = tot["feature_latency_ms_median"]
    print(f"{doc['drones']} drones, {doc['wall_seconds']:.1f} s: {tot['feature_requests']} "
          f"feature requests, {tot['timeouts']} timed out, "
          f"{tot['bytes_received'] / 1e6:.2f} MB on the wire, median latency "
          f"{med if med is not None else float('nan'):.1f} ms; wrote {args.out}/swarm.json")
    failed = [d for d in doc["per_drone"] if d["exitcode"] != 0 and d["killed_at"] is None]
    return 1 if failed else 0


def _cmd_policy_eval(args: argparse.Namespace) -> int:
    from main_env.policies.evaluate import evaluate_policies, markdown
    from main_env.policies.registry import make_policy

    for name in args.policies.split(","):  # an unknown name fails before any other work
        make_policy(name)
    budgets = [None if b in ("none", "inf") else float(b) for b in args.budgets.split(",")]
    seeds = tuple(range(args.seed, args.seed + args.seeds))
    doc = evaluate_policies(args.policies.split(","), _env_config(args), budgets,
                            episodes=args.episodes, seeds=seeds, out=args.out,
                            progress=not args.quiet)
    print(markdown(doc), end="")
    print(f"wrote {Path(args.out) / 'results.json'}, results.csv and pareto.png")
    return 0


class _Choices:
    """A registry's names, read from its module only when argparse needs them (checking a
    value, an invalid-choice message, that subcommand's ``--help``), so building the
    parser imports neither torch nor trimesh and ``main-env --help`` stays fast. Give the
    argument a ``metavar``: without one, ``add_argument`` formats the choices at once."""

    def __init__(self, module: str, name: str, keep_order: bool = False):
        self.module, self.name, self.keep_order = module, name, keep_order

    def _names(self) -> list[str]:
        import importlib

        names = list(getattr(importlib.import_module(self.module), self.name))
        return names if self.keep_order else sorted(names)

    def __iter__(self):
        return iter(self._names())

    def __contains__(self, value: object) -> bool:
        return value in self._names()

    def __len__(self) -> int:
        return len(self._names())


PRESET_CHOICES = _Choices("main_env.data.generate", "PRESETS")
CODEC_CHOICES = _Choices("main_env.env.comm", "CODECS", keep_order=True)
VARIANT_CHOICES = _Choices("main_env.models.variants", "VARIANTS")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="main-env",
        description="main-env: swarm_perception_v0, a PettingZoo environment for learning "
                    "whom to ask in a six-drone swarm, over a recorded swarm-city dataset, "
                    "with MAIN as the perception core; plus the dataset tools, MAIN's "
                    "training and evaluation, and communication policies.",
        epilog="Start with `main-env demo`; every command has --help.")
    p.add_argument("--version", action="version", version=f"main-env {__version__}")
    p.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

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
    w = dsub.add_parser("view", help="draw one timestep: rgb, semantic, depth, matches")
    w.add_argument("dir")
    w.add_argument("--out", required=True, help="PNG file to write")
    w.add_argument("--episode", type=int, default=0, help="episode index (default: 0)")
    w.add_argument("--t", type=int, default=None, help="timestep (default: the middle)")
    w.set_defaults(func=_cmd_view)


    mo = sub.add_parser("model", help="train, evaluate and tabulate the perception models")
    msub = mo.add_subparsers(dest="model_command", metavar="ACTION")
    msub.required = True
    t = msub.add_parser("train", help="train a variant (resumable from its checkpoint)")
    t.add_argument("--variant", default="main", choices=VARIANT_CHOICES, metavar="VARIANT",
                   help="%(choices)s (default: main)")
    t.add_argument("--split", default="cross", choices=["sequence", "cross", "multiview"],
                   help="training samples: Sequence pairs, Cross pairs, or a primary with "
                        "--views of its peers (multiview)")
    t.add_argument("--smoother", default=None, choices=["dense", "compact"],
                   help="MAIN variants: the smoothing network's layout (default: dense; "
                        "compact is 3.6x faster a timestep and has matched worse so far)")
    t.add_argument("--views", type=int, default=2,
                   help="multiview: peers per sample, drawn at random (default 2)")
    t.add_argument("--size", default="lite", choices=["lite", "full"])
    t.add_argument("--data", required=True, help="recorded dataset folder")
    t.add_argument("--out", required=True, help="checkpoint stem (writes .safetensors/.json)")
    t.add_argument("--iterations", type=int, default=1500)
    t.add_argument("--batch-size", type=int, default=8)
    t.add_argument("--lr", type=float, default=1e-3)
    t.add_argument("--corr-degraded-weight", type=float, default=1.0,
                   help="MAIN variants: weight of the correspondence loss on degraded cells "
                        "relative to clean ones")
    t.add_argument("--corr-weight", type=float, default=1.0,
                   help="weight of the correspondence loss (MAIN variants)")
    t.add_argument("--min-overlap", type=float, default=0.0,
                   help="Cross split: train only on pairs whose views overlap by at least "
                        "this fraction (0..1)")
    t.add_argument("--init", default=None,
                   help="start from this checkpoint's weights (same variant and size), "
                        "e.g. one trained on the Sequence split")
    t.add_argument("--backbone", default=None,
                   help="start the SegNet from this pretrained backbone (main-env model "
                        "pretrain); the variant's own parts start fresh")
    t.add_argument("--class-weighting", default="sqrt", choices=["none", "median", "sqrt"],
                   help="with --backbone: per-class loss weights from its class frequencies")
    t.add_argument("--degradation", default="noise", choices=["noise", "blur", "blackout",
                                                               "fog"])
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--vgg-weights", default=None,
                   help="local torchvision vgg16_bn state dict to initialise the encoder")
    t.add_argument("--max-iterations", type=int, default=None,
                   help="stop after this many iterations in this run (resume later)")
    t.add_argument("--checkpoint-every", type=int, default=100,
                   help="iterations between checkpoints (a killed run resumes from the last)")
    t.add_argument("--device", default="auto",
                   help="auto (CUDA if available), cpu or cuda[:i]; under torchrun each "
                        "process takes cuda:LOCAL_RANK")
    t.add_argument("--workers", type=int, default=0,
                   help="DataLoader processes building training batches (for a GPU; the "
                        "batches are the same as with 0)")
    t.add_argument("--quiet", action="store_true")
    t.set_defaults(func=_cmd_model_train)
    pr = msub.add_parser("pretrain", help="pretrain the swarm-city backbone (SegNet on every "
                         "training frame, clean and degraded; resumable); every row starts "
                         "from it")
    pr.add_argument("--data", required=True, help="recorded dataset folder")
    pr.add_argument("--out", required=True, help="checkpoint stem (writes .safetensors/.json)")
    pr.add_argument("--size", default="lite", choices=["lite", "full"])
    pr.add_argument("--iterations", type=int, default=4000)
    pr.add_argument("--batch-size", type=int, default=16)
    pr.add_argument("--lr", type=float, default=2e-3)
    pr.add_argument("--class-weighting", default="sqrt", choices=["none", "median", "sqrt"],
                    help="loss weight per class: the square root of median-frequency "
                         "balancing (default, measured best), SegNet's median-frequency "
                         "balancing itself, or none")
    pr.add_argument("--degraded-fraction", type=float, default=0.5,
                    help="share of each batch with a degradation rectangle")
    pr.add_argument("--degradation", default="noise", choices=["noise", "blur", "blackout",
                                                                "fog"])
    pr.add_argument("--seed", type=int, default=0)
    pr.add_argument("--max-iterations", type=int, default=None,
                    help="stop after this many iterations in this run (resume later)")
    pr.add_argument("--checkpoint-every", type=int, default=200)
    pr.add_argument("--eval-samples", type=int, default=1000,
                    help="test frames to evaluate once training is complete (0: none); "
                         "writes OUT-eval.json/.md")
    pr.add_argument("--device", default="auto", help="auto (CUDA if available), cpu or cuda[:i]")
    pr.add_argument("--quiet", action="store_true")
    pr.set_defaults(func=_cmd_model_pretrain)
    e = msub.add_parser("eval", help="evaluate a checkpoint within the degraded region")
    e.add_argument("ckpt", help="checkpoint stem or .safetensors path")
    e.add_argument("--data", required=True)
    e.add_argument("--split", default="cross", choices=["sequence", "cross"])
    e.add_argument("--part", default="test", choices=["train", "val", "test"])
    e.add_argument("--samples", type=int, default=1000, help="evaluation pairs (default 1000)")
    e.add_argument("--min-overlap", type=float, default=0.0,
                   help="Cross split: evaluate only pairs whose views overlap by at least "
                        "this fraction")
    e.add_argument("--out", default=None, help="folder for JSON and Markdown results")
    e.add_argument("--quiet", action="store_true")
    e.set_defaults(func=_cmd_model_eval)
    tb = msub.add_parser("table", help="train and evaluate every row of the paper's Table I")
    tb.add_argument("--data", required=True)
    tb.add_argument("--quick", action="store_true", help="a smaller budget (a smoke run)")
    tb.add_argument("--iterations", type=int, default=None,
                    help="training iterations per row (overrides the budget's)")
    tb.add_argument("--samples", type=int, default=None,
                    help="evaluation pairs per row (overrides the budget's)")
    tb.add_argument("--work", default="runs/table1", help="checkpoints of the rows")
    tb.add_argument("--out", default="docs/results", help="where table1.md/.json go")
    tb.add_argument("--rows", default=None,
                    help="comma-separated rows to run, in this order (e.g. main/cross,"
                         "main/sequence); default every missing row, cheapest first")
    tb.add_argument("--quiet", action="store_true")
    tb.add_argument("--size", default="lite", choices=["lite", "full"])
    tb.add_argument("--backbone", default=None,
                    help="start every row from this pretrained backbone (main-env model "
                         "pretrain); default: random weights")
    tb.add_argument("--class-weighting", default="sqrt", choices=["none", "median", "sqrt"],
                    help="with --backbone: per-class loss weights from its class frequencies")
    tb.add_argument("--device", default="auto", help="auto (CUDA if available), cpu or cuda[:i]")
    tb.add_argument("--workers", type=int, default=0,
                    help="DataLoader processes building training batches (for a GPU; the "
                         "batches are the same as with 0)")
    tb.set_defaults(func=_cmd_model_table)

    fg = msub.add_parser("figure", help="degraded primary, auxiliary, truth and each "
                         "model's output for a few test pairs (the paper's Figure 1)")
    fg.add_argument("--data", required=True)
    fg.add_argument("--model", action="append", required=True, metavar="TITLE=CKPT",
                    help="a column: its title and checkpoint (repeat, in column order)")
    fg.add_argument("--split", default="cross", choices=["sequence", "cross"])
    fg.add_argument("--samples", type=int, default=4, help="rows (default 4)")
    fg.add_argument("--min-overlap", type=float, default=0.0,
                    help="Cross split: only pairs whose views overlap by this fraction")
    fg.add_argument("--out", default="docs/results/qualitative.png")
    fg.set_defaults(func=_cmd_model_figure)

    en = sub.add_parser("env", help="run the swarm_perception_v0 environment")
    esub = en.add_subparsers(dest="env_command", metavar="ACTION")
    esub.required = True
    r = esub.add_parser("render", help="write one episode's mosaic as .mp4 or .gif")
    r.add_argument("--out", required=True, help="episode.mp4 or episode.gif")
    r.add_argument("--data", default=None, help="dataset (default: the cached demo preset)")
    r.add_argument("--model", default=None, help="MAIN checkpoint (default: the shipped one)")
    r.add_argument("--split", default="test")
    r.add_argument("--policy", default="oracle",
                   help="any policy name `policy eval` takes: nocomm, allcomm, randomK, "
                        "oracle[K], handshake[:PATH], ppo[:PATH] (default: %(default)s)")
    r.add_argument("--max-cycles", type=int, default=None)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--quiet", action="store_true")
    r.set_defaults(func=_cmd_env_render)
    pc = esub.add_parser("precompute", help="align every frame pair of a dataset once, on "
                                            "disk, so environment steps run warm (resumable)")
    pc.add_argument("--out", required=True, help="the alignment store folder")
    pc.add_argument("--data", default=None, help="dataset (default: the cached demo preset)")
    pc.add_argument("--model", default=None, help="MAIN checkpoint (default: the shipped one)")
    pc.add_argument("--split", default=None,
                    help="comma-separated parts to cover (default: train,val,test)")
    pc.add_argument("--pool", type=int, default=8,
                    help="degradation_pool of the environments that will use it")
    pc.add_argument("--codec", default="fp32", choices=CODEC_CHOICES, metavar="CODEC",
                    help="%(choices)s (default: fp32)")
    pc.add_argument("--num-drones", type=int, default=None)
    pc.add_argument("--quiet", action="store_true")
    pc.set_defaults(func=_cmd_env_precompute)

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
    sr.add_argument("--kill", action="append", metavar="DRONE@STEP",
                    help="fault injection: that drone's process dies at that step")
    sr.add_argument("--out", default="runs/swarm")
    sr.set_defaults(func=_cmd_swarm_run)

    po = sub.add_parser("policy", help="train and evaluate communication policies")
    psub = po.add_subparsers(dest="policy_command", metavar="ACTION")
    psub.required = True

    def env_args(q):
        q.add_argument("--data", default=None, help="dataset (default: the cached demo preset)")
        q.add_argument("--model", default=None, help="MAIN checkpoint (default: the shipped one)")
        q.add_argument("--num-drones", type=int, default=None)
        q.add_argument("--lambda-bytes", type=float, default=None,
                       help="reward penalty per megabyte received")
        q.add_argument("--precomputed", default=None,
                       help="an alignment store from `main-env env precompute`")
        q.add_argument("--max-cycles", type=int, default=None)
        q.add_argument("--pool", dest="degradation_pool", type=int, default=None,
                       help="degradation_pool (must match a --precomputed store's)")
        q.add_argument("--key-grid", dest="key_grid", type=int, default=None,
                       help="keys pooled to a GRID x GRID grid (default 1: one vector)")
        q.add_argument("--quiet", action="store_true")

    pt = psub.add_parser("train", help="train a shared policy with stable-baselines3 "
                                       "(resumable from --out)")
    pt.add_argument("--algo", default="ppo", choices=["ppo", "handshake"],
                    help="ppo (stable-baselines3) or handshake (a key/query scorer fit to "
                         "the oracle's labels)")
    pt.add_argument("--episodes", type=int, default=60,
                    help="handshake: training episodes to collect labels from")
    pt.add_argument("--timesteps", type=int, default=100_000, help="agent-steps in all")
    pt.add_argument("--out", required=True, help="run folder (resumed if it exists)")
    pt.add_argument("--copies", type=int, default=2, help="environment copies")
    pt.add_argument("--seed", type=int, default=0)
    pt.add_argument("--save-every", type=int, default=10_000)
    pt.add_argument("--max-minutes", type=float, default=None,
                    help="stop after the checkpoint that passes this (resume later)")
    pt.add_argument("--tensorboard", action="store_true", help="write logs to OUT/tb")
    pt.add_argument("--gamma", type=float, default=None,
                    help="ppo: discount (default 0.9; 0 treats each step as a bandit, since "
                         "requests do not change later frames without a budget)")
    pt.add_argument("--ent-coef", type=float, default=None,
                    help="ppo: entropy bonus (default 0.01)")
    pt.add_argument("--prior", default=None, metavar="DIR",
                    help="ppo: a handshake scorer (its folder, or 'handshake' for the shipped "
                         "one) whose frozen per-peer scores join the policy's features")
    env_args(pt)
    pt.set_defaults(func=_cmd_policy_train)

    pe = psub.add_parser("eval", help="IoU against bandwidth for several policies")
    pe.add_argument("--policies", default="nocomm,allcomm,random1,oracle",
                    help="comma-separated: nocomm, allcomm, randomK, oracle, bestsubset, "
                         "handshake[:PATH], ppo[:PATH] (bare: the shipped weights)")
    pe.add_argument("--budgets", default="none",
                    help="comma-separated bytes per agent per step ('none': unlimited)")
    pe.add_argument("--episodes", type=int, default=4, help="episodes per seed")
    pe.add_argument("--seed", type=int, default=0, help="first seed")
    pe.add_argument("--seeds", type=int, default=3, help="number of seeds")
    pe.add_argument("--out", default="runs/policy-eval",
                    help="folder for results.json/.csv, pareto.png (default: %(default)s)")
    env_args(pe)
    pe.set_defaults(func=_cmd_policy_eval)
    return p


def _close_progress_bars() -> None:
    """End any progress bar an error interrupted, so the message starts its own line."""
    if "tqdm" in sys.modules:
        from tqdm import tqdm

        for bar in list(getattr(tqdm, "_instances", ())):
            bar.close()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (MainEnvError, OSError) as e:
        _close_progress_bars()
        if args.debug:
            traceback.print_exc()
        print(f"main-env: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        _close_progress_bars()
        print("main-env: interrupted (finished work is kept; rerun to resume)", file=sys.stderr)
        return 130
    except Exception as e:  # an unexpected failure: still one line unless --debug
        _close_progress_bars()
        if args.debug:
            raise
        print(f"main-env: internal error: {type(e).__name__}: {e} (rerun with --debug for "
              f"the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
