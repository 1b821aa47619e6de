"""Pictures and summaries of a recorded dataset (``main-env dataset view`` and ``info``)."""

from __future__ import annotations

import cv2
import numpy as np

from main_env.data.correspond import correspond, no_match, overlap_fraction
from main_env.data.schema import CLASS_NAMES, NUM_CLASSES, colorize
from main_env.data.store import Dataset, Episode


def depth_picture(depth: np.ndarray, max_depth: float = 120.0) -> np.ndarray:
    """float32 (H, W) metres -> uint8 (H, W, 3) colour map (near bright, sky black)."""
    d = np.where(np.isfinite(depth), depth, max_depth)
    scaled = (255 * (1 - np.clip(d / max_depth, 0, 1))).astype(np.uint8)
    pic = cv2.applyColorMap(scaled, cv2.COLORMAP_INFERNO)[..., ::-1]
    pic[~np.isfinite(depth)] = 0
    return pic


def _label(img: np.ndarray, text: str) -> np.ndarray:
    img = img.copy()
    cv2.putText(img, text, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (255, 255, 255), 1,
                cv2.LINE_AA)
    return img


def correspondence_picture(episode: Episode, t: int, a: int, b: int, stride: int = 4,
                           every: int = 4) -> np.ndarray:
    """Views a and b side by side with lines between matched cells (every ``every``-th)."""
    fa, fb = episode.frame(t, a), episode.frame(t, b)
    corr = correspond(episode, (t, a), (t, b), stride)
    h, w = fa.rgb.shape[:2]
    ws = w // stride
    nm = no_match(h // stride, ws)
    canvas = np.concatenate([fa.rgb, fb.rgb], axis=1).copy()
    ys, xs = np.nonzero(corr != nm)
    keep = (ys % every == 0) & (xs % every == 0)
    rng = np.random.default_rng(0)
    for y, x in zip(ys[keep], xs[keep], strict=True):
        target = int(corr[y, x])
        by, bx = divmod(target, ws)
        p0 = (int(x * stride + stride // 2), int(y * stride + stride // 2))
        p1 = (int(bx * stride + stride // 2 + w), int(by * stride + stride // 2))
        color = tuple(int(c) for c in rng.integers(80, 256, 3))
        cv2.line(canvas, p0, p1, color, 1, cv2.LINE_AA)
    frac = overlap_fraction(corr, nm)
    return _label(canvas, f"t={t} drone {a} -> drone {b}: {100 * frac:.0f}% cells matched")


def timestep_picture(episode: Episode, t: int, scale: int = 2,
                     drones: int | None = None) -> np.ndarray:
    """uint8 RGB picture of one timestep: per drone (the first ``drones``, default all) a
    row of rgb | semantic | depth, then the correspondence picture of the pair of distinct
    drones that overlaps most."""
    arr = episode.timestep(t)
    rows = []
    for d in range(episode.num_drones if drones is None else min(drones, episode.num_drones)):
        rows.append(np.concatenate([
            _label(arr["rgb"][d], f"drone {d} rgb"),
            _label(colorize(arr["semantic"][d]), "semantic"),
            _label(depth_picture(arr["depth"][d]), "depth")], axis=1))
    grid = np.concatenate(rows, axis=0)
    best, best_frac = (0, 1), -1.0
    for a in range(episode.num_drones):
        for b in range(episode.num_drones):
            if a != b:
                c = correspond(episode, (t, a), (t, b))
                f = overlap_fraction(c, c.size)
                if f > best_frac:
                    best, best_frac = (a, b), f
    corr = correspondence_picture(episode, t, *best)
    pad = np.zeros((corr.shape[0], grid.shape[1] - corr.shape[1], 3), np.uint8)
    out = np.concatenate([grid, np.concatenate([corr, pad], axis=1)], axis=0)
    return cv2.resize(out, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)


def summarize(ds: Dataset, overlap_samples: int = 24) -> dict:
    """Episodes, frames, drones, class frequencies (from the manifest) and cross-view
    overlap statistics on ``overlap_samples`` timesteps spread over the dataset."""
    counts = np.zeros(NUM_CLASSES, np.int64)
    splits: dict[str, int] = {}
    for e in ds.episodes:
        counts += np.asarray(e.entry["class_pixels"], np.int64)
        splits[e.split] = splits.get(e.split, 0) + 1
    total = max(1, int(counts.sum()))
    frames = sum(e.num_steps * e.num_drones for e in ds.episodes)
    picks = [(e, t) for e in ds.episodes for t in range(e.num_steps)]
    sel = np.linspace(0, len(picks) - 1, min(overlap_samples, len(picks))).round().astype(int)
    fracs, per_drone = [], []
    for i in sel:
        e, t = picks[i]
        for a in range(e.num_drones):
            mine = []
            for b in range(e.num_drones):
                if a != b:
                    c = correspond(e, (t, a), (t, b))
                    mine.append(overlap_fraction(c, c.size))
            fracs += mine
            if mine:
                per_drone.append(mine)
    fr = np.array(fracs) if fracs else np.zeros(1)
    # Per drone and timestep: how much its best peer sees of its view, and whether the
    # choice of peer matters (one peer covers half its view, another does not).
    best = np.array([max(m) for m in per_drone]) if per_drone else np.zeros(1)
    heavy = np.array([[f >= 0.5 for f in m] for m in per_drone]) if per_drone else \
        np.zeros((1, 1), bool)
    return {
        "root": str(ds.root),
        "preset": ds.manifest.get("preset"),
        "seed": ds.manifest.get("seed"),
        "episodes": len(ds.episodes),
        "splits": splits,
        "frames": frames,
        "drones": ds.num_drones,
        "image": [ds.height, ds.width],
        "bytes": int(sum(e.entry["bytes"] for e in ds.episodes)),
        "class_frequency": {CLASS_NAMES[i]: float(counts[i] / total) for i in range(NUM_CLASSES)},
        "cross_overlap": {
            "pairs_sampled": len(fracs),
            "mean": float(fr.mean()),
            "none (<5%)": float(np.mean(fr < 0.05)),
            "partial (5-50%)": float(np.mean((fr >= 0.05) & (fr < 0.5))),
            "heavy (>=50%)": float(np.mean(fr >= 0.5)),
            "quartiles": [float(q) for q in np.quantile(fr, [0.25, 0.5, 0.75])],
            "best_peer_mean": float(best.mean()),
            "drones with a heavy peer": float(heavy.any(1).mean()),
            "drones with a heavy and a light peer": float((heavy.any(1) & ~heavy.all(1))
                                                          .mean()),
        },
    }
