"""`main-env policy`: train and evaluate communication policies."""

from __future__ import annotations

import argparse
from pathlib import Path

from main_env.cli.common import _env_config, add_key_args, add_registration_args
from policies.registry import POLICIES


def _cmd_policy_train(args: argparse.Namespace) -> int:
    from main_env.errors import ConfigError
    from policies.train import PPOConfig, train_ppo

    if args.algo == "handshake":
        ppo_only = [f"--{k.replace('_', '-')}" for k in ("gamma", "ent_coef", "prior")
                    if getattr(args, k) is not None]
        if ppo_only:
            raise ConfigError(f"{', '.join(ppo_only)}: PPO options, not used by --algo "
                              f"handshake")
        from main_env import swarm_perception_v0
        from policies.handshake import HandshakeConfig, train_handshake

        env = swarm_perception_v0.parallel_env(**_env_config(args), split="train")
        fit = train_handshake(env, HandshakeConfig(episodes=args.episodes, seed=args.seed,
                                                   labels=args.labels or "oracle",
                                                   geometry=args.geometry),
                              args.out, progress=not args.quiet)
        rule = fit["rule"]
        print(f"wrote {Path(args.out) / 'handshake.safetensors'} (use it as "
              f"handshake:{args.out}); fit on {fit['samples']} agent-steps, train accuracy "
              f"{100 * fit['train_accuracy']:.1f}%; rule: ask peers with p > "
              f"{rule['threshold']} and p >= {rule['relative']} x the best")
        return 0
    if args.labels is not None:
        raise ConfigError("--labels: a handshake option, not used by --algo ppo")
    tune = {k: getattr(args, k) for k in ("gamma", "ent_coef") if getattr(args, k) is not None}
    if args.select_split is not None:
        tune.update(select_split=args.select_split, select_seeds=args.select_seeds,
                    select_episodes=args.select_episodes,
                    select_outcomes=str(Path(args.select_outcomes).resolve())
                    if args.select_outcomes else None)
    elif args.select_outcomes is not None:
        raise ConfigError("--select-outcomes: give the held-out split with --select-split")
    if args.prior is not None:
        from policies.registry import shipped

        named = args.prior in ("handshake", "handshake-pose")
        prior = shipped(args.prior) if named else args.prior
        if prior is None:
            raise ConfigError(f"--prior {args.prior}: this installation ships no such "
                              f"scorer; give its folder")
        tune["prior"] = str(Path(prior).resolve())  # one spelling, so resumes match
    if args.geometry:
        tune["geometry"] = True
    cfg = PPOConfig(timesteps=args.timesteps, copies=args.copies, seed=args.seed,
                    image_downsample=args.image_downsample,
                    save_every=args.save_every, env={**_env_config(args), "split": "train"},
                    **tune)
    out = train_ppo(cfg, args.out, progress=not args.quiet, tensorboard=args.tensorboard,
                    max_seconds=args.max_minutes * 60 if args.max_minutes else None)
    print(f"wrote {out / 'policy.safetensors'} (use it as ppo:{out})")
    if args.select_split is not None:
        import json

        best = json.loads((out / "selection.json").read_text())["best"]
        print(f"best on the {args.select_split} split: {out / 'best'} (use it as "
              f"ppo:{out / 'best'}), at {best['timesteps']} agent-steps, reward "
              f"{best['reward']:+.4f} per agent-step, degraded gain "
              f"{best['gain_degraded']:+.2f} points")
    return 0


def _cmd_policy_eval(args: argparse.Namespace) -> int:
    from policies.evaluate import evaluate_policies, markdown
    from policies.registry import check_policy, split_policies

    names = split_policies(args.policies)
    for name in names:  # an unknown name fails before any other work
        check_policy(name)
    budgets = [None if b in ("none", "inf") else float(b) for b in args.budgets.split(",")]
    n_seeds = args.seeds if args.seeds is not None else (64 if args.outcomes else 3)
    seeds = tuple(range(args.seed, args.seed + n_seeds))
    doc = evaluate_policies(names, {**_env_config(args), "split": args.split},
                            budgets,
                            episodes=args.episodes, seeds=seeds, out=args.out,
                            progress=not args.quiet)
    print(markdown(doc), end="")
    print(f"wrote {Path(args.out) / 'results.json'}, results.csv and pareto.png")
    return 0


def _runs(args: argparse.Namespace) -> list[dict]:
    """The environment configs of ``--run SCENARIO=TABLE`` (``policy suite`` and
    ``policy subsetvalue``): each scenario on its training table, fixed starts, strict
    lookups, the swarm's mean reward in the ``--team-reward`` ones."""
    from main_env.errors import ConfigError

    configs, team = [], getattr(args, "team_reward", None)
    names = [g.partition("=")[0] for g in args.run]
    if team and (unknown := sorted(set(team) - set(names))):
        raise ConfigError(f"--team-reward {' '.join(unknown)}: no --run of that scenario "
                          f"(the runs: {', '.join(names)})")
    for given in args.run:
        name, sep, table = given.partition("=")
        if not sep or not name or not table:
            raise ConfigError(f"--run {given!r}: expected SCENARIO=TABLE (a scenario and "
                              f"its outcome table, `main-env env precompute --outcomes "
                              f"--scenario SCENARIO --max-steps M`)")
        configs.append({"scenario": name, "outcomes": str(Path(table).resolve()),
                        "data": args.data, "split": "train", "max_cycles": args.max_cycles,
                        "random_start": False, "degradation_pool": args.degradation_pool,
                        "pose_noise_pool": args.pose_noise_pool, "strict_outcomes": True,
                        **({"team_reward": True} if team == [] or (team and name in team)
                           else {})})
    return configs


def _cmd_policy_suite(args: argparse.Namespace) -> int:
    from policies.suite import train

    record = train(_runs(args), args.out, copies=args.copies, minutes=args.minutes,
                   seed=args.seed, link_cost=args.link_cost,
                   log=(lambda *_: None) if args.quiet else print)
    print(f"wrote {Path(args.out) / 'suite.safetensors'} (use it as suite:{args.out}); "
          f"{record['iterations']} iterations, {record['agent_steps']} agent-steps in "
          f"{record['seconds']:.0f} s")
    return 0


def _cmd_policy_subsetvalue(args: argparse.Namespace) -> int:
    from policies.subsetvalue_training import train

    record = train(_runs(args), args.out, seeds=args.seeds, episodes=args.episodes,
                   rounds=args.rounds, explore=args.explore, epochs=args.epochs,
                   link_cost=args.link_cost, seed=args.seed,
                   log=(lambda *_: None) if args.quiet else print)
    print(f"wrote {Path(args.out) / 'subsetvalue.safetensors'} (use it as "
          f"subsetvalue:{args.out}); {record['needing_steps']} needing agent-steps, "
          f"held-out value of its picks {record['held_out_picked_value']:.2f} points "
          f"(best {record['held_out_best_value']}), {record['seconds']:.0f} s")
    return 0


def _table_runs(parser, what: str) -> None:
    """The arguments every trainer from scenario outcome tables shares."""
    parser.add_argument("--run", action="append", required=True, metavar="SCENARIO=TABLE",
                        help="a scenario and its outcome table of the train split "
                             "(repeat: one policy for all of them)")
    parser.add_argument("--data", default=None, help="the dataset the tables were built on "
                        "(default: the cached demo preset)")
    parser.add_argument("--out", required=True, help=f"the {what} policy folder to write")
    parser.add_argument("--max-cycles", type=int, default=8,
                        help="episode length (at most the tables' --max-steps; default 8)")
    parser.add_argument("--degradation-pool", type=int, default=8,
                        help="the tables' degradation_pool")
    parser.add_argument("--pose-noise-pool", type=int, default=8,
                        help="the tables' pose_noise_pool")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quiet", action="store_true")


def _add_suite(psub) -> None:
    """The ``policy suite`` and ``policy subsetvalue`` subcommands and their arguments."""
    su = psub.add_parser("suite", help="train the per-peer recurrent suite policy from "
                                       "scenario outcome tables (policies/suite.py)")
    _table_runs(su, "suite")
    su.add_argument("--team-reward", nargs="*", default=None, metavar="SCENARIO",
                    help="train every drone on the swarm's mean reward (team_reward=True: "
                         "a drone that takes a shared reply from one that needed it more "
                         "is charged for it) in the runs of these scenarios (bare: every "
                         "run); the policy still acts on its own observation")
    su.add_argument("--copies", type=int, default=16, help="copies per scenario")
    su.add_argument("--link-cost", type=float, default=0.005,
                    help="reward charged per peer asked while training (default 0.005: "
                         "half a point of mIoU)")
    su.add_argument("--minutes", type=float, default=30.0)
    su.set_defaults(func=_cmd_policy_suite)
    sv = psub.add_parser("subsetvalue", help="train the subsetvalue policy: every request "
                                             "subset's hindsight value regressed from "
                                             "scenario outcome tables "
                                             "(policies/subsetvalue.py)")
    _table_runs(sv, "subsetvalue")  # its labels are the swarm's already: no --team-reward
    sv.add_argument("--seeds", type=int, default=64,
                    help="seeds per run and round (--episodes each; default 64)")
    sv.add_argument("--episodes", type=int, default=4, help="episodes per seed")
    sv.add_argument("--rounds", type=int, default=2,
                    help="collection rounds: the first flown by guarded2, each later one "
                         "by the net trained so far (default 2)")
    sv.add_argument("--explore", type=float, default=0.3,
                    help="share of a needing drone's steps that ask a random subset while "
                         "collecting (default 0.3)")
    sv.add_argument("--epochs", type=int, default=60, help="regression epochs per round")
    sv.add_argument("--link-cost", type=float, default=0.0,
                    help="mIoU points charged per peer asked when it picks (default 0)")
    sv.set_defaults(func=_cmd_policy_subsetvalue)


def _cmd_policy_benchmarl(args: argparse.Namespace) -> int:
    from policies.benchmarl import train

    config = {k: v for k, v in _env_config(args).items() if v is not None}
    config["split"] = "train"
    scenario = config.pop("scenario", None)
    config.update(action_mode=args.action_mode, image_downsample=args.image_downsample)
    for flag in ("geometry", "gate"):
        if getattr(args, flag):
            config[flag] = True
    record = train(scenario or "default", config, args.out, algo=args.algo,
                   minutes=args.minutes, frames=args.frames,
                   frames_per_batch=args.frames_per_batch, envs=args.envs, seed=args.seed,
                   lr=args.lr, log=None if args.quiet else print)
    print(f"wrote {Path(args.out) / 'policy.safetensors'} (use it as benchmarl:{args.out}); "
          f"{len(record['iterations'])} iterations, {record['agent_steps']} agent-steps in "
          f"{record['seconds']:.0f} s ({record['agent_steps_per_s']:.1f} agent-steps/s)")
    return 0


def _add_benchmarl(psub) -> None:
    """The ``policy benchmarl`` subcommand and its arguments."""
    pb = psub.add_parser("benchmarl", help="train BenchMARL's MAPPO or IPPO on the "
                                           "environment or a scenario "
                                           "(policies/benchmarl.py; needs BenchMARL)")
    pb.add_argument("--algo", default="mappo", choices=["mappo", "ippo"])
    pb.add_argument("--out", required=True, help="the run folder to write")
    pb.add_argument("--minutes", type=float, default=None,
                    help="stop after the iteration that passes this")
    pb.add_argument("--frames", type=int, default=1_000_000,
                    help="env steps in all (default %(default)s)")
    pb.add_argument("--frames-per-batch", type=int, default=1200,
                    help="env steps collected per iteration (default %(default)s)")
    pb.add_argument("--envs", type=int, default=4, help="environments collecting at once")
    pb.add_argument("--action-mode", default="joint", choices=["joint", "single"],
                    help="joint: one categorical over the 2^(N-1) peer subsets (default); "
                         "single: at most one peer a step (the environment's "
                         "single_request)")
    pb.add_argument("--image-downsample", type=int, default=4,
                    help="the image averaged over N x N pixels (default %(default)s)")
    pb.add_argument("--geometry", action="store_true",
                    help="the geometric rule's shares join the observation (a registered "
                         "swarm with --observe-poses)")
    pb.add_argument("--gate", action="store_true",
                    help="a drone whose own need map finds no dirty cell may only ask "
                         "nobody (what a scenario table of --askers needing answers)")
    pb.add_argument("--lr", type=float, default=3e-4)
    pb.add_argument("--seed", type=int, default=0)
    _env_args(pb)
    pb.set_defaults(func=_cmd_policy_benchmarl)


def _cmd_policy_plot(args: argparse.Namespace) -> int:
    from main_env.errors import ConfigError
    from main_env.files import atomic_write_bytes
    from policies.evaluate import load_results, markdown, pareto_png, run_labels

    docs = [load_results(given) for given in args.results]
    aliases = {}
    for given in args.alias or ():
        old, sep, new = given.partition("=")
        if not sep or not old or not new:
            raise ConfigError(f"--alias {given!r}: expected NAME=SHOWN (a policy as a results "
                              f"file names it, and the name to draw it under)")
        aliases[old] = new
    for doc in docs:
        doc["rows"] = [{**r, "policy": aliases.get(r["policy"], r["policy"])}
                       for r in doc["rows"]]
    labels = args.labels.split(",") if args.labels else run_labels(docs)
    if len(labels) != len(docs):
        raise ConfigError(f"--labels: {len(labels)} labels for {len(docs)} results files")
    out = Path(args.out)
    if out.suffix != ".png":
        raise ConfigError(f"--out {args.out}: expected a .png file name")
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, pareto_png(docs, labels))
    for doc, label in zip(docs, labels, strict=True):
        print(f"## {label or 'results'}\n\n{markdown(doc)}")
    print(f"wrote {out}")
    return 0


def _env_args(q) -> None:
    """The environment options ``policy train`` and ``policy eval`` share."""
    q.add_argument("--data", default=None, help="dataset (default: the cached demo preset)")
    q.add_argument("--model", default=None, help="MAIN checkpoint (default: the shipped one)")
    q.add_argument("--num-drones", type=int, default=None)
    q.add_argument("--lambda-bytes", type=float, default=None,
                   help="reward penalty per megabyte received")
    q.add_argument("--precomputed", default=None,
                   help="an alignment store from `main-env env precompute`")
    q.add_argument("--outcomes", default=None, metavar="DIR",
                   help="an outcome table from `main-env env precompute --outcomes`: "
                        "steps are lookups; it must have been built for these options "
                        "(--degradation-pool, codec, registration, drones) and hold the split "
                        "(in eval what it lacks runs live, counted and warned once; "
                        "train refuses a table that cannot answer every step)")
    q.add_argument("--max-cycles", type=int, default=None)
    q.add_argument("--cache-mb", dest="cache_mb", type=float, default=None,
                   help="bound (MiB) on the cached MAIN results and frames (default "
                        "256); a live evaluation that revisits more frames than fit "
                        "recomputes them")
    q.add_argument("--fixed-start", action="store_true",
                   help="every episode window starts at the recording's first step "
                        "(random_start=False; what a table of first steps needs)")
    q.add_argument("--degradation-pool", dest="degradation_pool", type=int, default=None,
                   help="degradation_pool (must equal the --outcomes table's or the "
                        "--precomputed store's pool)")
    q.add_argument("--key-grid", dest="key_grid", type=int, default=None,
                   help="keys pooled to a GRID x GRID grid (default 1: one vector)")
    add_key_args(q)
    add_registration_args(q)
    q.add_argument("--quiet", action="store_true")


def _add_train(psub) -> None:
    """The ``policy train`` subcommand and its arguments."""
    pt = psub.add_parser("train", help="train a shared policy with stable-baselines3 "
                                       "(resumable from --out)")
    pt.add_argument("--algo", default="ppo", choices=["ppo", "handshake"],
                    help="ppo (stable-baselines3) or handshake (a key/query scorer fit to "
                         "the oracle's labels)")
    pt.add_argument("--episodes", type=int, default=60,
                    help="handshake: training episodes to collect labels from")
    pt.add_argument("--labels", default=None, choices=["oracle", "reward"],
                    help="handshake: fit to the coverage oracle's peers (default) or to the "
                         "best single peer by reward")
    pt.add_argument("--timesteps", type=int, default=100_000, help="agent-steps in all")
    pt.add_argument("--out", required=True, help="run folder (resumed if it exists)")
    pt.add_argument("--copies", type=int, default=2, help="environment copies")
    pt.add_argument("--image-downsample", type=int, default=4,
                    help="ppo: the policy sees each image pooled N x N, once per step "
                         "(default %(default)s: 32 x 32; 1: full size, as before)")
    pt.add_argument("--seed", type=int, default=0)
    pt.add_argument("--save-every", type=int, default=10_000)
    pt.add_argument("--max-minutes", type=float, default=None,
                    help="stop when this passes, checkpointing (and scoring) what was "
                         "learnt (resume later)")
    pt.add_argument("--tensorboard", action="store_true", help="write logs to OUT/tb")
    pt.add_argument("--gamma", type=float, default=None,
                    help="ppo: discount (default 0.9; 0 treats each step as a bandit, since "
                         "requests do not change later frames without a budget)")
    pt.add_argument("--ent-coef", type=float, default=None,
                    help="ppo: entropy bonus (default 0.01)")
    pt.add_argument("--prior", default=None, metavar="DIR",
                    help="ppo: a handshake scorer (its folder, or 'handshake' / "
                         "'handshake-pose' for a shipped one) whose frozen per-peer scores "
                         "join the policy's features")
    pt.add_argument("--geometry", action="store_true",
                    help="registered swarm with --observe-poses: the geometric rule's "
                         "per-peer shares (poseoverlap's) and the drone's dirt share join "
                         "the policy's features (ppo) or the scorer's inputs (handshake; "
                         "a PPO over such a --prior needs --geometry too)")
    pt.add_argument("--select-split", default=None, choices=["val", "test"],
                    help="ppo: score every checkpoint on this held-out split and keep the "
                         "best (by mean reward per agent-step) in OUT/best")
    pt.add_argument("--select-outcomes", default=None, metavar="DIR",
                    help="ppo: the outcome table the held-out split is scored through "
                         "(default: --outcomes; it must hold that split)")
    pt.add_argument("--select-seeds", type=int, default=16,
                    help="ppo: seeds per checkpoint score (default %(default)s)")
    pt.add_argument("--select-episodes", type=int, default=2,
                    help="ppo: episodes per seed (default %(default)s)")
    _env_args(pt)
    pt.set_defaults(func=_cmd_policy_train)

def _add_eval(psub) -> None:
    """The ``policy eval`` subcommand and its arguments."""
    pe = psub.add_parser("eval", help="IoU against bandwidth for several policies")
    pe.add_argument("--policies", default="nocomm,allcomm,random1,oracle",
                    help=f"comma-separated, of {', '.join(POLICIES)} (bare handshake, ppo "
                         f"and the -pose ones: the shipped weights; the -pose ones and "
                         f"poseoverlap for a registered swarm, --alignment pose "
                         f"--observe-poses)")
    pe.add_argument("--budgets", default="none",
                    help="comma-separated bytes per agent per step ('none': unlimited)")
    pe.add_argument("--split", default="test", choices=["train", "val", "test"],
                    help="the dataset split evaluated (default %(default)s; val to choose "
                         "between trained policies without looking at test)")
    pe.add_argument("--episodes", type=int, default=4, help="episodes per seed")
    pe.add_argument("--seed", type=int, default=0, help="first seed")
    pe.add_argument("--seeds", type=int, default=None,
                    help="number of seeds (default: 64 with --outcomes, where a step is a "
                         "lookup and 64 x 4 episode runs bring the gain's standard error "
                         "under 0.3 points; 3 with live MAIN)")
    pe.add_argument("--out", default="runs/policy-eval",
                    help="folder for results.json/.csv, pareto.png (default: %(default)s)")
    _env_args(pe)
    pe.set_defaults(func=_cmd_policy_eval)

def _add_plot(psub) -> None:
    """The ``policy plot`` subcommand and its arguments."""
    pp = psub.add_parser("plot", help="one IoU-vs-bandwidth figure over several "
                                      "evaluations (send=all beside send=needed, say)")
    pp.add_argument("results", nargs="+", metavar="RESULTS",
                    help="results.json files of `main-env policy eval` (or their folders)")
    pp.add_argument("--labels", default=None,
                    help="comma-separated, one per RESULTS (default: the environment "
                         "options in which the evaluations differ); results given the "
                         "same label are drawn as one series")
    pp.add_argument("--alias", action="append", metavar="NAME=SHOWN",
                    help="draw policy NAME as SHOWN (the same weights evaluated under two "
                         "names, ppo:runs/x/best and ppo-pose, say); repeatable")
    pp.add_argument("--out", default="runs/pareto.png", help="the figure (default: "
                                                             "%(default)s)")
    pp.set_defaults(func=_cmd_policy_plot)


def add(sub) -> None:
    """This group's subcommands, on the top-level parser's ``sub``."""
    po = sub.add_parser("policy", help="train and evaluate communication policies")
    psub = po.add_subparsers(dest="policy_command", metavar="ACTION")
    psub.required = True

    _add_train(psub)
    _add_suite(psub)
    _add_benchmarl(psub)
    _add_eval(psub)
    _add_plot(psub)
