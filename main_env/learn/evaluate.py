"""Evaluating a perception variant as the paper does: within the degraded region.

Every variant is evaluated on the same deterministic subset of test pairs with the same
degradations (the pair dataset's seed is fixed), so rows of the results table compare
like with like. Reports mean accuracy, mean IoU and per-class IoU inside the degraded
region and over the full frame, and, for MAIN variants, how good the correspondences are.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import default_collate
from tqdm.auto import tqdm

from main_env import metrics
from main_env.data.degrade import DegradationConfig
from main_env.data.schema import NUM_CLASSES
from main_env.data.store import Dataset
from main_env.errors import ConfigError
from main_env.learn.train import make_pairs, model_inputs
from main_env.models.checkpoint import load_checkpoint

EVAL_SEED = 20_240_917  # degradations of test pairs: fixed, the same for every variant
PAPER_CLASSES = ("building", "bus", "car", "road")


def sample_indices(n: int, max_samples: int) -> np.ndarray:
    """A deterministic, evenly spread subset of ``max_samples`` of ``n`` items."""
    if max_samples >= n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_samples).round().astype(np.int64))


def registered_corr(model, pairs, idx: np.ndarray, primary: torch.Tensor, aux: torch.Tensor,
                    alignment: str, pose_noise: tuple[float, float],
                    radius: int = 8, refine: str = "pnp") -> torch.Tensor:
    """int64 (B, 1, Hs, Ws): MAIN's registered correspondences for the pairs ``idx`` (their
    images ``primary``, ``aux`` uint8 (B, 3, H, W)), as a registered swarm's receiver
    computes them (``models.registration.register``): both views' poses drawn with
    ``pose_noise`` (metres, degrees) from a generator per pair (the same for every
    model), the auxiliary's depth as its reply carries it, NO_MATCH where the warp gives
    none or the peer is refused; ``refine`` is pose+learned's correction (the shipped
    windowed smoother where it takes part)."""
    from main_env.config import derive_rng
    from main_env.data.schema import SensorRecord
    from main_env.data.sensors import SensorNoise, sensor_record
    from main_env.models.registration import received_geometry, register

    noise = SensorNoise(*pose_noise)
    stride = primary.shape[-1] // model.grid[1]
    fa = fb = window = None
    if alignment == "pose+learned":
        fa = model.encode(primary)[0].numpy()
        fb = model.encode(aux)[0].numpy()
        if "window" in refine:
            from main_env.models.window import WindowAligner, load_window

            window = WindowAligner(load_window(), model.log_temperature)
    out = []
    for j, i in enumerate(idx):
        e, va, vb = pairs.views(int(i))
        rng = derive_rng(EVAL_SEED, 11, int(i))
        a, b = pairs.frame(e, *va), pairs.frame(e, *vb)
        rgb = primary[j].permute(1, 2, 0).numpy()
        rx = sensor_record(a, rgb, noise, rng)
        rx = SensorRecord(rgb, rx.depth, rx.pose, rx.K, rx.t)
        tx = received_geometry(sensor_record(b, b.rgb, noise, rng))
        al = register(rx, tx, alignment, stride, None if fa is None else fa[j],
                      None if fb is None else fb[j], radius, refine, window).alignment
        out.append(np.where(al.score > al.nomatch, al.index, model.no_match))
    return torch.from_numpy(np.stack(out))[:, None]


@torch.no_grad()
def evaluate(model: torch.nn.Module, pairs, max_samples: int = 1000, batch_size: int = 16,
             progress: bool = True, device: str | torch.device | None = None,
             alignment: str = "learned", pose_noise: tuple[float, float] = (0.0, 0.0),
             refine: str = "pnp") -> dict:
    """Metrics of ``model`` (built by the registry) on a pair dataset, run on ``device``
    (default: where the model is). A MAIN may be evaluated registered: ``alignment``
    "pose" or "pose+learned" with ``pose_noise`` (``registered_corr``), or with the
    ground-truth correspondences forced in ("truth": what its decoder makes of a perfect
    alignment, the ceiling of every alignment)."""
    if alignment != "learned" and getattr(model, "variant", None) != "main":
        raise ConfigError(f"alignment={alignment!r} aligns a MAIN's features; "
                          f"{getattr(model, 'variant', type(model).__name__)} has none")
    model.eval()
    if device is not None:
        model.to(device)
    dev = next(model.parameters()).device
    idx = sample_indices(len(pairs), max_samples)
    c = model.net.cfg.num_classes if hasattr(model, "net") else NUM_CLASSES
    conf_region = np.zeros((c, c), np.int64)
    conf_full = np.zeros((c, c), np.int64)
    corr_stats = np.zeros(4, np.int64)  # correct cells, cells, correct true matches, matches
    near = np.zeros(2, np.int64)  # degraded cells with a true match: within one cell, all
    took_peer = np.zeros(2, np.int64)  # degraded cells fed from a peer, degraded cells
    bar = tqdm(total=len(idx), desc=f"eval {model.variant}", unit="pair", disable=not progress)
    for start in range(0, len(idx), batch_size):
        batch = default_collate([pairs[int(i)] for i in idx[start:start + batch_size]])
        primary, aux = model_inputs(model.variant, batch)
        forced = None
        if alignment == "truth":
            forced = batch["corr"].long().reshape(len(primary), 1, *batch["corr"].shape[-2:])
            forced = forced.to(dev)
        elif alignment != "learned":
            forced = registered_corr(model, pairs, idx[start:start + batch_size], primary,
                                     aux, alignment, pose_noise, refine=refine).to(dev)
        extra = {} if forced is None else {"forced_corr": forced}
        out = model(primary.to(dev), None if aux is None else aux.to(dev), **extra)
        out = {k: v.cpu() if isinstance(v, torch.Tensor) else v for k, v in out.items()}
        pred = out["logits"].argmax(1).numpy()
        label = batch["label"].numpy()
        mask = batch["mask"].numpy()
        conf_region += metrics.confusion(pred, label, mask, c)
        conf_full += metrics.confusion(pred, label, None, c)
        if out.get("corr_logits") is not None:
            logits = out["corr_logits"][:, 0]
            # registered: the correspondences fused are the forced ones, not MAIN's own
            guess = (logits.argmax(1) if forced is None else forced[:, 0]).cpu().numpy()
            gt = batch["corr"].numpy()
            nm = logits.shape[1] - 1
            corr_stats += [(guess == gt).sum(), gt.size, ((guess == gt) & (gt != nm)).sum(),
                           (gt != nm).sum()]
            s = mask.shape[-1] // gt.shape[-1]
            cell_mask = mask[:, s // 2::s, s // 2::s]
            took_peer += [(out["source"].numpy() > 0)[cell_mask].sum(), cell_mask.sum()]
            wb = gt.shape[-1]
            true = cell_mask & (gt != nm)
            close = (np.abs(guess // wb - gt // wb) <= 1) & (np.abs(guess % wb - gt % wb) <= 1)
            near += [(close & true & (guess != nm)).sum(), true.sum()]
        bar.update(len(pred))
    bar.close()
    result = {"samples": int(len(idx)), "degraded_region": metrics.summary(conf_region),
              "full_frame": metrics.summary(conf_full)}
    if corr_stats[1]:
        result["correspondence"] = {
            "cell_accuracy": 100 * corr_stats[0] / corr_stats[1],
            "match_recall": 100 * corr_stats[2] / max(1, corr_stats[3]),
            "degraded_cells_from_peer": 100 * took_peer[0] / max(1, took_peer[1]),
            # degraded cells that have a true match, matched within one cell of it
            "degraded_within_one_cell": 100 * near[0] / max(1, near[1]),
        }
    return result


def degradation_of(meta: dict) -> DegradationConfig:
    """The degradation a checkpoint was trained with (its metadata's train config)."""
    cfg = meta.get("train_config", {}).get("degradation", {})
    return DegradationConfig(**{k: tuple(v) if isinstance(v, list) else v
                                for k, v in cfg.items()})


def evaluate_checkpoint(ckpt: str | os.PathLike, data: str | os.PathLike | Dataset,
                        split: str = "cross", part: str = "test", max_samples: int = 1000,
                        progress: bool = True, min_overlap: float = 0.0,
                        device: str | None = None, alignment: str = "learned",
                        pose_noise: tuple[float, float] = (0.0, 0.0),
                        refine: str = "pnp") -> dict:
    """Load a checkpoint and evaluate it on ``part`` of ``data`` with ``split`` pairs
    (Cross: only those whose views overlap by ``min_overlap``, if given), on ``device``
    ("auto": CUDA if available; default CPU)."""
    model, meta = load_checkpoint(ckpt)
    ds = data if isinstance(data, Dataset) else Dataset(data)
    train_cfg = meta.get("train_config", {})
    pairs = make_pairs(ds, split, part, EVAL_SEED, degradation_of(meta), int(train_cfg.get("k", 1)),
                       min_overlap=min_overlap)
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    result = evaluate(model, pairs, max_samples=max_samples, progress=progress, device=device,
                      alignment=alignment, pose_noise=pose_noise, refine=refine)
    if alignment != "learned":
        result.update({"alignment": alignment, "pose_noise": list(pose_noise)})
    if alignment == "pose+learned":
        result["refine"] = refine
    result.update({"checkpoint": str(Path(ckpt)), "variant": meta["variant"],
                   "size": meta["size"], "split": split, "part": part,
                   "min_overlap": min_overlap,
                   "trained_iterations": meta.get("iteration"),
                   "trained_on": meta.get("split")})
    return result


def markdown(result: dict) -> str:
    """One evaluation as a Markdown table (the paper's columns, then all classes)."""
    ov = result.get("min_overlap") or 0.0
    lines = [f"# {result['variant']} ({result['size']}) on the {result['split']} split, "
             f"{result['part']} episodes, {result['samples']} pairs"
             + (f" whose views overlap by at least {ov:g}" if ov else ""), "",
             "| region | mean acc | mean IoU | " + " | ".join(PAPER_CLASSES) + " |",
             "|---|---|---|" + "---|" * len(PAPER_CLASSES)]
    for key, name in (("degraded_region", "degraded"), ("full_frame", "full frame")):
        s = result[key]
        cls = " | ".join(_fmt(s["class_iou"][k]) for k in PAPER_CLASSES)
        lines.append(f"| {name} | {s['mean_accuracy']:.2f} | {s['mean_iou']:.2f} | {cls} |")
    lines += ["", "All classes, IoU in the degraded region: " + ", ".join(
        f"{k} {_fmt(v)}" for k, v in result["degraded_region"]["class_iou"].items())]
    if "correspondence" in result:
        c = result["correspondence"]
        lines += ["", f"Correspondences: {c['cell_accuracy']:.1f}% of cells right, "
                      f"{c['match_recall']:.1f}% of true matches found; "
                      f"{c['degraded_cells_from_peer']:.1f}% of degraded cells took a peer's "
                      f"feature; {c.get('degraded_within_one_cell', float('nan')):.1f}% of "
                      f"degraded cells with a true match were matched within one cell."]
    return "\n".join(lines) + "\n"


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.2f}"
