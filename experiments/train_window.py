"""Train ``"pose+learned"``'s windowed smoother (``main_env/learn/window.py``), resumably:
run it again with the same options to go on from its last checkpoint.

Usage: python experiments/train_window.py --data DATA [--val-data DATA] [--out runs/window]
       [--iterations 1500] [--minutes M] [--batch-size 16] [--max-noise 5]

Writes OUT/state.pt (resume), OUT/window-lite.safetensors/.json (the weights, with the
last validation) and OUT/log.jsonl; ship with
``cp OUT/window-lite.* main_env/models/weights/``.
"""

from __future__ import annotations

import argparse
import json

from main_env.learn.window import WindowTrainConfig, train_window


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a recorded dataset (its train split)")
    ap.add_argument("--val-data", default=None, help="dataset of the val split (default "
                                                     "--data)")
    ap.add_argument("--out", default="runs/window")
    ap.add_argument("--model", default=None, help="MAIN checkpoint (default: the shipped)")
    ap.add_argument("--iterations", type=int, default=1500)
    ap.add_argument("--minutes", type=float, default=None, help="stop this call after M "
                                                                "minutes (resumable)")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--max-noise", type=float, default=5.0)
    ap.add_argument("--checkpoint-every", type=int, default=100)
    ap.add_argument("--val-pairs", type=int, default=48)
    args = ap.parse_args()
    cfg = WindowTrainConfig(iterations=args.iterations, batch_size=args.batch_size,
                            max_noise=args.max_noise, checkpoint_every=args.checkpoint_every,
                            val_pairs=args.val_pairs)
    last = train_window(cfg, args.data, args.val_data or args.data, args.out, args.model,
                        args.minutes)
    print(json.dumps(last))


if __name__ == "__main__":
    main()
