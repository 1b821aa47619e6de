"""Pictures and summaries of a recorded dataset (``main-env dataset view`` and ``info``)."""

from __future__ import annotations

import cv2
import numpy as np

from main_env.data.correspond import correspond, no_match, overlap_fraction
from main_env.data.schema import CLASS_COLORS, CLASS_NAMES, NUM_CLASSES, colorize
from main_env.data.store import Dataset, Episode

FONT = cv2.FONT_HERSHEY_SIMPLEX
BG = (24, 24, 24)
TEXT = (235, 235, 235)
DIM = (150, 150, 150)
RED = (255, 90, 90)
MAX_DEPTH = 120.0


def put_text(img: np.ndarray, s: str, xy: tuple[int, int], scale: float = 0.45,
             color: tuple[int, int, int] = TEXT) -> None:
    cv2.putText(img, s, xy, FONT, scale, color, 1, cv2.LINE_AA)


def bar(width: int, text: str = "", height: int = 22, scale: float = 0.45,
        color: tuple[int, int, int] = TEXT) -> np.ndarray:
    """A dark strip with one line of text: captions go here, never onto an image."""
    out = np.full((height, width, 3), BG, np.uint8)
    if text:
        put_text(out, text, (6, height - 7), scale, color)
    return out


def class_legend(width: int, extra: tuple[str, tuple[int, int, int]] | None = None
                 ) -> np.ndarray:
    """Colour swatch and name of every class (and an optional coloured note), wrapped onto
    as many rows as ``width`` needs."""
    items = [(tuple(int(c) for c in CLASS_COLORS[cid]), CLASS_NAMES[cid], TEXT)
             for cid in range(1, NUM_CLASSES)]
    if extra:
        items.append((None, *extra))
    rows, x = [[]], 6
    for colour, name, ink in items:
        w = (16 if colour else 0) + cv2.getTextSize(name, FONT, 0.42, 1)[0][0] + 14
        if x + w > width and rows[-1]:
            rows.append([])
            x = 6
        rows[-1].append((x, colour, name, ink))
        x += w
    out = np.full((22 * len(rows) + 4, width, 3), BG, np.uint8)
    for r, row in enumerate(rows):
        y = 22 * r
        for x, colour, name, ink in row:
            if colour:
                cv2.rectangle(out, (x, y + 7), (x + 12, y + 19), colour, -1)
                cv2.rectangle(out, (x, y + 7), (x + 12, y + 19), DIM, 1)
                x += 16
            put_text(out, name, (x, y + 18), 0.42, ink)
    return out


def depth_picture(depth: np.ndarray, max_depth: float = MAX_DEPTH) -> np.ndarray:
    """float32 (H, W) metres -> uint8 (H, W, 3) colour map (near bright, sky black)."""
    d = np.where(np.isfinite(depth), depth, max_depth)
    scaled = (255 * (1 - np.clip(d / max_depth, 0, 1))).astype(np.uint8)
    pic = cv2.applyColorMap(scaled, cv2.COLORMAP_INFERNO)[..., ::-1]
    pic[~np.isfinite(depth)] = 0
    return pic


def depth_scale(width: int, max_depth: float = MAX_DEPTH) -> np.ndarray:
    """The depth colour map as a bar with metre ticks (black: no surface, the sky)."""
    out = bar(width, height=40)
    x0, x1 = 60, width - 70
    ramp = np.linspace(0, max_depth, x1 - x0, dtype=np.float32)[None].repeat(10, 0)
    out[6:16, x0:x1] = depth_picture(ramp, max_depth)
    put_text(out, "depth", (6, 15), 0.42)
    for m in np.linspace(0, max_depth, 5):
        x = x0 + int(round(m / max_depth * (x1 - x0 - 1)))
        cv2.line(out, (x, 16), (x, 20), DIM, 1)
        put_text(out, f"{m:.0f} m", (max(x - 12, 0), 34), 0.38, DIM)
    cv2.rectangle(out, (x1 + 12, 6), (x1 + 22, 16), (0, 0, 0), -1)
    cv2.rectangle(out, (x1 + 12, 6), (x1 + 22, 16), DIM, 1)
    put_text(out, "sky", (x1 + 26, 15), 0.38, DIM)
    return out


def correspondence_picture(episode: Episode, t: int, a: int, b: int, stride: int = 4,
                           every: int = 8, scale: int = 2) -> np.ndarray:
    """Views a and b apart, with a line from each ``every``-th matched cell of a to the
    cell of b it sees (exact ground truth), under a caption that says so."""
    fa, fb = episode.frame(t, a), episode.frame(t, b)
    corr = correspond(episode, (t, a), (t, b), stride)
    h, w = fa.rgb.shape[:2]
    ws = w // stride
    nm = no_match(h // stride, ws)
    gap = 24
    H, W = h * scale, w * scale
    canvas = np.full((H, 2 * W + gap, 3), BG, np.uint8)
    for k, rgb in enumerate((fa.rgb, fb.rgb)):
        canvas[:, k * (W + gap):k * (W + gap) + W] = cv2.resize(
            rgb, (W, H), interpolation=cv2.INTER_NEAREST)
    ys, xs = np.nonzero(corr != nm)
    keep = (ys % every == 0) & (xs % every == 0)
    rng = np.random.default_rng(0)
    c = stride * scale
    for y, x in zip(ys[keep], xs[keep], strict=True):
        by, bx = divmod(int(corr[y, x]), ws)
        p0 = (int(x * c + c // 2), int(y * c + c // 2))
        p1 = (int(bx * c + c // 2 + W + gap), int(by * c + c // 2))
        color = tuple(int(v) for v in rng.integers(90, 256, 3))
        cv2.line(canvas, p0, p1, color, 1, cv2.LINE_AA)
        for p in (p0, p1):
            cv2.circle(canvas, p, 2, color, -1, cv2.LINE_AA)
    frac = overlap_fraction(corr, nm)
    width = canvas.shape[1]
    head = [bar(width, f"ground-truth correspondences at t={t}: drone {a} (left) -> "
                       f"drone {b} (right)", scale=0.42),
            bar(width, f"{100 * frac:.0f} % of cells matched; a line per {every}th cell",
                scale=0.42, color=DIM)]
    return np.concatenate([*head, canvas], axis=0)


def timestep_picture(episode: Episode, t: int, scale: int = 2,
                     drones: int | None = None) -> np.ndarray:
    """uint8 RGB picture of one timestep: per drone (the first ``drones``, default all) a
    row of camera | semantic labels | depth, captions in strips beside the images, a
    class legend and a depth scale, then the correspondences of the pair of distinct
    drones that overlaps most."""
    arr = episode.timestep(t)
    h, w = arr["rgb"].shape[1:3]
    H, W = h * scale, w * scale
    side = 70
    n = episode.num_drones if drones is None else min(drones, episode.num_drones)

    def up(img):
        return cv2.resize(img, (W, H), interpolation=cv2.INTER_NEAREST)

    width = side + 3 * W + 2 * 4
    heads = bar(width)
    for k, name in enumerate(("camera", "semantic labels", "depth")):
        put_text(heads, name, (side + k * (W + 4) + 6, 15))
    rows = [bar(width, f"{episode.name}, t={t}", height=26, scale=0.5), heads]
    for d in range(n):
        row = np.full((H + 4, width, 3), BG, np.uint8)
        put_text(row, f"drone {d}", (6, H // 2 + 5))
        for k, img in enumerate((arr["rgb"][d], colorize(arr["semantic"][d]),
                                 depth_picture(arr["depth"][d]))):
            x = side + k * (W + 4)
            row[:H, x:x + W] = up(img)
        rows.append(row)
    rows += [class_legend(width), depth_scale(width)]
    best, best_frac = (0, 1), -1.0
    for a in range(episode.num_drones):
        for b in range(episode.num_drones):
            if a != b:
                c = correspond(episode, (t, a), (t, b))
                f = overlap_fraction(c, c.size)
                if f > best_frac:
                    best, best_frac = (a, b), f
    corr = correspondence_picture(episode, t, *best, scale=scale)
    canvas = np.full((corr.shape[0], max(width, side + corr.shape[1]), 3), BG, np.uint8)
    canvas[:, side:side + corr.shape[1]] = corr
    corr = canvas[:, :width]
    rows += [bar(width, height=8), corr]
    return np.concatenate(rows, axis=0)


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
