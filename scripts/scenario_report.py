"""The scenario benchmark's table and figure from scripts/scenario_suite.sh's evaluations.

Usage: python scripts/scenario_report.py OUT [--markdown FILE] [--figure FILE.png]

Per scenario: NoComm's mIoU in the degraded region, each policy's gain over it with its
standard error over the runs (each run one situation: an episode window with its
degradations and pose draw), its bytes per agent-step, and the learned policy's paired
difference from the guarded rule (the same runs) with its standard error; the share of
the gap between the rule and the best single peer in hindsight the learned policy closes.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

ORDER = ("registered", "unseen-dirt", "bad-gps", "contention", "flaky-links", "faulty-peer")
COLUMNS = (("allcomm", "AllComm"), ("poseoverlap", "poseoverlap"), ("guarded", "guarded"),
           ("suite", "suite"), ("oracle", "Oracle"), ("bestsubset1", "best peer"),
           ("bestjoint", "best joint"))


def _row(doc: dict, name: str) -> dict | None:
    for r in doc["rows"]:
        if r["policy"] == name or r["policy"].startswith(name + ":") or (
                name == "guarded" and r["policy"].startswith("guarded")):
            return r
    return None


def paired(a: dict, b: dict) -> tuple[float, float, int]:
    """Mean and standard error of a's gain minus b's over the runs both measured."""
    x = np.array([u - v for u, v in zip(a["gain_per_run"], b["gain_per_run"], strict=True)
                  if u is not None and v is not None], float)
    if len(x) < 2:
        return float("nan"), float("nan"), len(x)
    return float(x.mean()), float(x.std(ddof=1) / math.sqrt(len(x))), len(x)


def table(out: Path) -> tuple[str, dict]:
    lines = ["| scenario | runs (situations) | NoComm mIoU | "
             + " | ".join(label for _, label in COLUMNS)
             + " | suite - guarded | gap closed |",
             "|---|---|---|" + "---|" * len(COLUMNS) + "---|---|"]
    summary = {}
    for s in ORDER:
        f = out / "eval" / s / "results.json"
        if not f.exists():
            continue
        doc = json.loads(f.read_text())
        base = _row(doc, "nocomm")
        cells = []
        for name, _ in COLUMNS:
            r = _row(doc, name)
            cells.append("-" if r is None else f"{r['gain_degraded']:+.2f} ± "
                         f"{r['gain_degraded_se']:.2f} ({1000 * r['mb_per_agent_step']:.1f} kB)")
        suite, rule, best = _row(doc, "suite"), _row(doc, "guarded"), _row(doc, "bestsubset1")
        diff = closed = "-"
        if suite and rule:
            m, se, _ = paired(suite, rule)
            diff = f"{m:+.2f} ± {se:.2f}"
            if best and best["gain_degraded"] > rule["gain_degraded"]:
                gap = best["gain_degraded"] - rule["gain_degraded"]
                share = (suite["gain_degraded"] - rule["gain_degraded"]) / gap
                closed = f"{100 * share:.0f} %"
            summary[s] = {"paired": m, "paired_se": se}
        lines.append(f"| `{s}` | {base['episode_runs']} ({base.get('situations', '?')}) | "
                     f"{base['miou_degraded']:.1f} | " + " | ".join(cells)
                     + f" | {diff} | {closed} |")
    return "\n".join(lines) + "\n", summary


def figure(out: Path, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [s for s in ORDER if (out / "eval" / s / "results.json").exists()]
    fig, ax = plt.subplots(figsize=(10, 4))
    width = 0.8 / len(COLUMNS)
    for k, (name, label) in enumerate(COLUMNS):
        vals, errs = [], []
        for s in names:
            r = _row(json.loads((out / "eval" / s / "results.json").read_text()), name)
            vals.append(np.nan if r is None else r["gain_degraded"])
            errs.append(0 if r is None else r["gain_degraded_se"])
        ax.bar(np.arange(len(names)) + k * width, vals, width, yerr=errs, label=label)
    ax.set_xticks(np.arange(len(names)) + 0.4 - width / 2, names)
    ax.set_ylabel("mIoU gain in the degraded region (points)")
    ax.legend(ncol=4, fontsize=8)
    ax.set_title("Scenarios on swarm-city-v1's test split (± SE over runs)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("out")
    p.add_argument("--markdown", default=None)
    p.add_argument("--figure", default=None)
    args = p.parse_args()
    text, summary = table(Path(args.out))
    print(text)
    print(json.dumps(summary, indent=2))
    if args.markdown:
        Path(args.markdown).write_text(text)
    if args.figure:
        figure(Path(args.out), Path(args.figure))


if __name__ == "__main__":
    main()
