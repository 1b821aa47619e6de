"""Table I's registered rows: the shipped MAIN aligned by pose ("MAIN, pose") and by pose
with its features' correction ("MAIN, pose+learned"), beside the shipped Inpainting, the
shipped MAIN's own (learned) alignment and the same MAIN given the true correspondences
(what its decoder makes of a perfect alignment), on the same test pairs.

Usage: python experiments/registered_table1.py --data DATA [--runs runs/table1-registered]
       [--samples 1000] [--noise 0 0.2] [--refine pnp window pnp+window]
       [--splits sequence cross] [--md experiments/results/table1-registered.md]

Each row is one ``main-env model eval`` (``evaluate_checkpoint``) on the Sequence test
pairs and on the Cross test pairs whose views overlap by at least half, saved as
RUNS/ROW.json and skipped when present (resumable). Pose noise sigma is metres and
degrees, drawn per pair for both views (``learn/evaluate.py``: ``registered_corr``).
Prints, and writes to ``--md``, the degraded-region mIoU of each row, its gain over
Inpainting on the same pairs, the full-frame mIoU, the share of degraded cells with a
true match matched within one cell, and the command.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

SPLITS = (("sequence", 0.0), ("cross", 0.5))


def rows(noises: list[float], refines: list[str]) -> list[tuple[str, str, str, float, str]]:
    """(name, variant, alignment, sigma, refine) of every row."""
    out = [("Inpainting", "inpainting", "learned", 0.0, "pnp"),
           ("MAIN (its own alignment)", "main", "learned", 0.0, "pnp"),
           ("MAIN, true correspondences (the ceiling)", "main", "truth", 0.0, "pnp")]
    for s in noises:
        out.append((f"MAIN, pose, {s:g} m / {s:g} deg", "main", "pose", s, "pnp"))
        for r in refines:
            out.append((f"MAIN, pose+learned ({r}), {s:g} m / {s:g} deg", "main",
                        "pose+learned", s, r))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--runs", default="runs/table1-registered")
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.2])
    ap.add_argument("--refine", nargs="+", default=["pnp"],
                    choices=["pnp", "window", "pnp+window"])
    ap.add_argument("--splits", nargs="+", default=[s for s, _ in SPLITS],
                    choices=[s for s, _ in SPLITS])
    ap.add_argument("--md", default=None, help="also write the table here")
    args = ap.parse_args()

    from main_env.data.store import Dataset
    from main_env.files import atomic_write_json
    from main_env.learn.evaluate import EVAL_SEED, degradation_of, evaluate
    from main_env.learn.train import make_pairs
    from main_env.models.checkpoint import load_checkpoint, shipped_checkpoint

    runs = Path(args.runs)
    runs.mkdir(parents=True, exist_ok=True)
    results: dict = {}
    splits = [(s, o) for s, o in SPLITS if s in args.splits]
    ds = Dataset(args.data)
    models = {v: load_checkpoint(shipped_checkpoint(v)) for v in ("inpainting", "main")}
    pairs: dict = {}  # one pair set per split and degradation (the overlaps cost a minute)
    for split, overlap in splits:
        for name, variant, align, sigma, refine in rows(args.noise, args.refine):
            stem = f"{split}-{variant}-{align.replace('+', '-')}-{sigma:g}" + (
                f"-{refine.replace('+', '-')}" if align == "pose+learned" else "")
            f = runs / f"{stem}.json"
            if not f.is_file():
                model, meta = models[variant]
                deg = degradation_of(meta)
                k = int(meta.get("train_config", {}).get("k", 1))
                if (split, deg, k) not in pairs:
                    pairs[(split, deg, k)] = make_pairs(ds, split, "test", EVAL_SEED, deg, k,
                                                        min_overlap=overlap)
                res = evaluate(model, pairs[(split, deg, k)], max_samples=args.samples,
                               progress=False, alignment=align, pose_noise=(sigma, sigma),
                               refine=refine)
                res.update({"checkpoint": str(shipped_checkpoint(variant)),
                            "variant": variant, "split": split, "part": "test",
                            "min_overlap": overlap, "alignment": align,
                            "pose_noise": [sigma, sigma], "refine": refine,
                            "command": "python experiments/registered_table1.py "
                                       f"--data {args.data} --samples {args.samples}"})
                atomic_write_json(f, res)
                print(f"wrote {f}", flush=True)
            results[(split, name)] = json.loads(f.read_text())
    lines = []
    for split, overlap in splits:
        base = results[(split, "Inpainting")]["degraded_region"]["mean_iou"]
        res0 = results[(split, "Inpainting")]
        lines += ["", f"### {split.capitalize()} test pairs"
                  + (f" overlapping by at least {overlap:g}" if overlap else "")
                  + f" ({res0['samples']} pairs)", "",
                  "| row | degraded-region mIoU | over Inpainting | full-frame mIoU | "
                  "degraded cells matched within one cell |", "|---|---|---|---|---|"]
        for name, *_ in rows(args.noise, args.refine):
            r = results[(split, name)]
            miou = r["degraded_region"]["mean_iou"]
            near = r.get("correspondence", {}).get("degraded_within_one_cell")
            lines.append(f"| {name} | {miou:.2f} | {miou - base:+.2f} | "
                         f"{r['full_frame']['mean_iou']:.2f} | "
                         f"{'' if near is None else f'{near:.1f} %'} |")
    head = [f"# Table I's registered rows on {Path(args.data).name}", "",
            "The shipped lite MAIN and Inpainting (no retraining), on the test episodes' "
            f"pairs ({args.samples} evenly spread per split, the same pairs and pose draws "
            "for every row), degraded-region mIoU (%). Pose noise: sigma metres and degrees "
            "on both views, drawn per pair. Written by `python experiments/registered_table1.py "
            f"--data DATA --samples {args.samples} --noise "
            f"{' '.join(f'{v:g}' for v in args.noise)} --refine {' '.join(args.refine)} "
            f"--splits {' '.join(args.splits)} --md FILE`; experiments/results/registered.md "
            "discusses it.", ""]
    text = "\n".join(head + lines[1:]) + "\n"
    print(text)
    if args.md:
        Path(args.md).write_text(text)


if __name__ == "__main__":
    main()
