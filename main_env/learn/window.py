"""Training ``"pose+learned"``'s windowed smoother (``models/window.py``), resumably.

The shipped MAIN is frozen: its encoder gives both drones' features (the receiver's from
its degraded image) and its temperature the windowed volume's scale. A sample is a Cross
pair of the training split; its pose noise is drawn per sample, sigma uniform over
``[0, max_noise]`` metres and degrees (one model serves the whole sweep), the receiver's
and the sender's errors drawn apart; the warp (``models/registration.py``) places the
windows, the receiver's own dirt estimate is its context (never the true rectangle), and
the loss is cross-entropy against the ground-truth cell correspondences expressed as
window offsets (cells whose true cell is outside the window are not scored).

Batch i is a pure function of the seed and i, so a resumed run draws the batches an
uninterrupted one would. Every ``checkpoint_every`` iterations the resume state (one
file, atomically replaced) and the public weights are written; validation reports, at
fixed noise levels, how many degraded and clean cells with a true match land within one
cell of it, for the raw windowed volume (the untrained smoother) and the smoother.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F
from tqdm.auto import tqdm

from main_env.config import derive_rng
from main_env.data.pairs import CrossPairs
from main_env.data.sensors import SensorNoise, dirt_estimate, sensor_record
from main_env.errors import ConfigError
from main_env.models.registration import received_geometry, warp
from main_env.models.window import (
    WindowSmoother,
    context_of,
    save_window,
    targets,
    window_centres,
    window_volume,
)


@dataclass(frozen=True)
class WindowTrainConfig:
    iterations: int = 3000
    batch_size: int = 16
    lr: float = 2e-3
    radius: int = 8
    width: int = 32
    max_noise: float = 5.0  # sigma drawn per sample in [0, max_noise] (metres and degrees)
    min_overlap: float = 0.1  # Cross pairs kept for training (see CrossPairs)
    seed: int = 0
    checkpoint_every: int = 100
    val_pairs: int = 48
    val_noise: tuple[float, ...] = (0.2, 1.0, 2.0, 5.0)

    def __post_init__(self) -> None:
        if self.iterations < 1 or self.batch_size < 1 or self.checkpoint_every < 1:
            raise ConfigError("iterations, batch_size and checkpoint_every must be >= 1")
        if not (np.isfinite(self.max_noise) and self.max_noise >= 0):
            raise ConfigError(f"max_noise must be a finite number >= 0, got {self.max_noise}")


class WindowSamples:
    """Cross pairs as the windowed smoother's samples: the pair (cached: its degraded
    image, its auxiliary and its correspondences do not depend on the noise) and, per
    noise draw, the warp's windows and the receiver's context."""

    def __init__(self, pairs: CrossPairs, stride: int) -> None:
        self.pairs, self.stride = pairs, stride
        self._cache: dict[int, tuple] = {}

    def __len__(self) -> int:
        return len(self.pairs)

    def pair(self, i: int) -> tuple:
        if i not in self._cache:
            item = self.pairs[i]
            primary = item["primary"]
            rgb = primary.permute(1, 2, 0).numpy()
            self._cache[i] = (primary, item["aux"], item["corr"].long(),
                              dirt_estimate(rgb, self.stride), item["mask"].numpy())
        return self._cache[i]

    def draw(self, i: int, sigma: float, rng: np.random.Generator) -> tuple:
        """(centres int64 (Hs, Ws), context float32 (Na, CONTEXT)) of pair i with both
        poses drawn at ``sigma`` from ``rng``."""
        dirty = self.pair(i)[3]
        e, va, vb = self.pairs.views(i)
        fa, fb = self.pairs.frame(e, *va), self.pairs.frame(e, *vb)
        noise = SensorNoise(sigma, sigma)
        rx = sensor_record(fa, fa.rgb, noise, rng)
        geo = received_geometry(sensor_record(fb, fb.rgb, noise, rng))
        shape = fa.rgb.shape[:2]
        al = warp(geo, rx.pose, rx.K, shape, self.stride,
                  sender_stride=self.stride * geo.depth.shape[0] // shape[0])
        grid_b = (fb.depth.shape[0] // self.stride, fb.depth.shape[1] // self.stride)
        nm = grid_b[0] * grid_b[1]
        centres, own = window_centres(al.index, (al.index < nm) & (al.score > 0), grid_b)
        return centres, context_of(al.score, al.nomatch, own, dirty)


def batch_of(samples: WindowSamples, model, idx: np.ndarray, sigmas: np.ndarray, rngs
             ) -> dict:
    """The tensors of one batch: features (no gradient), windows, context, targets."""
    items = [samples.pair(int(i)) for i in idx]
    draws = [samples.draw(int(i), float(s), r) for i, s, r in zip(idx, sigmas, rngs,
                                                                    strict=True)]
    with torch.no_grad():
        fa = model.encode(torch.stack([it[0] for it in items]))[0]
        fb = model.encode(torch.stack([it[1] for it in items]))[0]
    centres = torch.from_numpy(np.stack([d[0] for d in draws]))
    ctx = torch.from_numpy(np.stack([d[1] for d in draws]))
    corr = torch.stack([it[2].reshape(centres.shape[1:]) for it in items])
    dirty = torch.from_numpy(np.stack([it[3] for it in items]))
    s = samples.stride
    cells = torch.from_numpy(np.stack([it[4][s // 2::s, s // 2::s] for it in items]))
    return {"fa": fa, "fb": fb, "centres": centres, "context": ctx, "corr": corr,
            "dirty": dirty, "region": cells}


def forward(net: WindowSmoother, model, b: dict, raw: bool = False
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """(logits (B, Na, W+1), window cells (B, Na, W)); ``raw``: the raw volume's."""
    log_p, cells = window_volume(b["fa"], b["fb"], b["centres"], net.radius,
                                 model.log_temperature.detach())
    if raw:
        return log_p, cells
    return net(log_p, b["context"], tuple(b["centres"].shape[1:])), cells


def within_one(logits: torch.Tensor | None, cells: torch.Tensor, b: dict) -> dict:
    """Counts of true-match cells (degraded: in the true rectangle; clean: outside) whose
    prediction (the argmax, taken as a match where it beats no match by mass) lies within
    one cell of the truth; ``logits`` None: the warp's own prediction (the window's
    centre where the warp landed)."""
    if logits is None:
        idx = b["centres"].flatten(1)
        take = b["context"][..., 2] > 0
    else:
        prob = logits.softmax(-1)
        j = prob[..., :-1].argmax(-1)
        idx = torch.gather(cells, 2, j[..., None])[..., 0]
        take = (1 - prob[..., -1]) > prob[..., -1]
    hb, wb = b["fb"].shape[-2:]
    t = b["corr"].flatten(1)
    has = t != hb * wb
    close = ((idx // wb - t // wb).abs() <= 1) & ((idx % wb - t % wb).abs() <= 1) & take \
        & (idx >= 0)
    out = {}
    for name, where in (("degraded", b["region"].flatten(1)), ("clean", ~b["region"].flatten(1))):
        out[name] = (int((close & has & where).sum()), int((has & where).sum()))
    return out


def validate(net, model, samples: WindowSamples, cfg: WindowTrainConfig) -> dict:
    """Within-one-cell shares (%) at each of ``cfg.val_noise``, for the warp alone, the raw
    windowed volume and the smoother, on ``cfg.val_pairs`` evenly spread pairs with noise
    drawn from fixed generators."""
    idx = np.unique(np.linspace(0, len(samples) - 1, cfg.val_pairs).round().astype(np.int64))
    net.eval()
    out = {}
    with torch.no_grad():
        for sigma in cfg.val_noise:
            tot = {k: np.zeros(6, np.int64) for k in ("degraded", "clean")}
            for start in range(0, len(idx), 16):
                part = idx[start:start + 16]
                rngs = [derive_rng(cfg.seed, 99, int(i), int(1000 * sigma)) for i in part]
                b = batch_of(samples, model, part, np.full(len(part), sigma), rngs)
                raw = within_one(*forward(net, model, b, raw=True), b)
                got = within_one(*forward(net, model, b), b)
                warped = within_one(None, None, b)
                for k in tot:
                    tot[k] += [*warped[k], *raw[k], *got[k]]
            out[f"{sigma:g}"] = {k: {name: round(100 * v[2 * j] / max(1, v[2 * j + 1]), 1)
                                     for j, name in enumerate(("warp", "raw", "smoothed"))}
                                 for k, v in tot.items()}
    net.train()
    return out


def train_window(cfg: WindowTrainConfig, data, val_data, out: str | os.PathLike,
                 model_path=None, minutes: float | None = None, progress: bool = True) -> dict:
    """Train (or resume) a windowed smoother into ``out`` (resume state ``state.pt``, the
    weights ``window-lite.safetensors/json``, the log ``log.jsonl``); stops after
    ``cfg.iterations`` or ``minutes`` of this call. Returns the last validation."""
    import json

    from main_env.models.checkpoint import load_checkpoint

    torch.manual_seed(cfg.seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model = load_checkpoint(model_path)[0] if model_path is not None else _shipped_main()
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    stride = model.image_size[0] // model.grid[0]
    pairs = CrossPairs(data, "train", min_overlap=cfg.min_overlap, stride=stride,
                       progress=progress)
    pairs.preload(progress=progress)  # samples draw timesteps at random
    train = WindowSamples(pairs, stride)
    val = WindowSamples(CrossPairs(val_data, "val", min_overlap=cfg.min_overlap,
                                   stride=stride, seed=1), stride)
    net = WindowSmoother(cfg.radius, cfg.width)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    state_path = out / "state.pt"
    start = 0
    if state_path.is_file():
        state = torch.load(state_path, weights_only=False)
        if state["config"] != asdict(cfg):
            raise ConfigError(f"{state_path} is a run of another config ({state['config']}); "
                              f"use a new --out or the same options")
        net.load_state_dict(state["net"])
        opt.load_state_dict(state["opt"])
        start = int(state["iteration"])
    t0 = time.monotonic()
    net.train()
    last = {}
    bar = tqdm(range(start, cfg.iterations), desc="train window", unit="it",
               initial=start, total=cfg.iterations, disable=not progress)
    log = (out / "log.jsonl").open("a")
    for it in bar:
        rng = derive_rng(cfg.seed, it)
        idx = rng.integers(0, len(train), cfg.batch_size)
        sigmas = rng.uniform(0, cfg.max_noise, cfg.batch_size)
        rngs = [derive_rng(cfg.seed, it, k) for k in range(cfg.batch_size)]
        b = batch_of(train, model, idx, sigmas, rngs)
        logits, _ = forward(net, model, b)
        tgt = targets(b["corr"], b["centres"], cfg.radius, tuple(b["fb"].shape[-2:]))
        lr = cfg.lr * 0.5 * (1 + np.cos(np.pi * it / cfg.iterations))
        for g in opt.param_groups:
            g["lr"] = lr
        loss = F.cross_entropy(logits.flatten(0, 1), tgt.flatten(), ignore_index=-100)
        opt.zero_grad()
        loss.backward()
        opt.step()
        bar.set_postfix(loss=f"{loss.item():.3f}")
        done = it + 1
        stop = minutes is not None and time.monotonic() - t0 > 60 * minutes
        if done % cfg.checkpoint_every == 0 or done == cfg.iterations or stop:
            last = validate(net, model, val, cfg) if (done % (5 * cfg.checkpoint_every) == 0
                                                      or done == cfg.iterations or stop) else {}
            log.write(json.dumps({"iteration": done, "loss": round(loss.item(), 4),
                                  "val": last}) + "\n")
            log.flush()
            tmp = out / "state.tmp.pt"
            torch.save({"config": asdict(cfg), "net": net.state_dict(),
                        "opt": opt.state_dict(), "iteration": done}, tmp)
            os.replace(tmp, state_path)
            save_window(net, out / "window-lite", {"iterations": done, "config": asdict(cfg),
                                                   "val": last})
        if stop:
            break
    log.close()
    return last


def _shipped_main():
    from main_env.models.checkpoint import load_checkpoint, shipped_checkpoint

    return load_checkpoint(shipped_checkpoint("main"))[0]
