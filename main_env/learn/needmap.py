"""Training and measuring the learned need map (``models/needmap.py``).

Samples are recorded frames of a dataset's training split, each degraded with a kind
drawn among every kind (or left clean), inside a rectangle of sides 0.15-0.65 of the
image; the target is ``needed_cells`` of the clean and degraded images (the world's
truth, used at training time only). The decision threshold is chosen on the validation
split: the one whose worst kind's recall is highest while every kind's precision stays at
least ``MIN_PRECISION``. ``measure`` gives per kind the needed-cell precision and recall
on a split the net never saw.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from main_env.data.degrade import KINDS, DegradationConfig, apply, sample_rect
from main_env.data.store import Dataset
from main_env.models.needmap import (
    NEEDED_THRESHOLD,
    NeedMapNet,
    load_need_map,
    needed_cells,
    save_need_map,
)

SIZE = (0.15, 0.65)  # rectangle sides of the training samples
CLEAN_SHARE = 0.15  # samples left clean (nothing is needed: false alarms cost)
MIN_PRECISION = 0.85


def frames(data: Dataset, split: str, per_episode: int, seed: int) -> np.ndarray:
    """uint8 (M, H, W, 3): ``per_episode`` timesteps of each episode of ``split``, every
    drone's camera."""
    rng = np.random.default_rng(seed)
    out = []
    for ep in data.split(split):
        for t in sorted(rng.choice(ep.num_steps, min(per_episode, ep.num_steps),
                                   replace=False)):
            out.append(ep.timestep(int(t), ("rgb",))["rgb"])
    return np.concatenate(out)


def samples(pool: np.ndarray, count: int, rng: np.random.Generator,
            kinds: tuple[str, ...] = KINDS, clean_share: float = CLEAN_SHARE,
            stride: int = 4) -> tuple[np.ndarray, np.ndarray, list[str | None]]:
    """(images uint8 (B, H, W, 3), needed bool (B, H/stride, W/stride), kinds): frames of
    ``pool`` degraded with a drawn kind (None: left clean)."""
    h, w = pool.shape[1:3]
    images = np.empty((count,) + pool.shape[1:], np.uint8)
    needed = np.zeros((count, h // stride, w // stride), bool)
    drawn: list[str | None] = []
    for i in range(count):
        clean = pool[rng.integers(len(pool))]
        if rng.random() < clean_share:
            images[i], kind = clean, None
        else:
            kind = kinds[int(rng.integers(len(kinds)))]
            cfg = DegradationConfig(kind=kind, size=SIZE)
            images[i], _ = apply(clean, sample_rect(rng, h, w, cfg), cfg, rng)
            needed[i] = needed_cells(clean, images[i], stride)
        drawn.append(kind)
    return images, needed, drawn


def _logits(net: NeedMapNet, images: np.ndarray) -> torch.Tensor:
    return net(torch.from_numpy(images).permute(0, 3, 1, 2).float())


def train(data: str, out: str, steps: int = 2000, batch: int = 32, lr: float = 2e-3,
          seed: int = 0, per_episode: int = 16, max_minutes: float | None = None,
          log=print) -> dict:
    """Train a need map on ``data``'s training split, choose its threshold on the
    validation split, measure it on the test split, and save it at ``out``; returns the
    record written into its metadata."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    ds = Dataset(data)
    pool = frames(ds, "train", per_episode, seed)
    net = NeedMapNet()
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, lr, total_steps=steps)
    started = time.perf_counter()
    done = 0
    for step in range(steps):
        images, needed, _ = samples(pool, batch, rng)
        logits = _logits(net, images)
        target = torch.from_numpy(needed).float()
        loss = F.binary_cross_entropy_with_logits(logits, target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        done = step + 1
        if step % 100 == 0:
            log(f"step {step} loss {loss.item():.4f} ({time.perf_counter() - started:.0f} s)")
        if max_minutes is not None and time.perf_counter() - started > 60 * max_minutes:
            log(f"stopped at step {done} ({max_minutes} minutes)")
            break
    net.eval()
    val = probabilities_by_kind(net, frames(ds, "val", per_episode, seed + 1), seed + 2)
    threshold = choose_threshold(val)
    record = {"image_size": [ds.height, ds.width], "threshold": threshold,
              "needed_threshold_grey": NEEDED_THRESHOLD,
              "trained": {"data": Path(data).name, "steps": done, "batch": batch, "lr": lr,
                          "seed": seed, "seconds": round(time.perf_counter() - started, 1),
                          "frames": int(len(pool)), "kinds": list(KINDS),
                          "size": list(SIZE), "clean_share": CLEAN_SHARE},
              "val": scores(val, threshold)}
    save_need_map(net, out, record)
    return record


def probabilities_by_kind(net: NeedMapNet, pool: np.ndarray, seed: int,
                          per_kind: int = 256) -> dict:
    """{kind or "clean": (probabilities float32 (B, Hs, Ws), needed bool)} of
    ``per_kind`` samples of each kind and of clean frames."""
    rng = np.random.default_rng(seed)
    out = {}
    for kind in (*KINDS, "clean"):
        kinds = KINDS if kind == "clean" else (kind,)
        images, needed, _ = samples(pool, per_kind, rng, kinds,
                                    clean_share=1.0 if kind == "clean" else 0.0)
        with torch.no_grad():
            probs = np.concatenate([torch.sigmoid(_logits(net, images[i:i + 64])).numpy()
                                    for i in range(0, len(images), 64)])
        out[kind] = (probs, needed)
    return out


def scores(by_kind: dict, threshold: float) -> dict:
    """Per kind the needed-cell recall and precision at ``threshold`` (precision counts
    the clean frames' false alarms in proportion), and the clean frames' false-alarm
    share."""
    clean_p, _ = by_kind["clean"]
    false_clean = float((clean_p > threshold).mean())
    out = {}
    for kind, (p, need) in by_kind.items():
        if kind == "clean":
            continue
        hit = p > threshold
        tp = float((hit & need).sum())
        fp = float((hit & ~need).sum())
        out[kind] = {"recall": tp / max(float(need.sum()), 1.0),
                     "precision": tp / max(tp + fp, 1.0)}
    out["clean_false_alarm"] = false_clean
    return out


def choose_threshold(by_kind: dict) -> float:
    """The threshold whose worst kind's recall is highest with every kind's precision at
    least ``MIN_PRECISION`` (where none reaches it: the one of the best worst-kind F1)."""
    feasible, fallback = [], []
    for th in np.linspace(0.05, 0.95, 91):
        s = scores(by_kind, float(th))
        kinds = [v for k, v in s.items() if k != "clean_false_alarm"]
        worst_recall = min(v["recall"] for v in kinds)
        worst_f1 = min(2 * v["recall"] * v["precision"] / max(v["recall"] + v["precision"],
                                                               1e-9) for v in kinds)
        if min(v["precision"] for v in kinds) >= MIN_PRECISION:
            feasible.append((worst_recall, float(th)))
        fallback.append((worst_f1, float(th)))
    return max(feasible)[1] if feasible else max(fallback)[1]


def measure(data: str, path: str | None = None, split: str = "test", seed: int = 7,
            per_episode: int = 16, per_kind: int = 256) -> dict:
    """Per kind the precision and recall of the need map at ``path`` (default the
    shipped one) on ``split`` of ``data``, at its own threshold; beside them the noise
    detector's (``data/sensors.dirt_estimate``) on the same samples."""
    from main_env.data.sensors import dirt_estimate

    nm = load_need_map(path)
    pool = frames(Dataset(data), split, per_episode, seed)
    by_kind = probabilities_by_kind(nm.net, pool, seed + 1, per_kind)
    learned = scores(by_kind, nm.threshold)
    rng = np.random.default_rng(seed + 1)  # the same samples for the noise detector
    detector = {}
    for kind in (*KINDS, "clean"):
        kinds = KINDS if kind == "clean" else (kind,)
        images, needed, _ = samples(pool, per_kind, rng, kinds,
                                    clean_share=1.0 if kind == "clean" else 0.0)
        detector[kind] = (np.stack([dirt_estimate(im, 4) for im in images]).astype(
            np.float32), needed)
    return {"split": split, "data": str(data), "samples_per_kind": per_kind,
            "threshold": nm.threshold, "learned": learned,
            "noise_detector": scores(detector, 0.5)}


def write_measure(record: dict, out: str | Path) -> None:
    Path(out).write_text(json.dumps(record, indent=2) + "\n")
