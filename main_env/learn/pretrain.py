"""Pretraining the swarm-city backbone: our stand-in for the paper's ImageNet weights.

No ImageNet (or any) weights can be downloaded here, so every Table I row and the shipped
MAIN start from one SegNet trained on every training-city frame of the dataset, clean and
degraded (``degraded_fraction`` of each batch carries a degradation rectangle, so the
backbone sees noise the way the rows will). Vehicles and people cover a few per mille of
the pixels, so the cross-entropy is re-weighted per class (``class_weighting``):
``"median"`` is SegNet's own median-frequency balancing (weight = median frequency /
class frequency), ``"sqrt"`` its square root (milder), ``"none"`` the plain loss; the
frequencies come from the training labels and are stored in the checkpoint, so rows
trained from the backbone can use the same weights.

Reads top to bottom like ``train.py``: the config, the frame bank (all training frames in
memory), batch ``i`` as a pure function of (seed, i), the loop, checkpoints through the
same resume machinery (a killed run resumes to the same weights). ``evaluate_backbone``
measures full-frame and per-class IoU on clean and degraded test frames.
"""

from __future__ import annotations

import math
import os
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F
from tqdm.auto import tqdm

from main_env import metrics
from main_env.config import config_to_dict, derive_rng
from main_env.data.degrade import DegradationConfig, degrade
from main_env.data.schema import CLASS_NAMES, NUM_CLASSES, UNLABELED
from main_env.data.store import Dataset
from main_env.errors import ConfigError
from main_env.learn.train import _dataset_id, _device, distributed, resume_run, save_run
from main_env.models.checkpoint import paths
from main_env.models.segnet import normalize
from main_env.models.variants import WEIGHTINGS, build_model, class_weights


@dataclass(frozen=True)
class PretrainConfig:
    size: str = "lite"
    iterations: int = 4000
    batch_size: int = 16
    lr: float = 2e-3
    weight_decay: float = 1e-4
    # Measured at 1,200 iterations (experiments/results/README.md): sqrt 54.9 clean test mIoU
    # (car 27, bus 35), none 49.0 (car 9), median 44.1 (person weighted 64x).
    class_weighting: str = "sqrt"
    # Share of each batch that carries a degradation rectangle.
    degraded_fraction: float = 0.5
    flip: bool = True  # random horizontal flips
    seed: int = 0
    checkpoint_every: int = 200
    degradation: DegradationConfig = field(default_factory=DegradationConfig)

    def __post_init__(self) -> None:
        if self.class_weighting not in WEIGHTINGS:
            raise ConfigError(f"unknown class_weighting {self.class_weighting!r}; expected "
                              f"one of {WEIGHTINGS}")
        if self.iterations < 1 or self.batch_size < 1:
            raise ConfigError("iterations and batch_size must be positive")
        if not 0.0 <= self.degraded_fraction <= 1.0:
            raise ConfigError(f"degraded_fraction must be in [0, 1], got "
                              f"{self.degraded_fraction}")


class FrameBank:
    """Every frame of the episodes of ``part``, in memory: ``rgb`` uint8 (N, H, W, 3) and
    ``semantic`` uint8 (N, H, W), in episode, timestep, drone order."""

    def __init__(self, data: Dataset, part: str = "train", progress: bool = True) -> None:
        episodes = data.split(part)
        if not episodes:
            raise ConfigError(f"the dataset at {data.root} has no {part!r} episodes")
        rgb, sem = [], []
        for ep in tqdm(episodes, desc=f"load {part} frames", unit="episode",
                       disable=not progress):
            for t in range(ep.num_steps):
                arr = ep.timestep(t, fields=("rgb", "semantic"))
                rgb.append(arr["rgb"])
                sem.append(arr["semantic"])
        self.rgb = np.concatenate(rgb)
        self.semantic = np.concatenate(sem)

    def __len__(self) -> int:
        return len(self.rgb)

    def class_frequency(self) -> np.ndarray:
        """float64 (NUM_CLASSES,): each class's share of the labelled pixels."""
        counts = np.bincount(self.semantic.ravel(), minlength=NUM_CLASSES)[:NUM_CLASSES]
        counts = counts.astype(np.float64)
        counts[UNLABELED] = 0.0
        return counts / max(1.0, counts.sum())


def pretrain_batch(bank: FrameBank, cfg: PretrainConfig, it: int
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Batch ``it``: (images uint8 (B, 3, H, W), labels int64 (B, H, W)); a pure function
    of (cfg.seed, it), so a resumed run draws exactly the batches an uninterrupted one
    would."""
    rng = derive_rng(cfg.seed, 11, it)
    idx = rng.integers(0, len(bank), cfg.batch_size)
    dirty = rng.random(cfg.batch_size) < cfg.degraded_fraction
    flip = rng.random(cfg.batch_size) < 0.5 if cfg.flip else np.zeros(cfg.batch_size, bool)
    images, labels = [], []
    for i, d, fl in zip(idx, dirty, flip, strict=True):
        img, lab = bank.rgb[i], bank.semantic[i]
        if d:
            img, _ = degrade(img, rng, cfg.degradation)
        if fl:
            img, lab = img[:, ::-1], lab[:, ::-1]
        images.append(np.ascontiguousarray(img.transpose(2, 0, 1)))
        labels.append(np.ascontiguousarray(lab))
    return (torch.from_numpy(np.stack(images)),
            torch.from_numpy(np.stack(labels).astype(np.int64)))


def _lr(cfg: PretrainConfig, it: int) -> float:
    warm = min(1.0, (it + 1) / 100)
    return cfg.lr * warm * 0.5 * (1 + math.cos(math.pi * it / cfg.iterations))


def _identity(cfg_doc: dict | None) -> dict | None:
    if cfg_doc is None:
        return None
    full = {**config_to_dict(PretrainConfig()), **cfg_doc}
    return {k: v for k, v in full.items() if k != "checkpoint_every"}


def pretrain(cfg: PretrainConfig, data: str | os.PathLike | Dataset, out: str | os.PathLike,
             progress: bool = True, max_iterations_this_run: int | None = None,
             device: str | None = None, bank: FrameBank | None = None) -> Path:
    """Pretrain the backbone into checkpoint ``out`` (variant ``backbone``); resumes if
    ``out`` exists. ``max_iterations_this_run`` stops early (resumable later)."""
    rank, world = distributed()
    if world > 1:
        raise ConfigError("model pretrain runs in one process; launch it without torchrun")
    dev = _device(device, world)
    ds = data if isinstance(data, Dataset) else Dataset(data)
    torch.manual_seed(cfg.seed)
    model = build_model("backbone", cfg.size, (ds.height, ds.width))
    model.to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    weights, _ = paths(out)
    state_path = weights.with_suffix(".train.pt")
    cfg_doc = config_to_dict(cfg)
    start = resume_run(cfg_doc, _identity, "backbone", cfg.size, cfg.iterations, out, model,
                       opt, state_path)
    if start >= cfg.iterations:
        return weights
    bank = bank or FrameBank(ds, "train", progress)
    freq = bank.class_frequency()
    cw = class_weights(freq, cfg.class_weighting).to(dev)
    meta = {"train_config": cfg_doc, "dataset": _dataset_id(ds), "split": "frames",
            "processes": 1, "device": dev.type, "frames": len(bank),
            "class_frequency": {n: float(f) for n, f in zip(CLASS_NAMES, freq, strict=True)}}
    stop = cfg.iterations if max_iterations_this_run is None else min(
        cfg.iterations, start + max_iterations_this_run)
    bar = tqdm(total=cfg.iterations, initial=start, desc="pretrain backbone", unit="it",
               disable=not progress)
    model.train()
    t_last, losses = time.perf_counter(), deque(maxlen=50)
    try:
        for it in range(start, stop):
            images, labels = pretrain_batch(bank, cfg, it)
            images, labels = images.to(dev), labels.to(dev)
            for g in opt.param_groups:
                g["lr"] = _lr(cfg, it)
            logits = model.net(normalize(images))
            loss = F.cross_entropy(logits, labels, weight=cw, ignore_index=UNLABELED)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append({"seg": float(loss.detach())})
            bar.update(1)
            bar.set_postfix(seg=f"{np.mean([p['seg'] for p in losses]):.3f}")
            done = it + 1
            if done % cfg.checkpoint_every == 0 or done == stop:
                now = time.perf_counter()
                save_run(out, model, opt, state_path, done, meta, losses, now - t_last,
                         identity=_identity)
                t_last = now
    finally:
        bar.close()
    return weights


@torch.no_grad()
def evaluate_backbone(model: torch.nn.Module, data: Dataset, part: str = "test",
                      samples: int = 1000, degradation: DegradationConfig | None = None,
                      seed: int = 20_240_917, batch_size: int = 32,
                      progress: bool = True) -> dict:
    """A single-view model's segmentation of ``samples`` evenly spread frames of ``part``
    (run where the model is): full-frame figures on the clean frames, and on the same
    frames degraded (full frame and inside the rectangle). Per-class IoU in each
    (``metrics.summary``)."""
    from main_env.learn.evaluate import sample_indices

    model.eval()
    dev = next(model.parameters()).device
    episodes = data.split(part)
    if not episodes:
        raise ConfigError(f"the dataset at {data.root} has no {part!r} episodes")
    items = [(e, t, d) for e, ep in enumerate(episodes) for t in range(ep.num_steps)
             for d in range(data.num_drones)]
    chosen = [items[i] for i in sample_indices(len(items), samples)]
    degradation = degradation or DegradationConfig()
    c = NUM_CLASSES
    conf = {k: np.zeros((c, c), np.int64) for k in ("clean", "degraded_full",
                                                    "degraded_region")}
    bar = tqdm(total=len(chosen), desc="eval backbone", unit="frame", disable=not progress)
    for s in range(0, len(chosen), batch_size):
        clean, dirty, masks, labels = [], [], [], []
        for k, (e, t, d) in enumerate(chosen[s:s + batch_size]):
            fr = episodes[e].frame(t, d)
            img, mask = degrade(fr.rgb, derive_rng(seed, 13, s + k), degradation)
            clean.append(fr.rgb.transpose(2, 0, 1))
            dirty.append(img.transpose(2, 0, 1))
            masks.append(mask)
            labels.append(fr.semantic.astype(np.int64))
        lab = np.stack(labels)
        msk = np.stack(masks)
        for key, imgs in (("clean", clean), ("degraded", dirty)):
            x = torch.from_numpy(np.ascontiguousarray(np.stack(imgs)))
            pred = model(x.to(dev))["logits"].argmax(1).cpu().numpy()
            if key == "clean":
                conf["clean"] += metrics.confusion(pred, lab, None, c)
            else:
                conf["degraded_full"] += metrics.confusion(pred, lab, None, c)
                conf["degraded_region"] += metrics.confusion(pred, lab, msk, c)
        bar.update(len(lab))
    bar.close()
    return {"samples": len(chosen), "part": part,
            **{k: metrics.summary(v) for k, v in conf.items()}}


def backbone_markdown(result: dict, title: str = "Backbone") -> str:
    """An ``evaluate_backbone`` result as a Markdown table: one row per setting, one
    column per class."""
    names = list(result["clean"]["class_iou"])
    lines = [f"# {title}: {result['samples']} {result['part']} frames", "",
             "| frames | mean acc | mean IoU | " + " | ".join(names) + " |",
             "|---|---|---|" + "---|" * len(names)]
    for key, label in (("clean", "clean, full frame"), ("degraded_full",
                                                         "degraded, full frame"),
                       ("degraded_region", "degraded, inside the rectangle")):
        s = result[key]
        cls = " | ".join("-" if s["class_iou"][n] is None else f"{s['class_iou'][n]:.1f}"
                         for n in names)
        lines.append(f"| {label} | {s['mean_accuracy']:.1f} | {s['mean_iou']:.1f} | {cls} |")
    return "\n".join(lines) + "\n"
