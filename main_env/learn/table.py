"""Reproducing the paper's Table I: train and evaluate every row, resumable row by row.

Rows follow the paper: the four baselines and MAIN on both splits, the three ablations on
the Sequence split. AllNorm (clean input, the upper bound) is added. The single-view
models (Inpainting, AllNorm) never see the auxiliary image, so one model of each is
trained on single frames (the Cross split's primaries) and evaluated on both splits.

Each finished row is written to the results JSON at once (atomically); a rerun skips the
rows already there for the same budget, and a row interrupted mid-training resumes from
its last checkpoint.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

from main_env.config import config_to_dict
from main_env.data.store import Dataset
from main_env.errors import ConfigError
from main_env.files import atomic_write_bytes, atomic_write_json
from main_env.learn.evaluate import PAPER_CLASSES, evaluate_checkpoint
from main_env.learn.train import TrainConfig, train
from main_env.models.variants import get_variant

#: The paper's Table I (segmentation within the degraded region, AirSim, full SegNet).
PAPER = {
    "sequence": {
        "inpainting": (37.08, 31.17, 74.34, 0.00, 5.52, 83.90),
        "inputstack": (35.75, 29.20, 61.40, 1.34, 2.20, 77.44),
        "featurestack": (37.55, 32.95, 77.59, 2.64, 6.17, 79.61),
        "viewpooling": (36.09, 30.48, 74.58, 0.00, 9.32, 73.44),
        "nosimloss": (30.25, 22.69, 59.38, 0.00, 0.00, 68.59),
        "nosmoothing": (34.60, 28.70, 65.25, 0.00, 4.49, 78.91),
        "onehot": (48.40, 45.04, 81.80, 23.10, 33.51, 87.75),
        "main": (52.83, 46.34, 83.10, 30.55, 32.08, 88.86),
    },
    "cross": {
        "inpainting": (32.69, 25.91, 66.46, 5.15, 5.77, 77.95),
        "inputstack": (41.44, 33.68, 66.59, 5.80, 7.54, 84.02),
        "featurestack": (32.85, 23.62, 47.03, 8.80, 2.566, 64.04),
        "viewpooling": (22.57, 13.35, 33.88, 0.00, 0.00, 42.41),
        "main": (51.34, 42.77, 75.27, 22.76, 17.07, 83.88),
    },
}
ORDER = ["inpainting", "inputstack", "featurestack", "viewpooling", "nosimloss",
         "nosmoothing", "onehot", "main", "allnorm"]
#: (variant, evaluation split, training split), cheapest rows first.
ROWS: list[tuple[str, str, str]] = (
    [(v, s, "cross") for v in ("inpainting", "allnorm") for s in ("sequence", "cross")]
    + [(v, s, s) for s in ("sequence", "cross")
       for v in ("inputstack", "featurestack", "viewpooling")]
    + [(v, "sequence", "sequence") for v in ("nosmoothing", "nosimloss", "onehot", "main")]
    + [("main", "cross", "cross")]
)


def select_rows(names: list[str]) -> list[tuple[str, str, str]]:
    """The ROWS named ``variant/split``, in the given order; ConfigError lists the known."""
    known = {f"{v}/{s}": (v, s, t) for v, s, t in ROWS}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ConfigError(f"unknown table row(s) {unknown}; expected some of {list(known)}")
    return [known[n] for n in names]


@dataclass(frozen=True)
class TableConfig:
    iterations: int = 1500
    eval_samples: int = 1000
    batch_size: int = 8
    size: str = "lite"
    seed: int = 0
    # Every row starts from this pretrained backbone (``main-env model pretrain``) and
    # trains with its class weighting, so the table stays a fair comparison.
    backbone: str | None = None
    class_weighting: str = "none"


QUICK = TableConfig(iterations=250, eval_samples=300)


def run_table(data: str | os.PathLike, cfg: TableConfig, work: str | os.PathLike,
              out: str | os.PathLike, progress: bool = True,
              rows: list[tuple[str, str, str]] | None = None,
              device: str | None = None, workers: int = 0) -> dict:
    """Train and evaluate every row; write ``out``/table1.json and table1.md after each.
    ``device`` is where rows train ("auto": CUDA if available); ``workers`` DataLoader
    processes build their batches (same batches as 0)."""
    ds = Dataset(data)
    work, out = Path(work), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    json_path = out / "table1.json"
    doc = {"config": config_to_dict(cfg), "dataset": {
        "root": str(ds.root), "preset": ds.manifest.get("preset"),
        "seed": ds.manifest.get("seed")}, "rows": {}}
    if json_path.exists():
        old = json.loads(json_path.read_text())
        if old.get("config") == doc["config"]:
            doc["rows"] = old.get("rows", {})
    for variant, split, train_split in rows or ROWS:
        key = f"{variant}/{split}"
        if key in doc["rows"]:
            continue
        tc = TrainConfig(variant=variant, split=train_split, size=cfg.size,
                         iterations=cfg.iterations, batch_size=cfg.batch_size, seed=cfg.seed,
                         backbone=cfg.backbone, class_weighting=cfg.class_weighting)
        ckpt = work / f"{variant}-{train_split}"
        t0 = time.perf_counter()
        train(tc, ds, ckpt, progress=progress, device=device, workers=workers)
        t1 = time.perf_counter()
        result = evaluate_checkpoint(ckpt, ds, split=split, part="test",
                                     max_samples=cfg.eval_samples, progress=progress,
                                     device=device)
        result["train_seconds_this_run"] = t1 - t0
        result["eval_seconds"] = time.perf_counter() - t1
        doc["rows"][key] = result
        atomic_write_json(json_path, doc)
        atomic_write_bytes(out / "table1.md", markdown(doc).encode())
    return doc


def _cell(ours: float | None, paper: float | None) -> str:
    o = "-" if ours is None else f"{ours:.1f}"
    return o if paper is None else f"{o} ({paper:.1f})"


def markdown(doc: dict) -> str:
    cfg = doc["config"]
    lines = [
        "# Table I, reproduced on the swarm-city dataset",
        "",
        f"Segmentation within the degraded region on the test episodes (unseen cities) of "
        f"`{doc['dataset'].get('preset')}` (seed {doc['dataset'].get('seed')}); "
        f"`{cfg['size']}` models, {cfg['iterations']} training iterations of batch "
        f"{cfg['batch_size']}, {cfg['eval_samples']} evaluation pairs per row"
        + (f", every row started from the backbone `{Path(cfg['backbone']).name}` "
           f"(class weighting {cfg.get('class_weighting', 'none')})"
           if cfg.get("backbone") else ", every row from random weights")
        + ". Each cell is ours (the paper's, AirSim, full SegNet with ImageNet weights). "
          "Percent.",
        "",
    ]
    for split in ("sequence", "cross"):
        lines += [f"## {split.capitalize()} split", "",
                  "| model | mean acc | mean IoU | " + " | ".join(PAPER_CLASSES)
                  + " | full-frame mIoU |",
                  "|---|---|---|" + "---|" * len(PAPER_CLASSES) + "---|"]
        for v in ORDER:
            row = doc["rows"].get(f"{v}/{split}")
            paper = PAPER.get(split, {}).get(v)
            if row is None and paper is None:
                continue
            r = row["degraded_region"] if row else None
            vals = ([r["mean_accuracy"], r["mean_iou"]] + [r["class_iou"][c]
                                                           for c in PAPER_CLASSES]
                    if r else [None] * 6)
            cells = [_cell(o, p) for o, p in zip(vals, paper or [None] * 6, strict=True)]
            full = "-" if not row else f"{row['full_frame']['mean_iou']:.1f}"
            lines.append(f"| {get_variant(v).paper_name} | " + " | ".join(cells)
                         + f" | {full} |")
        lines.append("")
    return "\n".join(lines) + "\n"
