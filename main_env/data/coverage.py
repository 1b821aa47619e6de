"""How much of a dirty lens's rectangle a drone's peers see: the best single peer and all
of them together, from ground-truth correspondences.

Whom to ask is a pick-one problem where one peer already sees nearly all of a rectangle,
and a set-cover problem where peers see different parts of it. This module measures
which a recording is. A *situation* is one (episode, drone, rectangle): each drone of
each episode gets ``rects`` rectangles drawn as the environment draws dirt
(``data/degrade.py sample_rect``, sides ``size`` of the image's), held for the whole
episode as dirt on a lens is. At every ``every``-th step the rectangle's feature cells
(their centre pixels, as ``World.coverage`` reads them) are covered by a peer where the
peer's view at the same step holds a true correspondence of the cell
(``data/correspond.py``; not ``NO_MATCH``): occlusion by buildings and the view's edges
both remove cells.

Per degraded drone-step it records the best single peer's share of the cells and the
union's; ``summary`` gives their means and medians, the union's gain over the best
single peer and how often that gain reaches 20 points (``main-env dataset coverage``).
"""

from __future__ import annotations

import numpy as np

from main_env.data.correspond import cell_centres, covered_cells, episode_motion
from main_env.data.degrade import DegradationConfig, sample_rect
from main_env.data.store import Dataset
from main_env.errors import ConfigError

#: A step's union gain over the best single peer that counts as large (in points).
LARGE_GAIN = 20.0


def rectangle_coverage(ds: Dataset, split: str = "test", size: tuple = (0.3, 0.6),
                       rects: int = 4, every: int = 1, stride: int = 4,
                       seed: int = 0) -> dict[str, np.ndarray]:
    """Per degraded drone-step of ``split``'s episodes: arrays ``best`` and ``union``
    (shares of the rectangle's cells, 0..1), ``situation`` (an id per (episode, drone,
    rectangle)), ``episode``, ``drone`` and ``t``. Rectangles are drawn from ``seed``,
    the same for every recording of the same layout."""
    episodes = [e for e in ds.episodes if e.split == split]
    if not episodes:
        have = sorted({e.split for e in ds.episodes})
        raise ConfigError(f"the dataset at {ds.root} has no {split!r} episodes; it has "
                          f"{have}")
    if not isinstance(rects, int) or rects < 1 or not isinstance(every, int) or every < 1:
        raise ConfigError(f"rects and every must be positive integers, got {rects!r} and "
                          f"{every!r}")
    deg = DegradationConfig(size=tuple(size))
    h, w = ds.height, ds.width
    if h % stride or w % stride:
        raise ConfigError(f"images of {h}x{w} px do not divide into {stride}-px cells")
    out = {k: [] for k in ("best", "union", "situation", "episode", "drone", "t")}
    situation = 0
    for ei, ep in enumerate(episodes):
        n = ep.num_drones
        rng = np.random.default_rng([seed, ei])
        cells = [[cell_centres(sample_rect(rng, h, w, deg).mask(h, w), stride)
                  for _ in range(rects)] for _ in range(n)]
        for t in range(0, ep.num_steps, every):
            frames = [ep.frame(t, d) for d in range(n)]
            motion = episode_motion(ep, t, t)
            for a in range(n):
                covered = np.stack([covered_cells(frames[a], frames[b], motion, stride)
                                    for b in range(n) if b != a])  # (N-1, Hs, Ws)
                for r, mask in enumerate(cells[a]):
                    seen = covered[:, mask]  # (N-1, cells of the rectangle)
                    out["best"].append(float(seen.mean(1).max()))
                    out["union"].append(float(seen.any(0).mean()))
                    out["situation"].append(situation + a * rects + r)
                    out["episode"].append(ei)
                    out["drone"].append(a)
                    out["t"].append(t)
        situation += n * rects
    return {k: np.asarray(v) for k, v in out.items()}


def summary(cov: dict[str, np.ndarray]) -> dict:
    """The statistic's figures (shares in percent, gains in points): drone-steps and
    situations, the best single peer's and the union's mean and median, the union's gain
    over the best single peer (mean, median) and the share of drone-steps it is at least
    ``LARGE_GAIN`` points."""
    best, union = 100 * cov["best"], 100 * cov["union"]
    gain = union - best
    return {"drone_steps": int(len(best)), "situations": int(len(np.unique(cov["situation"]))),
            "best_mean": float(best.mean()), "best_median": float(np.median(best)),
            "union_mean": float(union.mean()), "union_median": float(np.median(union)),
            "gain_mean": float(gain.mean()), "gain_median": float(np.median(gain)),
            "gain_large_share": float(np.mean(gain >= LARGE_GAIN))}
