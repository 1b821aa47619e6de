"""Run every benchmark: ``python -m benchmarks [--quick]``.

Each figure is measured in this run, on this machine (described in the output), and
written to benchmarks/results.json; the Markdown summary goes to benchmarks/results.md
(``--only models,env`` writes results-models-env.json/.md instead).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import time
from pathlib import Path

from benchmarks import bench_env, bench_models, bench_outcomes, bench_sim
from benchmarks.machine import describe, pin_to_one_core

HERE = Path(__file__).parent
# outcomes (tables and RL speed) is not in the default run: its first run builds a table
# (about 12 minutes on 2 cores); `--only outcomes`.
BENCHES = {"sim": (bench_sim, True), "models": (bench_models, False), "env": (bench_env, False),
           "outcomes": (bench_outcomes, False)}


@contextlib.contextmanager
def _affinity(one_core: bool):
    before = os.sched_getaffinity(0)
    if one_core:
        pin_to_one_core()
    try:
        yield
    finally:
        os.sched_setaffinity(0, before)


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")
    ap.add_argument("--out", default=str(HERE), help="folder for results.json / results.md")
    ap.add_argument("--only", default="sim,models,env",
                    help="comma-separated benchmarks to run (default: sim,models,env)")
    args = ap.parse_args()
    chosen = args.only.split(",")
    unknown = sorted(set(chosen) - set(BENCHES))
    if unknown:
        ap.error(f"unknown benchmark(s) {unknown}; known: {sorted(BENCHES)}")
    t0 = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    results = {"when": t0, "machine": describe(),
               "command": "python -m benchmarks" + (" --quick" if args.quick else "")
               + (f" --only {args.only}" if args.only != "sim,models,env" else "")}
    for name in chosen:
        module, one_core = BENCHES[name]
        # The simulator is measured on one core (its target is per core); MAIN and the
        # environment on the whole machine (their targets are "on 2 cores").
        with _affinity(one_core):
            results[name] = module.run(quick=args.quick)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # A partial run (--only) writes beside the full results instead of over them.
    stem = "results" if args.only == "sim,models,env" else "results-" + "-".join(chosen)
    (out / f"{stem}.json").write_text(json.dumps(results, indent=2) + "\n")
    m = results["machine"]
    md = [
        f"# Benchmark results ({t0})",
        "",
        f"Command: `{results['command']}`; machine: {m['cpu']}, {m['cores']} cores, "
        f"Python {m['python']}, numpy {m['numpy']}, trimesh {m['trimesh']}, "
        f"embreex {m['embreex']}. The simulator runs pinned to one core; MAIN and the "
        f"environment use every core.",
        "",
        "| benchmark | figure |",
        "|---|---|",
    ]
    for name in chosen:
        md += BENCHES[name][0].summary(results[name])
    md.append("")
    (out / f"{stem}.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
