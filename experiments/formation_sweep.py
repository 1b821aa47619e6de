"""Which swarm formation makes peers complement each other: the coverage statistic
(``main-env dataset coverage``) over a fixed list of formation families.

Usage: python experiments/formation_sweep.py [--data ~/.cache/main-env/sweep]
                                            [--out experiments/results/formation-sweep]

Every variant records the test split of swarm-city-v1's layout (2 unseen cities, 4
episodes of 64 steps) at each of ``--seeds``, with only the swarm's flight changed, and
measures, per degraded drone-step (4 rectangles of side 0.3-0.6 per drone, every 2nd
step), the best single peer's and the union's share of the rectangle's cells. The list
is fixed before it runs; nothing is tuned on its results. Recordings are kept under
``--data`` (resumable), so a rerun measures again without rendering. Writes OUT.json and
OUT.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

from main_env.data.correspond import correspond, overlap_fraction
from main_env.data.coverage import rectangle_coverage, summary
from main_env.data.generate import generate, preset_config
from main_env.data.store import Dataset
from main_env.files import atomic_write_bytes, atomic_write_json
from main_env.sim.swarm import SwarmConfig, grid_slots

#: The targets a complementing swarm must meet (points, percent, share of steps).
TARGETS = {"gain_mean": 10.0, "gain_large_share": 0.20, "union_median": 85.0}

NADIR = (85.0, 90.0)
OBLIQUE = (50.0, 60.0)
ALT = (35.0, 35.0)  # a nadir footprint of 70 m x 70 m with the 90-degree camera


def _grid(**kw) -> SwarmConfig:
    base = {"formation": "grid", "altitude": ALT, "speed": 5.0}
    return SwarmConfig(**{**base, **kw})


#: (name, what it is, its swarm). Spacing as a share of the 70 m nadir footprint: 20 m
#: 0.29 (71 % side overlap), 28 m 0.4 (60 %), 35 m 0.5 (50 %), 42 m 0.6 (40 %).
VARIANTS = [
    ("cluster", "swarm-city-v1's flight (disc of 10 m, free yaw)", SwarmConfig()),
    ("grid-nadir-20", "2x3 grid, 20 m, nadir", _grid(spacing=20.0, pitch_deg=NADIR)),
    ("grid-nadir-28", "2x3 grid, 28 m, nadir", _grid(spacing=28.0, pitch_deg=NADIR)),
    ("grid-nadir-35", "2x3 grid, 35 m, nadir", _grid(spacing=35.0, pitch_deg=NADIR)),
    ("grid-nadir-42", "2x3 grid, 42 m, nadir", _grid(spacing=42.0, pitch_deg=NADIR)),
    ("grid-oblique-20", "2x3 grid, 20 m, forward oblique 50-60 deg",
     _grid(spacing=20.0, pitch_deg=OBLIQUE)),
    ("grid-outward-20", "2x3 grid, 20 m, obliques yawed outward",
     _grid(spacing=20.0, pitch_deg=OBLIQUE, looks="outward")),
    ("grid-outward-35", "2x3 grid, 35 m, obliques yawed outward",
     _grid(spacing=35.0, pitch_deg=OBLIQUE, looks="outward")),
    ("grid-cross-20", "2x3 grid, 20 m, Maltese-cross obliques",
     _grid(spacing=20.0, pitch_deg=OBLIQUE, looks="cross")),
    ("grid-cross-35", "2x3 grid, 35 m, Maltese-cross obliques",
     _grid(spacing=35.0, pitch_deg=OBLIQUE, looks="cross")),
    ("grid9-nadir-35", "3x3 grid of nine drones, 35 m, nadir",
     _grid(spacing=35.0, pitch_deg=NADIR, num_drones=9, grid_shape=(3, 3))),
    # The second round, after the first found the roofs (6-26 m) shrink a 35 m flight's
    # footprint far below 70 m: the top of the swarm's altitudes, and nine drones.
    ("grid-nadir45-28", "2x3 grid, 28 m, nadir, at 45 m",
     _grid(spacing=28.0, pitch_deg=NADIR, altitude=(45.0, 45.0))),
    ("grid-nadir45-35", "2x3 grid, 35 m, nadir, at 45 m",
     _grid(spacing=35.0, pitch_deg=NADIR, altitude=(45.0, 45.0))),
    ("grid-oblique-28", "2x3 grid, 28 m, forward oblique 50-60 deg",
     _grid(spacing=28.0, pitch_deg=OBLIQUE)),
    ("grid9-nadir-20", "3x3 grid of nine drones, 20 m, nadir",
     _grid(spacing=20.0, pitch_deg=NADIR, num_drones=9, grid_shape=(3, 3))),
    ("grid9-nadir-28", "3x3 grid of nine drones, 28 m, nadir",
     _grid(spacing=28.0, pitch_deg=NADIR, num_drones=9, grid_shape=(3, 3))),
    # The third round: the second's best six-drone families (nadir and forward oblique at
    # the top altitude) and nine drones there, none yet meeting the 20 % share.
    ("grid-oblique45-35", "2x3 grid, 35 m, forward oblique 50-60 deg, at 45 m",
     _grid(spacing=35.0, pitch_deg=OBLIQUE, altitude=(45.0, 45.0))),
    ("grid-cross45-28", "2x3 grid, 28 m, Maltese-cross obliques, at 45 m",
     _grid(spacing=28.0, pitch_deg=OBLIQUE, looks="cross", altitude=(45.0, 45.0))),
    ("grid9-nadir45-28", "3x3 grid of nine drones, 28 m, nadir, at 45 m",
     _grid(spacing=28.0, pitch_deg=NADIR, num_drones=9, grid_shape=(3, 3),
           altitude=(45.0, 45.0))),
    ("grid9-nadir45-35", "3x3 grid of nine drones, 35 m, nadir, at 45 m",
     _grid(spacing=35.0, pitch_deg=NADIR, num_drones=9, grid_shape=(3, 3),
           altitude=(45.0, 45.0))),
]


def neighbour_overlap(ds: Dataset, swarm: SwarmConfig, every: int = 8) -> list[float]:
    """Each lattice neighbour's (two drones ``spacing`` apart) share of a drone's view
    that it sees too (true cell correspondences), every ``every``-th step; none for a
    cluster."""
    if swarm.formation != "grid":
        return []
    slots = grid_slots(swarm)
    d = np.linalg.norm(slots[:, None] - slots[None], axis=-1)
    pairs = np.argwhere(np.isclose(d, swarm.spacing))
    return [overlap_fraction(c, c.size) for ep in ds.episodes
            for t in range(0, ep.num_steps, every)
            for c in (correspond(ep, (t, a), (t, b)) for a, b in pairs)]


def measure(swarm: SwarmConfig, data: Path, seed: int, workers: int) -> tuple[dict, list]:
    cfg = dataclasses.replace(preset_config("swarm-city-v1"), preset="formation-sweep",
                              episodes=(0, 0, 4), cities=(0, 0, 2), swarm=swarm)
    ds = Dataset(generate(data, cfg, seed=seed, workers=workers, progress=False))
    return (rectangle_coverage(ds, "test", rects=4, every=2, seed=seed),
            neighbour_overlap(ds, swarm))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(Path.home() / ".cache/main-env/sweep"))
    ap.add_argument("--out", default="experiments/results/formation-sweep")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--only", nargs="*", default=None, help="variant names to run")
    args = ap.parse_args()

    rows = []
    for name, what, swarm in VARIANTS:
        if args.only and name not in args.only:
            continue
        got = [measure(swarm, Path(args.data) / f"{name}-seed{s}", s, args.workers)
               for s in args.seeds]
        parts, overlap = [g[0] for g in got], [v for g in got for v in g[1]]
        cov = {k: np.concatenate([p[k] + (1000 * i if k == "situation" else 0)
                                  for i, p in enumerate(parts)]) for k in parts[0]}
        row = {"variant": name, "swarm": what, **summary(cov),
               "neighbour_overlap": float(100 * np.mean(overlap)) if overlap else None}
        row["meets"] = (row["gain_mean"] >= TARGETS["gain_mean"]
                        and row["gain_large_share"] >= TARGETS["gain_large_share"]
                        and row["union_median"] >= TARGETS["union_median"])
        rows.append(row)
        print(f"{name:>16}: best {row['best_median']:.0f} % (median), union "
              f"{row['union_median']:.0f} %, gain {row['gain_mean']:.1f} points (mean), "
              f"{100 * row['gain_large_share']:.0f} % of steps >= 20, meets: {row['meets']}",
              flush=True)
    out = Path(args.out)
    command = " ".join(["python experiments/formation_sweep.py", *sys.argv[1:]])
    doc = {"command": command, "seeds": args.seeds,
           "split": "test (swarm-city-v1's layout: 2 cities, 4 episodes of 64 steps per "
                    "seed)",
           "rectangles": "4 per drone and episode, sides 0.3-0.6, every 2nd step",
           "targets": TARGETS, "rows": rows}
    atomic_write_json(out.with_suffix(".json"), doc)
    lines = ["# Formation sweep: do peers complement each other?", "",
             f"`{command}`", "",
             f"Test split of swarm-city-v1's layout, seeds {args.seeds}; per degraded "
             "drone-step the best single peer's and all peers' share of a dirty "
             "rectangle's cells (true correspondences).", "",
             "| variant | swarm | neighbours' overlap (mean %) | situations | best (median %) "
             "| union (median %) | union - best (mean) | steps >= 20 | meets |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ov = "-" if r["neighbour_overlap"] is None else f"{r['neighbour_overlap']:.0f}"
        lines.append(f"| {r['variant']} | {r['swarm']} | {ov} | {r['situations']} | "
                     f"{r['best_median']:.0f} | {r['union_median']:.0f} | "
                     f"{r['gain_mean']:.1f} | {100 * r['gain_large_share']:.0f} % | "
                     f"{'yes' if r['meets'] else 'no'} |")
    lines += ["", f"Targets: union - best >= {TARGETS['gain_mean']:g} points (mean), >= "
              f"{100 * TARGETS['gain_large_share']:.0f} % of degraded drone-steps gaining "
              f">= 20 points, union >= {TARGETS['union_median']:g} % (median)."]
    meets = [r["variant"] for r in rows if r["meets"]]
    six = [r for r in rows if "grid9" not in r["variant"]]
    top = max(six, key=lambda r: r["gain_large_share"]) if six else None
    lines += ["", (f"{len(meets)} of {len(rows)} variants meet every target"
                   + (f" ({', '.join(meets)})" if meets else "") + "."
                   + (f" Of the six-drone ones, {top['variant']} gains 20 points or more on "
                      f"the most degraded drone-steps ({100 * top['gain_large_share']:.0f} %)."
                      if top else "")
                   + " A neighbour's overlap is the share of a drone's view (cells) that a "
                     "drone one lattice step away also sees.")]
    atomic_write_bytes(out.with_suffix(".md"), ("\n".join(lines) + "\n").encode())


if __name__ == "__main__":
    main()
