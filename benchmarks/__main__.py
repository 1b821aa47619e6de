"""Run every benchmark: ``python -m benchmarks [--quick]``.

Each figure is measured in this run, on this machine (described in the output), and
written to benchmarks/results.json; the Markdown summary goes to benchmarks/results.md.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from benchmarks import bench_sim
from benchmarks.machine import describe, pin_to_one_core

HERE = Path(__file__).parent


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")
    ap.add_argument("--out", default=str(HERE), help="folder for results.json / results.md")
    args = ap.parse_args()
    core = pin_to_one_core()
    t0 = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    results = {"when": t0, "machine": describe(), "pinned_core": core,
               "command": "python -m benchmarks" + (" --quick" if args.quick else ""),
               "sim": bench_sim.run(quick=args.quick)}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    s = results["sim"]
    m = results["machine"]
    md = [
        f"# Benchmark results ({t0})",
        "",
        f"Command: `{results['command']}`; machine: {m['cpu']}, {m['cores']} cores "
        f"(pinned to core {core}), Python {m['python']}, numpy {m['numpy']}, "
        f"trimesh {m['trimesh']}, embreex {m['embreex']}.",
        "",
        "| benchmark | figure |",
        "|---|---|",
        f"| render + ground truth, 128x128, one core | "
        f"{s['render']['drone_frames_per_s']:.1f} drone-frames/s "
        f"({s['render']['triangles']} triangles) |",
        f"| record (render + compress + atomic write), one core | "
        f"{s['record']['drone_frames_per_s']:.1f} drone-frames/s, "
        f"{s['record']['shard_bytes_per_frame'] / 1e3:.1f} kB/frame |",
        f"| swarm-city-v1 generation estimate, 2 workers | "
        f"{s['record']['preset_minutes_on_2_cores_estimate']:.1f} min for "
        f"{s['record']['preset_drone_frames']} drone-frames |",
        f"| correspondences (pixel + cell), one pair | {s['correspond']['ms_per_pair']:.2f} ms |",
        "",
    ]
    (out / "results.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
