"""Scaling beyond one process: DDP training of MAIN (1 vs 2 processes), RLlib sampling
(1 vs 2 env runners) and the distributed swarm runtime (bytes and latency per request).

    python -m benchmarks.bench_scaling --data DATA [--rllib-python PY] [--only ddp,rllib,swarm]

Every figure is measured in this run, side by side, on this machine; results go to
benchmarks/results-scaling.json and .md. ``--rllib-python`` names an interpreter with
the ``rllib`` extra installed (default: this one).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.machine import describe

HERE = Path(__file__).parent


def ddp(data: str, iterations: int, work: Path) -> dict:
    """MAIN lite training, batch 8: one process with 2 threads against torchrun with 2
    processes of 1 thread (the same 2 cores); iterations/s of the training loop."""
    out = {}
    base = ["-m", "main_env", "model", "train", "--variant", "main", "--split", "cross",
            "--data", data, "--iterations", str(iterations), "--batch-size", "8",
            "--checkpoint-every", str(iterations), "--device", "cpu", "--quiet"]
    for procs, threads in ((1, 2), (2, 1)):
        stem = work / f"ddp{procs}"
        cmd = ([sys.executable] if procs == 1 else
               [sys.executable, "-m", "torch.distributed.run", "--standalone",
                "--nproc_per_node", str(procs)]) + base + ["--out", str(stem)]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, env={**os.environ, "OMP_NUM_THREADS": str(threads)},
                       capture_output=True)
        wall = time.perf_counter() - t0
        meta = json.loads(stem.with_suffix(".json").read_text())
        loop = meta["train_log"]["seconds"]
        out[f"{procs}_process"] = {"threads_each": threads, "iterations": iterations,
                                   "loop_seconds": loop, "iterations_per_s": iterations / loop,
                                   "wall_seconds": wall}
    out["speedup"] = out["2_process"]["iterations_per_s"] / out["1_process"]["iterations_per_s"]
    return out


def rllib(data: str, python: str, iterations: int, work: Path) -> dict:
    """Agent-steps/s of RLlib PPO iterations with 1 and 2 env runners (the first
    iteration, which starts the runners and warms the caches, is reported apart)."""
    out = {}
    for runners in (1, 2):
        code = ("import json,sys; from policies.rllib import train; "
                f"doc=train({{'data': {data!r}, 'max_cycles': 16, 'degradation_pool': 4}}, "
                f"{str(work / f'rllib{runners}')!r}, iterations={iterations}, "
                f"env_runners={runners}, fragment=32, log=lambda s: None); "
                "print(json.dumps(doc['iterations']))")
        r = subprocess.run([python, "-c", code], check=True, capture_output=True, text=True)
        rows = json.loads(r.stdout.strip().splitlines()[-1])
        later = rows[1:] or rows
        steps = sum(x["agent_steps"] for x in later)
        secs = sum(x["seconds"] for x in later)
        out[f"{runners}_runner"] = {"first_iteration": rows[0], "later_iterations": len(later),
                                    "agent_steps_per_s": steps / secs}
    out["speedup"] = out["2_runner"]["agent_steps_per_s"] / out["1_runner"]["agent_steps_per_s"]
    return out


def swarm(data: str, steps: int, work: Path) -> dict:
    from main_env.deploy import SwarmConfig, run_swarm
    out = {}
    for codec in ("fp16", "int8"):
        doc = run_swarm(SwarmConfig(data=data, steps=steps, policy="allcomm", codec=codec,
                                    timeout_s=30), work / f"swarm-{codec}")
        tot = doc["totals"]
        logs = [d["log"] for d in doc["per_drone"] if d["log"]]
        replies = sum(len(s["received"]) for lg in logs for s in lg["steps"])
        feat_bytes = sum(s["feature_bytes_received"] for lg in logs for s in lg["steps"])
        out[codec] = {**tot, "feature_replies": replies,
                      "bytes_per_feature_reply": feat_bytes / max(1, replies),
                      "wall_seconds": doc["wall_seconds"], "steps": steps}
    return out


def _ratio_table(title: str, unit: str, rows: list[tuple[str, float]], speedup: float,
                 digits: int) -> list[str]:
    return ([f"## {title}", "", f"| {unit} |", "|---|---|"]
            + [f"| {name} | {value:.{digits}f} |" for name, value in rows]
            + ["", f"Speed-up {speedup:.2f}x.", ""])


def markdown(doc: dict) -> str:
    lines = ["# Scaling benchmarks", "", f"`{doc['command']}`, {doc['when']}", "",
             f"Machine: {doc['machine']}", ""]
    def carried(part: str) -> list[str]:  # a part not rerun: its own date and machine
        d = doc[part]
        return ([f"Not rerun: measured {d['measured']} on {d.get('machine')}.", ""]
                if "measured" in d else [])

    if "ddp" in doc:
        d = doc["ddp"]
        lines += carried("ddp")
        lines += _ratio_table("DDP (MAIN lite, batch 8)", "processes x threads | it/s",
                              [("1 x 2", d["1_process"]["iterations_per_s"]),
                               ("2 x 1", d["2_process"]["iterations_per_s"])],
                              d["speedup"], 2)
    if "rllib" in doc:
        r = doc["rllib"]
        lines += carried("rllib")
        lines += _ratio_table("RLlib PPO sampling + training", "env runners | agent-steps/s",
                              [("1", r["1_runner"]["agent_steps_per_s"]),
                               ("2", r["2_runner"]["agent_steps_per_s"])],
                              r["speedup"], 1)
    if "swarm" in doc:
        lines += ["## Swarm runtime (6 processes, AllComm)", "",
                  "| codec | feature requests | bytes per reply | MB on the wire | median ms | "
                  "p90 ms | wall s |", "|---|---|---|---|---|---|---|"]
        lines[-4:-4] = carried("swarm")
        for codec in ("fp16", "int8"):
            s = doc["swarm"][codec]
            lines.append(f"| {codec} | {s['feature_requests']} | "
                         f"{s['bytes_per_feature_reply']:,.0f} | {s['bytes_received'] / 1e6:.2f}"
                         f" | {s['feature_latency_ms_median']:.1f} | "
                         f"{s['feature_latency_ms_p90']:.1f} | {s['wall_seconds']:.1f} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_scaling", description=__doc__)
    ap.add_argument("--data", required=True)
    ap.add_argument("--only", default="ddp,rllib,swarm")
    ap.add_argument("--rllib-python", default=sys.executable)
    ap.add_argument("--ddp-iterations", type=int, default=30)
    ap.add_argument("--rllib-iterations", type=int, default=3)
    ap.add_argument("--swarm-steps", type=int, default=8)
    ap.add_argument("--out", default=str(HERE))
    args = ap.parse_args()
    doc = {"when": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
           "machine": describe(), "command": "python -m benchmarks.bench_scaling "
           + " ".join(sys.argv[1:])}
    only = args.only.split(",")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        if "ddp" in only:
            doc["ddp"] = ddp(args.data, args.ddp_iterations, work)
            print(json.dumps(doc["ddp"]))
        if "rllib" in only:
            doc["rllib"] = rllib(args.data, args.rllib_python, args.rllib_iterations, work)
            print(json.dumps(doc["rllib"]))
        if "swarm" in only:
            doc["swarm"] = swarm(args.data, args.swarm_steps, work)
            print(json.dumps(doc["swarm"]))
    out = Path(args.out)
    old = out / "results-scaling.json"
    if old.exists():  # parts not rerun keep their last measurement (and its date)
        prev = json.loads(old.read_text())
        for part in ("ddp", "rllib", "swarm"):
            if part not in doc and part in prev:
                doc[part] = {"measured": prev.get("when"), "machine": prev.get("machine"),
                             **prev[part]}  # (a part carried twice keeps its first date)
    (out / "results-scaling.json").write_text(json.dumps(doc, indent=1))
    (out / "results-scaling.md").write_text(markdown(doc))
    print(markdown(doc))


if __name__ == "__main__":
    main()
