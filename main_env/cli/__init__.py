"""The ``main-env`` command: argument parsing only; the work is done by the layers, one
module per command group (``demo``, ``dataset``, ``model``, ``env``, ``swarm``,
``policy``), each adding its subcommands with ``add(sub)``.

Errors the user can fix are printed as one line (``--debug`` shows the traceback).
"""

from __future__ import annotations

import argparse
import sys
import traceback

from main_env import __version__
from main_env.cli import dataset, demo, env, model, policy, swarm
from main_env.cli.common import _env_config  # noqa: F401  (tests build configs with it)
from main_env.errors import MainEnvError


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

    for group in (demo, dataset, model, env, swarm, policy):
        group.add(sub)
    return p


def _close_progress_bars() -> None:
    """End any progress bar an error interrupted, so the message starts its own line."""
    if "tqdm" in sys.modules:
        from tqdm import tqdm

        for bar in list(getattr(tqdm, "_instances", ())):
            bar.close()


#: Flags with a new name, so a command line written for the old one gets the new one.
RENAMED = {"--pool": "--degradation-pool", "--pose-pool": "--pose-noise-pool",
           "--image-pool": "--image-downsample"}


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    for arg in sys.argv[1:] if argv is None else argv:
        old = arg.split("=", 1)[0]
        if old in RENAMED:
            parser.error(f"{old} is now {RENAMED[old]} (the config keyword it sets)")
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
