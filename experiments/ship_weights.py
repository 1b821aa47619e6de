"""Copy trained checkpoints as float16 safetensors named VARIANT-SIZE into a weights folder.

Usage: python experiments/ship_weights.py [--out DIR] CKPT [CKPT ...]
(default DIR: main_env/models/weights/, the package's shipped weights; the commands that
trained them are in experiments/results/README.md). Each checkpoint keeps its training config,
dataset identity, iteration count and source revision.
"""

from __future__ import annotations

import argparse
import sys

from main_env.models.checkpoint import WEIGHTS_DIR, load_checkpoint, save_checkpoint

KEEP = ("train_config", "dataset", "split", "iteration", "train_log", "class_frequency",
        "frames")


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpts", nargs="+", help="checkpoint stems")
    ap.add_argument("--out", default=str(WEIGHTS_DIR), help="weights folder")
    args = ap.parse_args(argv)
    for stem in args.ckpts:
        model, meta = load_checkpoint(stem)
        keep = {k: meta[k] for k in KEEP if k in meta}
        keep["source_git_revision"] = meta.get("git_revision")
        out = save_checkpoint(f"{args.out}/{meta['variant']}-{meta['size']}", model, keep,
                              half=True)
        print(f"{stem} -> {out} ({out.stat().st_size / 2**20:.1f} MiB)")


if __name__ == "__main__":
    main(sys.argv[1:])
