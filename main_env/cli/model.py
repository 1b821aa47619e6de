"""`main-env model`: pretrain, train, evaluate, tabulate and draw the perception models."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from main_env.cli.common import VARIANT_CHOICES, _pose_noise


def _train_class_weighting(args: argparse.Namespace) -> str:
    """--class-weighting as asked; unset: sqrt where class frequencies exist (a backbone,
    or an --init checkpoint trained from one), else none. An explicit weighting without
    frequencies is refused by train() with the reason."""
    if args.class_weighting is not None:
        return args.class_weighting
    if args.backbone:
        return "sqrt"
    if args.init:
        from main_env.learn.train import init_class_frequency
        from main_env.models.checkpoint import read_meta

        return "sqrt" if init_class_frequency(read_meta(args.init)) else "none"
    return "none"


def _cmd_model_train(args: argparse.Namespace) -> int:
    from main_env.data.degrade import DegradationConfig
    from main_env.learn.train import TrainConfig, train

    cfg = TrainConfig(variant=args.variant, split=args.split, size=args.size,
                      iterations=args.iterations, batch_size=args.batch_size, lr=args.lr,
                      seed=args.seed, corr_weight=args.corr_weight,
                      corr_degraded_weight=args.corr_degraded_weight,
                      min_overlap=args.min_overlap, checkpoint_every=args.checkpoint_every,
                      views=args.views, smoother=args.smoother or "",
                      aux_rotation=args.aux_rotation,
                      init=str(args.init) if args.init else None,
                      backbone=str(args.backbone) if args.backbone else None,
                      class_weighting=_train_class_weighting(args),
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
                                 min_overlap=args.min_overlap, alignment=args.alignment,
                                 pose_noise=args.pose_noise, refine=args.refine)
    text = markdown(result)
    print(text)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        stem = f"{result['variant']}-{args.split}" + (
            f"-overlap{round(100 * args.min_overlap)}" if args.min_overlap else "") + (
            f"-{args.alignment.replace('+', '-')}-{args.pose_noise[0]:g}"
            if args.alignment != "learned" else "") + (
            f"-{args.refine.replace('+', '-')}"
            if args.alignment == "pose+learned" and args.refine != "pnp" else "")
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


def _cmd_model_keys(args: argparse.Namespace) -> int:
    import json

    from main_env import swarm_perception_v0
    from main_env.env.keyfit import KeyTrainConfig, train_keys
    from main_env.errors import ConfigError
    from main_env.files import read_json

    env_cfg = {"data": args.data, "model": args.model, "split": args.split}
    if args.outcomes:  # the environment the table was made for
        ident = read_json(Path(args.outcomes) / "outcomes.json", ConfigError)
        env_cfg.update(outcomes=args.outcomes, num_drones=ident.get("num_drones"),
                       degradation_pool=ident.get("degradation_pool"),
                       degraded_agents=ident.get("degraded_agents", 1))
    else:
        env_cfg.update(degradation_pool=args.degradation_pool, num_drones=args.num_drones)
    env = swarm_perception_v0.parallel_env(**{k: v for k, v in env_cfg.items()
                                              if v is not None})
    cfg = KeyTrainConfig(key_dim=args.key_dim, hidden=args.hidden, epochs=args.epochs,
                         val_episodes=args.val_episodes, seed=args.seed, loss=args.loss,
                         pooled_path=args.pooled_path)
    rec = train_keys(env, cfg, args.out, target=args.target, progress=not args.quiet,
                     cache=args.cache, live_gains=args.live_gains)
    print(json.dumps({"best": rec["best"], "seconds": rec["seconds"]}, indent=2))
    print(f"wrote {args.out}.safetensors (+ .json); use it with key_source='learned', "
          f"key_model='{args.out}'")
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


def _add_train(msub) -> None:
    """The ``model train`` subcommand and its arguments."""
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
    t.add_argument("--class-weighting", default=None, choices=["none", "median", "sqrt"],
                   help="per-class loss weights from the class frequencies of --backbone or "
                        "of the run --init continues (default: sqrt where they exist, else "
                        "none)")
    t.add_argument("--degradation", default="noise", choices=["noise", "blur", "blackout",
                                                               "fog"])
    t.add_argument("--aux-rotation", type=float, default=0.0, metavar="DEG",
                   help="Sequence/Cross pairs: turn each auxiliary view by a random angle "
                        "up to DEG degrees, its correspondences with it (0: off)")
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

def _add_pretrain(msub) -> None:
    """The ``model pretrain`` subcommand and its arguments."""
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

def _add_eval(msub) -> None:
    """The ``model eval`` subcommand and its arguments."""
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
    e.add_argument("--alignment", default="learned", choices=["learned", "pose", "pose+learned"],
                   help="a MAIN's alignment: learned (its own matching, default) or a "
                        "registered swarm's, from the views' depth and noisy poses")
    e.add_argument("--pose-noise", type=_pose_noise, default=(0.0, 0.0), metavar="M,DEG",
                   help="with a registered --alignment: pose error sigma (default 0,0)")
    e.add_argument("--refine", default="pnp", choices=["pnp", "window", "pnp+window"],
                   help="with --alignment pose+learned: its correction of the warp (see "
                        "`env` --refine; default pnp)")
    e.add_argument("--quiet", action="store_true")
    e.set_defaults(func=_cmd_model_eval)

def _add_table(msub) -> None:
    """The ``model table`` subcommand and its arguments."""
    tb = msub.add_parser("table", help="train and evaluate every row of the paper's Table I")
    tb.add_argument("--data", required=True)
    tb.add_argument("--quick", action="store_true", help="a smaller budget (a smoke run)")
    tb.add_argument("--iterations", type=int, default=None,
                    help="training iterations per row (overrides the budget's)")
    tb.add_argument("--samples", type=int, default=None,
                    help="evaluation pairs per row (overrides the budget's)")
    tb.add_argument("--work", default="runs/table1", help="checkpoints of the rows")
    tb.add_argument("--out", default="experiments/results", help="where table1.md/.json go")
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

def _add_keys(msub) -> None:
    """The ``model keys`` subcommand and its arguments."""
    ky = msub.add_parser("keys", help="train learned keys and queries for MAIN (what a drone "
                         "broadcasts and what a receiver compares them against)")
    ky.add_argument("--out", required=True, help="the key model's stem (STEM.safetensors)")
    ky.add_argument("--outcomes", default=None,
                    help="an outcome table of the split (`env precompute --outcomes`): the "
                         "gain targets, and the pool, drones and degraded count it was made "
                         "with")
    ky.add_argument("--target", default="gain", choices=["gain", "coverage"],
                    help="gain: MAIN's gain per peer (needs --outcomes); coverage: the "
                         "ground-truth share of the degraded cells a peer sees")
    ky.add_argument("--data", default=None, help="dataset (default: the cached demo preset)")
    ky.add_argument("--model", default=None, help="MAIN checkpoint (default: the shipped one)")
    ky.add_argument("--split", default="train",
                    help="the episodes fitted on: train, val, test or all (default train); "
                         "an --outcomes table must hold them")
    ky.add_argument("--degradation-pool", type=int, default=2,
                    help="degradation variants per episode and drone (without --outcomes; "
                         "with it, the table's pool)")
    ky.add_argument("--num-drones", type=int, default=None)
    ky.add_argument("--key-dim", type=int, default=16, help="numbers per key (default 16)")
    ky.add_argument("--hidden", type=int, default=64)
    ky.add_argument("--epochs", type=int, default=40)
    ky.add_argument("--val-episodes", type=int, default=1,
                    help="the split's last episodes, held out to choose the epoch")
    ky.add_argument("--loss", default="huber", choices=["huber", "rank"],
                    help="huber: regress each peer's target; rank: pick the best of asking "
                         "nobody and each peer (a softmax over them)")
    ky.add_argument("--pooled-path", action="store_true",
                    help="the heads' output layers also read the pooled key")
    ky.add_argument("--live-gains", action="store_true",
                    help="--target gain without --outcomes: MAIN scores each single peer of "
                         "each degraded receiver (no table; about 6 decodes per receiver)")
    ky.add_argument("--cache", default=None, metavar="FILE.npz",
                    help="keep the fit data (MAIN's features of every frame) here and reuse "
                         "it in later fits of the same MAIN, data, split, pool and gains")
    ky.add_argument("--seed", type=int, default=0)
    ky.add_argument("--quiet", action="store_true")
    ky.set_defaults(func=_cmd_model_keys)

def _add_figure(msub) -> None:
    """The ``model figure`` subcommand and its arguments."""
    fg = msub.add_parser("figure", help="degraded primary, auxiliary, truth and each "
                         "model's output for a few test pairs (the paper's Figure 1)")
    fg.add_argument("--data", required=True)
    fg.add_argument("--model", action="append", required=True, metavar="TITLE=CKPT",
                    help="a column: its title and checkpoint (repeat, in column order)")
    fg.add_argument("--split", default="cross", choices=["sequence", "cross"])
    fg.add_argument("--samples", type=int, default=4, help="rows (default 4)")
    fg.add_argument("--min-overlap", type=float, default=0.0,
                    help="Cross split: only pairs whose views overlap by this fraction")
    fg.add_argument("--out", default="experiments/results/qualitative.png")
    fg.set_defaults(func=_cmd_model_figure)


def _cmd_model_need_map(args: argparse.Namespace) -> int:
    import json

    from main_env.learn import needmap

    if not args.measure_only:
        record = needmap.train(args.data, args.out, steps=args.steps, batch=args.batch,
                               seed=args.seed, max_minutes=args.max_minutes,
                               log=(lambda *_: None) if args.quiet else print)
        print(f"wrote {args.out}.safetensors/.json (threshold {record['threshold']:.2f}, "
              f"{record['trained']['steps']} steps)")
    got = needmap.measure(args.data, args.out, split=args.split)
    print(json.dumps(got, indent=2))
    if args.report:
        needmap.write_measure(got, args.report)
    return 0


def _add_need_map(msub) -> None:
    """The ``model need-map`` subcommand and its arguments."""
    nm = msub.add_parser("need-map", help="train the learned need map (which of a drone's "
                                          "cells its own camera cannot be trusted on), "
                                          "then measure it per degradation kind")
    nm.add_argument("--data", required=True, help="dataset (its train, val and test splits)")
    nm.add_argument("--out", required=True, metavar="STEM",
                    help="the need map to write (STEM.safetensors and STEM.json)")
    nm.add_argument("--steps", type=int, default=3000)
    nm.add_argument("--batch", type=int, default=32)
    nm.add_argument("--seed", type=int, default=0)
    nm.add_argument("--max-minutes", type=float, default=None)
    nm.add_argument("--split", default="test", help="the split measured (default test)")
    nm.add_argument("--measure-only", action="store_true",
                    help="measure the need map at --out without training")
    nm.add_argument("--report", default=None, metavar="FILE.json",
                    help="write the measurement there")
    nm.add_argument("--quiet", action="store_true")
    nm.set_defaults(func=_cmd_model_need_map)


def add(sub) -> None:
    """This group's subcommands, on the top-level parser's ``sub``."""
    mo = sub.add_parser("model", help="train, evaluate and tabulate the perception models")
    msub = mo.add_subparsers(dest="model_command", metavar="ACTION")
    msub.required = True
    _add_train(msub)
    _add_pretrain(msub)
    _add_eval(msub)
    _add_table(msub)
    _add_keys(msub)
    _add_figure(msub)
    _add_need_map(msub)
