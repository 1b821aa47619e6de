"""BenchMARL's MAPPO and IPPO beside SB3's PPO on one outcome table, end to end.

    python -m benchmarks.bench_benchmarl --data DATA --outcomes TABLE --scenario registered \\
        --split val --max-cycles 3

One after another in one run, on the same table (every step a lookup, ``strict_outcomes``):
SB3's PPO over ``SwarmVecEnv`` (16 copies, images pooled 4 x 4: ``policy train``'s
defaults), then BenchMARL's MAPPO and IPPO (``policies.benchmarl.train``: 4 environments,
600-step batches, the light CNN, 10 epochs of 400). Each figure is agent-steps per second
of rollouts and updates together; BenchMARL's leave out its setup (its first iteration
included). The table must hold every drone's request subsets (``--askers all``): SB3's
PPO has no need-map gate. Writes benchmarks/results-benchmarl.json and .md.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.bench_outcomes import _sb3_ppo
from benchmarks.machine import describe

HERE = Path(__file__).resolve().parent


def benchmarl_rate(config: dict, scenario: str, algo: str, frames: int, out: Path) -> dict:
    from policies.benchmarl import train

    record = train(scenario, config, out, algo=algo, frames=frames, frames_per_batch=600,
                   envs=4, log=None)
    rows = record["iterations"][1:] or record["iterations"]  # the first pays the setup
    steps = sum(r["env_steps"] for r in rows)
    seconds = sum(r["seconds"] for r in rows)
    return {"agent_steps_per_s": len(record["agents"]) * steps / seconds,
            "agent_steps": record["agent_steps"], "seconds": record["seconds"],
            "iterations": len(record["iterations"])}


def markdown(doc: dict) -> str:
    sb3 = doc["sb3_ppo"]["agent_steps_per_s"]
    lines = ["# BenchMARL beside SB3's PPO", "", f"`{doc['command']}`, {doc['when']}", "",
             f"Machine: {doc['machine']}", "",
             f"Table: `{doc['config'].get('outcomes')}` ({doc['scenario']}, split "
             f"{doc['config'].get('split')}, {doc['config'].get('max_cycles')} steps per "
             f"episode).", "",
             "| trainer | agent-steps/s (rollouts + updates) | vs SB3 PPO |", "|---|---|---|",
             f"| SB3 PPO, SwarmVecEnv x 16, images pooled 4 x 4 | {sb3:.0f} | 1.00x |"]
    for algo in ("mappo", "ippo"):
        r = doc[algo]["agent_steps_per_s"]
        lines.append(f"| BenchMARL {algo.upper()}, 4 environments, light CNN | {r:.0f} | "
                     f"{r / sb3:.2f}x |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_benchmarl",
                                 description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--outcomes", required=True, help="a table built with --askers all")
    ap.add_argument("--scenario", default="registered")
    ap.add_argument("--split", default="val")
    ap.add_argument("--max-cycles", type=int, default=3)
    ap.add_argument("--timesteps", type=int, default=24_576,
                    help="SB3 agent-steps (BenchMARL runs as many, in 600-step batches)")
    ap.add_argument("--out", default=str(HERE))
    args = ap.parse_args()
    config = {"data": args.data, "outcomes": args.outcomes, "split": args.split,
              "max_cycles": args.max_cycles, "random_start": False, "degradation_pool": 1,
              "pose_noise_pool": 1, "strict_outcomes": True}
    doc = {"when": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
           "machine": describe(), "scenario": args.scenario, "config": config,
           "command": "python -m benchmarks.bench_benchmarl " + " ".join(sys.argv[1:])}
    doc["sb3_ppo"] = {"agent_steps_per_s": _sb3_ppo({**config, "scenario": args.scenario},
                                                    args.timesteps, 4),
                      "agent_steps": args.timesteps}
    print(json.dumps(doc["sb3_ppo"]))
    frames = max(1200, args.timesteps // 6)
    with tempfile.TemporaryDirectory() as tmp:
        for algo in ("mappo", "ippo"):
            doc[algo] = benchmarl_rate(config, args.scenario, algo, frames, Path(tmp) / algo)
            print(json.dumps(doc[algo]))
    out = Path(args.out)
    (out / "results-benchmarl.json").write_text(json.dumps(doc, indent=1))
    (out / "results-benchmarl.md").write_text(markdown(doc))
    print(markdown(doc))


if __name__ == "__main__":
    main()
