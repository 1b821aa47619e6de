"""Threads: live MAIN stepping alone and with a second process on the same cores.

``python -m benchmarks.bench_threads [--steps 11]`` runs the same live steps of the
default environment (demo dataset, shipped MAIN, seeded random requests, a fresh process
so every cache is cold) under three settings, first one process alone, then two at once:

- ``torch default``: the project's default switched off by a thread variable the user
  set (``MKL_NUM_THREADS`` = the cores, which is also MKL's own default): libgomp's idle
  threads spin 300,000 times before they sleep;
- ``main-env default``: no variable set, so the package's default applies at import
  (``main_env/threads.py``: ``GOMP_SPINCOUNT=5000``);
- ``OMP_WAIT_POLICY=PASSIVE``: idle threads sleep at once;
- ``MAIN_ENV_THREADS=1``: one thread per process.

Each figure is the wall time of the steps alone (environment built and reset first); a
process alone runs three times and the median is kept, and every ratio is taken within
the run. Writes ``results-threads.json`` / ``.md`` here.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from benchmarks.machine import describe

HERE = Path(__file__).parent

_CHILD = """
import time, numpy as np, main_env
from main_env import swarm_perception_v0 as sp
env = sp.parallel_env()
env.reset(seed=0)
rng = np.random.default_rng(0)
t0 = time.perf_counter()
for _ in range({steps}):
    if not env.agents:
        env.reset()
    env.step({{a: rng.integers(0, 2, 5) for a in env.agents}})
print(time.perf_counter() - t0)
"""

SETTINGS = {
    "torch default": {"MKL_NUM_THREADS": str(os.cpu_count())},
    "main-env default": {},
    "OMP_WAIT_POLICY=PASSIVE": {"OMP_WAIT_POLICY": "PASSIVE"},
    "MAIN_ENV_THREADS=1": {"MAIN_ENV_THREADS": "1"},
}


def _env(extra: dict) -> dict:
    from main_env.threads import APPLIED_VARIABLE, THREAD_VARIABLES, THREADS_VARIABLE

    drop = (*THREAD_VARIABLES, THREADS_VARIABLE, APPLIED_VARIABLE)
    env = {k: v for k, v in os.environ.items() if k not in drop}
    env.update(extra)
    return env


def _run(extra: dict, copies: int, steps: int) -> list[float]:
    """Seconds of ``steps`` live steps in each of ``copies`` processes started at once."""
    code = _CHILD.format(steps=steps)
    procs = [subprocess.Popen([sys.executable, "-c", code], env=_env(extra),
                              stdout=subprocess.PIPE, text=True) for _ in range(copies)]
    out = []
    for p in procs:
        stdout, _ = p.communicate()
        if p.returncode != 0:
            raise RuntimeError(f"a benchmark process failed (exit {p.returncode})")
        out.append(float(stdout.strip().splitlines()[-1]))
    return out


def run(steps: int = 11, repeats: int = 3) -> dict:
    """Per setting: each process alone (``repeats`` times, the median kept) and two at
    once."""
    rows = {}
    for name, extra in SETTINGS.items():
        alone = sorted(_run(extra, 1, steps)[0] for _ in range(repeats))
        pair = _run(extra, 2, steps)
        rows[name] = {"alone_runs_s": alone, "alone_s": alone[len(alone) // 2],
                      "two_at_once_s": pair}
    base = rows["torch default"]["alone_s"]
    for r in rows.values():
        r["alone_vs_torch_default"] = r["alone_s"] / base
        r["two_vs_alone"] = max(r["two_at_once_s"]) / r["alone_s"]
        r["two_vs_torch_default_alone"] = max(r["two_at_once_s"]) / base
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_threads",
                                 description=__doc__)
    ap.add_argument("--steps", type=int, default=11, help="live steps per process")
    args = ap.parse_args()
    when = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    rows = run(args.steps)
    cmd = "python -m benchmarks.bench_threads" + (
        f" --steps {args.steps}" if args.steps != 11 else "")
    m = describe()
    (HERE / "results-threads.json").write_text(json.dumps(
        {"when": when, "machine": m, "command": cmd, "steps": args.steps, "rows": rows},
        indent=2) + "\n")
    md = [f"# Threads ({when})", "",
          f"Command: `{cmd}`; machine: {m['cpu']}, {m['cores']} cores. {args.steps} live "
          f"steps of the default environment per process, cold caches.", "",
          "| setting | one alone (median of 3) | two at once (each) | alone / torch default "
          "alone | two at once / torch default alone |", "|---|---|---|---|---|"]
    for name, r in rows.items():
        two = " and ".join(f"{s:.1f} s" for s in r["two_at_once_s"])
        md.append(f"| {name} | {r['alone_s']:.1f} s | {two} | "
                  f"{r['alone_vs_torch_default']:.2f}x | "
                  f"{r['two_vs_torch_default_alone']:.2f}x |")
    md.append("")
    (HERE / "results-threads.md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
