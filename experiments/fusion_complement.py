"""Does today's registered fusion add what several peers see? On each degraded drone-step
of a scenario (registered by default), the gain in the degraded rectangle of every
subset of peers, and the share of the rectangle's cells the subset covers.

Usage: python experiments/fusion_complement.py --data DATA [--scenario registered]
       [--runs 16] [--max-cycles 16] [--out experiments/results/fusion-complement-NAME]

Runs ``reset(seed=s)`` for s in 0..runs-1 on the test split, asking no one (the episode's
course does not depend on the requests). At each step every degraded drone's reward for
every subset of its peers is computed with bytes free (``subset_rewards``, which decodes
MAIN's fusion of each subset: the gain over the local-only output in the rectangle), and
each subset's coverage is the union of its peers' true cell correspondences. Reports,
paired over the same drone-steps, with standard errors: the best single peer in
hindsight, every peer (AllComm) and the best subset in hindsight; and the gain per
covered cell of AllComm against the best single peer's, the figure that says whether the
hard per-cell selection composes disjoint replies (below 90 %: a fusion that adds is
needed). Writes OUT.json and OUT.md.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import warnings
from pathlib import Path

import numpy as np

from main_env import swarm_perception_v0
from main_env.env.scenarios import ScenarioOverrideWarning
from main_env.files import atomic_write_bytes, atomic_write_json


def _se(x: np.ndarray) -> float:
    return float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")


def measure(data: str, scenario: str, runs: int, max_cycles: int) -> dict[str, np.ndarray]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ScenarioOverrideWarning)
        env = swarm_perception_v0.parallel_env(data=data, scenario=scenario, split="test",
                                               max_cycles=max_cycles, lambda_bytes=0.0,
                                               reward="iou_gain", reward_region="degraded",
                                               team_reward=False)
    n = env.n
    subsets = [s for k in range(1, n) for s in itertools.combinations(range(n - 1), k)]
    singles = [subsets.index((p,)) for p in range(n - 1)]
    every = subsets.index(tuple(range(n - 1)))
    rows = {k: [] for k in ("best_single", "allcomm", "best_subset", "cov_best_single",
                            "cov_union", "cov_best_subset")}
    for s in range(runs):
        env.reset(seed=s)
        while env.agents:
            w = env.world
            degraded = [env.possible_agents[a] for a in sorted(w.degraded)]
            if degraded:
                got = env.subset_rewards(degraded, subsets)
                for name in degraded:
                    a = env.possible_agents.index(name)
                    seen = w.peer_cells(w.t, env.t_send, a)
                    if not seen.shape[1]:
                        continue
                    gains = np.asarray(got[name])
                    b = singles[int(np.argmax(gains[singles]))]
                    for key, i in (("best_single", b), ("allcomm", every),
                                   ("best_subset", int(np.argmax(gains)))):
                        rows[key].append(100 * gains[i])
                        cover = seen[list(subsets[i])].any(0).mean()
                        rows["cov_union" if key == "allcomm" else "cov_" + key].append(
                            100 * cover)
            env.step({a: np.zeros(n - 1, np.int64) for a in env.agents})
    return {k: np.asarray(v) for k, v in rows.items()}


def report(r: dict[str, np.ndarray]) -> dict:
    """The paired figures (points and percent of the rectangle's cells)."""
    diff = r["best_subset"] - r["best_single"]
    per_all = r["allcomm"].mean() / max(r["cov_union"].mean(), 1e-9)
    per_best = r["best_single"].mean() / max(r["cov_best_single"].mean(), 1e-9)
    return {"drone_steps": int(len(diff)),
            **{f"{k}_mean": float(v.mean()) for k, v in r.items()},
            "best_subset_minus_single": float(diff.mean()),
            "best_subset_minus_single_se": _se(diff),
            "allcomm_minus_single": float((r["allcomm"] - r["best_single"]).mean()),
            "allcomm_minus_single_se": _se(r["allcomm"] - r["best_single"]),
            "gain_per_covered_point_allcomm": float(per_all),
            "gain_per_covered_point_best_single": float(per_best),
            "per_cell_ratio": float(per_all / per_best) if per_best else float("nan")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--scenario", default="registered")
    ap.add_argument("--runs", type=int, default=16)
    ap.add_argument("--max-cycles", type=int, default=16)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    rep = report(measure(args.data, args.scenario, args.runs, args.max_cycles))
    # the dataset's folder is the user's; the command names it DATA (its preset beside)
    argv = ["DATA" if a == args.data else a for a in sys.argv[1:]]
    command = " ".join(["python experiments/fusion_complement.py", *argv])
    from main_env.data.store import Dataset

    name = Dataset(args.data).manifest.get("preset") or Path(args.data).name
    out = Path(args.out or f"experiments/results/fusion-complement-{name}")
    atomic_write_json(out.with_suffix(".json"), {
        "command": command, "data": name, "scenario": args.scenario, "runs": args.runs,
        "max_cycles": args.max_cycles, "split": "test", **rep})
    r = rep
    lines = [f"# Today's registered fusion on {name}: does it add what several peers see?",
             "", f"`{command}`", "",
             f"Scenario `{args.scenario}`, test split, {args.runs} runs of {args.max_cycles} "
             f"steps, {r['drone_steps']} degraded drone-steps; gain in the degraded "
             "rectangle (mIoU points) and coverage (% of its cells), paired.", "",
             "| choice (hindsight) | gain | coverage |", "|---|---|---|",
             f"| best single peer | {r['best_single_mean']:+.2f} | "
             f"{r['cov_best_single_mean']:.1f} |",
             f"| every peer (AllComm) | {r['allcomm_mean']:+.2f} | {r['cov_union_mean']:.1f} |",
             f"| best subset | {r['best_subset_mean']:+.2f} | "
             f"{r['cov_best_subset_mean']:.1f} |", "",
             f"Best subset − best single: {r['best_subset_minus_single']:+.2f} ± "
             f"{r['best_subset_minus_single_se']:.2f}; AllComm − best single: "
             f"{r['allcomm_minus_single']:+.2f} ± {r['allcomm_minus_single_se']:.2f} "
             f"(paired SE). AllComm's gain per covered point is {100 * r['per_cell_ratio']:.0f} "
             "% of the best single peer's " + (
                 "(below 90 %: the hard per-cell selection does not add what the extra "
                 "peers cover)." if r["per_cell_ratio"] < 0.9 else
                 "(at least 90 %: the fusion adds what the extra peers cover).")]
    atomic_write_bytes(out.with_suffix(".md"), ("\n".join(lines) + "\n").encode())
    print("\n".join(lines))


if __name__ == "__main__":
    main()
