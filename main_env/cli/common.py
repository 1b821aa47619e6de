"""Helpers the command groups share: the registries' names as lazy argparse choices,
writing a picture, and environment configs from options."""

from __future__ import annotations

import argparse
from pathlib import Path

from main_env.errors import MainEnvError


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


def _write_png(path: Path, rgb) -> None:
    import cv2

    from main_env.files import atomic_write_bytes

    ok, buf = cv2.imencode(".png", rgb[..., ::-1])
    if not ok:
        raise MainEnvError(f"could not encode a PNG for {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.tobytes())


def _env_from_args(args: argparse.Namespace, **extra):
    from main_env import swarm_perception_v0

    config = {"data": args.data, "model": args.model, **extra}
    return swarm_perception_v0.parallel_env(**config)


def add_key_args(q) -> None:
    """--key-source and --key-model, the environment's key options."""
    q.add_argument("--key-source", dest="key_source", default=None,
                   choices=["pooled", "learned"],
                   help="keys: pooled encoder features (default) or learned (a key model)")
    q.add_argument("--key-model", dest="key_model", default=None, metavar="STEM",
                   help="with --key-source learned: the key model (`main-env model keys`)")


def _pose_noise(text: str) -> tuple[float, float]:
    try:
        metres, degrees = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected METRES,DEGREES (e.g. 0.2,0.2), got "
                                         f"{text!r}") from None
    return metres, degrees


def add_registration_args(q) -> None:
    """The registered swarm's options (``REGISTRATION_KEYS``); a table must have been made
    with the same ones, ``observe_poses`` apart (the environment adds them)."""
    q.add_argument("--scenario", default=None, metavar="NAME",
                   help="a named scenario (`main-env env scenarios`); the options given "
                        "beside it replace its own, except the one it hides")
    q.add_argument("--alignment", default=None, choices=["learned", "pose", "pose+learned"],
                   help="how peers are aligned: learned (MAIN's matching, the paper's; "
                        "default), pose (registered: pose and depth) or pose+learned (the "
                        "pose warp refined by MAIN's features); an outcome table must have "
                        "been built with the same")
    q.add_argument("--pose-noise", dest="pose_noise", type=_pose_noise, default=None,
                   metavar="M,DEG", help="registered: pose error sigma, metres and degrees "
                                         "(default 0.2,0.2); must match a table's")
    q.add_argument("--depth-noise", dest="depth_noise", type=float, default=None,
                   metavar="SIGMA", help="registered: relative depth error (default 0); "
                                         "must match a table's")
    q.add_argument("--pose-noise-pool", dest="pose_noise_pool", type=int, default=None,
                   metavar="P", help="registered: pose draws per episode (default 8); must "
                                     "match a table's")
    q.add_argument("--send", default=None, choices=["all", "needed"],
                   help="registered: a reply is the whole feature map (all, default) or only "
                        "the cells a request asks for (needed, with --alignment pose); must "
                        "match a table's")
    q.add_argument("--observe-poses", dest="observe_poses", action="store_const", const=True,
                   default=None, help="registered: observations hold the pose estimates the "
                                      "drones broadcast with their keys (48 bytes each)")
    q.add_argument("--refine", default=None, choices=["pnp", "window", "pnp+window"],
                   help="pose+learned: the warp's correction, the explicit pose refinement "
                        "(pnp, default), MAIN's windowed volume with its learned smoothing "
                        "(window) or both; must match a table's")
    q.add_argument("--window-radius", dest="window_radius", type=int, default=None,
                   metavar="R", help="pose+learned: cells searched around the warp's "
                                     "prediction (default 8); must match a table's")


REGISTRATION_KEYS = ("scenario", "alignment", "pose_noise", "depth_noise",
                     "pose_noise_pool", "window_radius", "send", "refine", "observe_poses")


def _env_config(args: argparse.Namespace) -> dict:
    cfg = {"data": args.data, "model": args.model}
    for key in ("num_drones", "lambda_bytes", "precomputed", "outcomes", "max_cycles",
                "codec", "degradation_pool", "key_grid", "key_source", "key_model",
                "cache_mb", *REGISTRATION_KEYS):
        value = getattr(args, key, None)
        if value is not None:
            cfg[key] = value
    if getattr(args, "fixed_start", False):
        cfg["random_start"] = False
    return cfg
