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
  seen (every frame of the test split, clean and in each pool variant, encoded and its
  own output decoded first), then fresh random requests: what reinforcement learning
  over the recording meets after its first pass; with MAIN's work per step (frames
  encoded, pairs aligned, jobs decoded).

``--profile`` adds cProfile's top functions of this checkout's measured part of
``live16-seen``. Writes benchmarks/results-core.json and .md.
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
import cProfile, inspect, json, sys, time
sys.path.insert(0, sys.argv[1])
import numpy as np
from main_env import swarm_perception_v0 as sp
from main_env.env.batched import BatchedSwarm
from main_env.env.perception import Job
path, data, table, seconds, prof = sys.argv[2:7]
seconds = float(seconds)
cfg = {"data": data, "split": "test"}
tab = {**cfg, "degradation_pool": 1, "outcomes": table, "strict_outcomes": True}
pose = {**cfg, "alignment": "pose", "pose_noise": (0.2, 0.2), "cache_mb": 4096}
profile = cProfile.Profile() if prof != "-" else None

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
    return steps * c * n / (time.perf_counter() - t0), steps

def seen(venv):
    """Every frame the split can show (each episode, each drone clean and in each pool
    variant) encoded and its own output decoded, as RL meets them after a first pass."""
    e = venv.envs[0]
    w, p = e.world, e.perception
    d_first = list(inspect.signature(w.pool_keys).parameters)[0] == "d"
    for ep in w.episodes:
        w.use_episode(ep)
        for t in range(ep.num_steps):
            keys = [k for d in range(e.n)
                    for k in (w.pool_keys(d, t) if d_first else w.pool_keys(t, d))]
            for i in range(0, len(keys), 64):
                p.segment([Job(k, ()) for k in keys[i:i + 64]], w.image,
                          w.sensor if w.registered else None)
    return p

extra = {}
if path == "parallel-table":
    env = sp.parallel_env(**tab)
    parallel(env, 200)
    rate = parallel(env, 1000, seed=1)
elif path.startswith("batched"):
    copies = int(path[len("batched"):].split("-")[0])
    venv = BatchedSwarm(copies, seed=0, **tab)
    venv.reset()
    batched(venv, 2.0)
    rate, _ = batched(venv, seconds, seed=1)
elif path == "cold-pose":
    env = sp.parallel_env(**pose)
    if profile:
        profile.enable()
    rate = parallel(env, 60)
elif path == "live16-seen":
    venv = BatchedSwarm(16, seed=0, **pose)
    perception = seen(venv)
    venv.reset()
    before = dict(perception.counts)
    if profile:
        profile.enable()
    rate, steps = batched(venv, seconds, seed=1)
    extra = {"per_step": {k: (perception.counts[k] - before[k]) / steps for k in before}}
if profile:
    profile.disable()
    profile.dump_stats(prof)
import main_env
print(json.dumps({"path": path, "agent_steps_per_s": rate, "module": main_env.__file__,
                  **extra}))
'''


def _run(checkout: Path, path: str, data: str, table: str, seconds: float,
         profile: Path | None = None) -> dict:
    """One fresh process of ``checkout`` measuring ``path``: its record (agent-steps/s,
    and for ``live16-seen`` MAIN's work per step); with ``profile``, cProfile's stats of
    the measured part only, written there."""
    cmd = [sys.executable, "-c", WORKER, str(checkout), path, data, table, str(seconds),
           str(profile) if profile is not None else "-"]
    out = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ},
                         cwd=str(checkout))
    if out.returncode != 0:
        raise SystemExit(f"{checkout} {path} failed:\n{out.stderr[-3000:]}")
    got = json.loads(out.stdout.strip().splitlines()[-1])
    if not Path(got["module"]).resolve().is_relative_to(checkout.resolve()):
        raise SystemExit(f"the worker for {checkout} imported {got['module']}")
    return got


def _revision(checkout: Path) -> str:
    """The checkout's commit (short hash, ``+changes`` where its tree differs from it)."""
    def git(*args):
        return subprocess.run(["git", "-C", str(checkout), *args], capture_output=True,
                              text=True).stdout.strip()
    rev = git("rev-parse", "--short", "HEAD") or "unknown"
    return rev + ("+changes" if git("status", "--porcelain", "--untracked-files=no") else "")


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
        work = {}
        for _ in range(args.rounds):
            for side, checkout in (("this", here), ("baseline", base)):
                rec = _run(checkout, path, data, table, args.seconds)
                got[side].append(rec["agent_steps_per_s"])
                if "per_step" in rec:
                    work.setdefault(side, []).append(rec["per_step"])
        med = {k: float(np.median(v)) for k, v in got.items()}
        rows[path] = {"rounds": got, "median": med, "ratio": med["this"] / med["baseline"]}
        if work:
            rows[path]["main_per_step"] = {side: {k: float(np.mean([w[k] for w in v]))
                                                  for k in v[0]} for side, v in work.items()}
        print(f"{path}: {med['this']:.1f} vs {med['baseline']:.1f} agent-steps/s "
              f"({rows[path]['ratio']:.3f}x)", flush=True)
    doc = {"what": "agent-steps/s of this checkout and a baseline checkout, each path in "
                   "fresh processes, alternating rounds; medians and their ratio",
           "command": "python -m benchmarks.bench_core " + " ".join(sys.argv[1:]),
           "machine": describe(), "this": _revision(here), "baseline": _revision(base),
           "rows": rows,
           "when": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())}
    if args.profile:
        doc["profiles"] = {}
        for path in [p for p in paths if p == "live16-seen"]:
            prof = Path(args.out + f"-{path}.prof")
            _run(here, path, data, table, args.seconds, profile=prof)
            doc["profiles"][path] = _top(prof)
            prof.unlink()
    out = Path(args.out)
    atomic_write_json(out.with_suffix(".json"), doc)
    lines = [f"# main-env at {doc['this']} against {doc['baseline']}", "",
             f"`{doc['command']}`", "",
             f"{doc['machine']}", "", "| path | this | baseline | ratio |", "|---|---|---|---|"]
    lines += [f"| {p} | {r['median']['this']:.1f} | {r['median']['baseline']:.1f} | "
              f"{r['ratio']:.3f} |" for p, r in rows.items()]
    for path, r in rows.items():
        for side, work in r.get("main_per_step", {}).items():
            lines += ["", f"{path}, {side}: MAIN's work per step: " + ", ".join(
                f"{v:.1f} {k}" for k, v in work.items())]
    for path, top in doc.get("profiles", {}).items():
        lines += ["", f"## Profile: {path}", "", "```", *top, "```"]
    atomic_write_bytes(out.with_suffix(".md"), ("\n".join(lines) + "\n").encode())


if __name__ == "__main__":
    main()
