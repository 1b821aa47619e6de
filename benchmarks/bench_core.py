"""Two checkouts of main-env side by side, and live stepping at the decoder's pace.

    python -m benchmarks.bench_core --baseline DIR [--rounds 3] [--only PATHS]

Each path is measured in a fresh process per checkout (this one, and the one at DIR,
e.g. a ``git worktree`` of an older commit), the two alternating round by round so that
a noisy spell of the machine falls on both; the table reports each checkout's median
round and their ratio. The demo preset's test split, the shipped MAIN, random requests:

- ``parallel-table``: the ParallelEnv on an outcome table (pool 1), after a first pass;
- ``batched16-table``, ``batched64-table``: ``BatchedSwarm`` at 16 and 64 copies on it;
- ``cold-pose``: a fresh registered ParallelEnv (``alignment="pose"``), live MAIN, its
  first pass (every frame encoded, every job decoded);
- ``live16-seen``: ``BatchedSwarm`` at 16 copies, registered, live MAIN, on frames already
  seen (a warm-up pass over the test split's steps first), then fresh random requests:
  what reinforcement learning over the recording meets after its first pass.

The live paths are also profiled (``--profile``: cProfile's top functions of this
checkout's run). Writes benchmarks/results-core.json and .md.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
PATHS = ("parallel-table", "batched16-table", "batched64-table", "cold-pose", "live16-seen")

# The worker runs in the checkout under test (its main_env first on sys.path); it uses
# only the public API both checkouts share.
WORKER = r'''
import json, sys, time
sys.path.insert(0, sys.argv[1])
import numpy as np
from main_env import swarm_perception_v0 as sp
from main_env.env.batched import BatchedSwarm
path, data, table, seconds = sys.argv[2], sys.argv[3], sys.argv[4], float(sys.argv[5])
cfg = {"data": data, "split": "test"}
tab = {**cfg, "degradation_pool": 1, "outcomes": table, "strict_outcomes": True}
pose = {**cfg, "alignment": "pose", "pose_noise": (0.2, 0.2), "cache_mb": 4096}

def parallel(env, steps, seed=0):
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    done = 0
    t0 = time.perf_counter()
    while done < steps:
        if not env.agents:
            env.reset()
        env.step({a: rng.integers(0, 2, env.n - 1) for a in env.agents})
        done += 1
    return done * env.n / (time.perf_counter() - t0)

def batched(venv, seconds, seed=0):
    rng = np.random.default_rng(seed)
    n, c = venv.n, venv.copies
    steps = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        venv.step(rng.integers(0, 2, (c, n, n - 1)))
        steps += 1
    return steps * c * n / (time.perf_counter() - t0)

if path == "parallel-table":
    env = sp.parallel_env(**tab)
    parallel(env, 200)
    rate = parallel(env, 1000, seed=1)
elif path.startswith("batched"):
    copies = int(path[len("batched"):].split("-")[0])
    venv = BatchedSwarm(copies, seed=0, **tab)
    venv.reset()
    batched(venv, 2.0)
    rate = batched(venv, seconds, seed=1)
elif path == "cold-pose":
    env = sp.parallel_env(**pose)
    rate = parallel(env, 60)
elif path == "live16-seen":
    venv = BatchedSwarm(16, seed=0, **pose)
    venv.reset()
    # a warm-up asking nobody (frames encoded, the drones' own outputs decoded), twice as
    # long as the measurement, whose fresh requests then mostly meet frames seen
    n, t0 = venv.n, time.perf_counter()
    while time.perf_counter() - t0 < 2 * seconds:
        venv.step(np.zeros((16, n, n - 1), np.int64))
    rate = batched(venv, seconds, seed=1)
import main_env
print(json.dumps({"path": path, "agent_steps_per_s": rate, "module": main_env.__file__}))
'''


def _run(checkout: Path, path: str, data: str, table: str, seconds: float,
         profile: Path | None = None) -> float:
    cmd = [sys.executable, "-c", WORKER, str(checkout), path, data, table, str(seconds)]
    if profile is not None:  # cProfile runs a file, not -c
        script = profile.with_suffix(".worker.py")
        script.write_text(WORKER)
        cmd = [sys.executable, "-m", "cProfile", "-o", str(profile), str(script),
               str(checkout), path, data, table, str(seconds)]
    out = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ},
                         cwd=str(checkout))
    if out.returncode != 0:
        raise SystemExit(f"{checkout} {path} failed:\n{out.stderr[-3000:]}")
    got = json.loads(out.stdout.strip().splitlines()[-1])
    if not Path(got["module"]).resolve().is_relative_to(checkout.resolve()):
        raise SystemExit(f"the worker for {checkout} imported {got['module']}")
    return got["agent_steps_per_s"]


def _top(profile: Path, count: int = 25) -> list[str]:
    import io
    import pstats

    buf = io.StringIO()
    pstats.Stats(str(profile), stream=buf).sort_stats("cumulative").print_stats(count)
    return [line for line in buf.getvalue().splitlines() if line.strip()][:count + 8]


def main() -> None:
    import numpy as np

    from benchmarks.bench_outcomes import _table
    from benchmarks.machine import describe
    from main_env.data.generate import ensure_preset
    from main_env.files import atomic_write_bytes, atomic_write_json

    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_core", description=__doc__)
    ap.add_argument("--baseline", required=True, help="another checkout's root folder")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=20.0, help="per batched round")
    ap.add_argument("--only", default=",".join(PATHS))
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--out", default=str(HERE / "results-core"))
    args = ap.parse_args()
    paths = args.only.split(",")
    bad = sorted(set(paths) - set(PATHS))
    if bad:
        ap.error(f"unknown paths {bad}; known: {list(PATHS)}")
    here, base = HERE.parent, Path(args.baseline).resolve()
    if not (base / "main_env").is_dir():
        ap.error(f"--baseline {base} holds no main_env/")
    data = str(ensure_preset("demo"))
    table = str(_table(data, 1)[0])
    rows = {}
    for path in paths:
        got = {"this": [], "baseline": []}
        for _ in range(args.rounds):
            got["this"].append(_run(here, path, data, table, args.seconds))
            got["baseline"].append(_run(base, path, data, table, args.seconds))
        med = {k: float(np.median(v)) for k, v in got.items()}
        rows[path] = {"rounds": got, "median": med, "ratio": med["this"] / med["baseline"]}
        print(f"{path}: {med['this']:.1f} vs {med['baseline']:.1f} agent-steps/s "
              f"({rows[path]['ratio']:.3f}x)", flush=True)
    doc = {"what": "agent-steps/s of this checkout and a baseline checkout, each path in "
                   "fresh processes, alternating rounds; medians and their ratio",
           "command": "python -m benchmarks.bench_core " + " ".join(sys.argv[1:]),
           "machine": describe(), "baseline": str(base), "rows": rows,
           "when": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())}
    if args.profile:
        doc["profiles"] = {}
        for path in [p for p in paths if p in ("cold-pose", "live16-seen")]:
            prof = Path(args.out + f"-{path}.prof")
            _run(here, path, data, table, args.seconds, profile=prof)
            doc["profiles"][path] = _top(prof)
            prof.unlink()
            prof.with_suffix(".worker.py").unlink()
    out = Path(args.out)
    atomic_write_json(out.with_suffix(".json"), doc)
    lines = [f"# This checkout against {base.name}", "", f"`{doc['command']}`", "",
             f"{doc['machine']}", "", "| path | this | baseline | ratio |", "|---|---|---|---|"]
    lines += [f"| {p} | {r['median']['this']:.1f} | {r['median']['baseline']:.1f} | "
              f"{r['ratio']:.3f} |" for p, r in rows.items()]
    for path, top in doc.get("profiles", {}).items():
        lines += ["", f"## Profile: {path}", "", "```", *top, "```"]
    atomic_write_bytes(out.with_suffix(".md"), ("\n".join(lines) + "\n").encode())


if __name__ == "__main__":
    main()
