"""Copy trained lite checkpoints into main_env/models/weights/ as float16 safetensors.

Usage: python scripts/ship_weights.py MAIN_CKPT INPAINTING_CKPT
(the commands that trained them are in docs/results/README.md); ``-`` keeps the shipped
one of that variant.
"""

from __future__ import annotations

import sys

from main_env.models.checkpoint import WEIGHTS_DIR, load_checkpoint, save_checkpoint


def main(argv: list[str]) -> None:
    if len(argv) != 2:
        raise SystemExit(__doc__)
    for stem, variant in zip(argv, ("main", "inpainting"), strict=True):
        if stem == "-":
            continue
        model, meta = load_checkpoint(stem, variant, "lite")
        keep = {k: meta[k] for k in ("train_config", "dataset", "split", "iteration",
                                     "train_log") if k in meta}
        keep["source_git_revision"] = meta.get("git_revision")
        out = save_checkpoint(WEIGHTS_DIR / f"{variant}-lite", model, keep, half=True)
        print(f"{stem} -> {out} ({out.stat().st_size / 2**20:.1f} MiB)")


if __name__ == "__main__":
    main(sys.argv[1:])
