"""The registered swarm's environment table and its figure, from the rows that
``experiments/registered_sweep.sh`` wrote (``OUT/ALIGN-NOISE/results.json``, each a
``main-env policy eval``).

Usage: python experiments/registered_report.py [OUT ...] [--figure PNG] [--learned DIR|JSON]

The rows kept in experiments/results/registered-rows are copies of the sweep's own
results.json files: ``python experiments/registered_report.py OUT --figure
experiments/results/registered-noise.png`` redraws the table and figure from a sweep's
OUT.

Prints one Markdown table: per alignment and pose noise, NoComm's degraded-region mIoU and
the gains of the coverage Oracle's peer, every peer (AllComm), one random peer and the
hindsight best single peer, ± the standard error over episode runs, with the megabytes a
degraded drone receives per step under AllComm. ``--figure`` draws the oracle's-peer and
best-single-peer gains against pose noise for each alignment; ``--learned DIR`` adds the
unregistered MAIN's row (a results.json of the same protocol) as a line.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

POLICIES = ("oracle", "allcomm", "random1", "bestsubset1")
NAMES = {"pose": "pose", "pose-learned": "pose+learned", "learned": "learned"}


def _rows(outs: list[Path]) -> list[tuple[str, float, dict]]:
    rows = []
    for f in sorted(f for out in outs for f in out.glob("*/results.json")):
        align, noise = f.parent.name.rsplit("-", 1)
        metres = float(noise.split("_")[0])
        doc = json.loads(f.read_text())
        rows.append((NAMES.get(align, align), metres,
                     {r["policy"]: r for r in doc["rows"]}))
    return sorted(rows, key=lambda r: (r[0], r[1]))


def _cell(row: dict | None) -> str:
    if row is None or row.get("gain_degraded") is None:
        return ""
    return f"{row['gain_degraded']:+.2f} ± {row['gain_degraded_se']:.2f}"


def table(rows, learned: dict | None) -> str:
    head = ("| alignment | pose noise (m, deg) | episode runs | NoComm mIoU | oracle's peer | "
            "every peer | one random peer | best single peer | MB/agent-step, every peer |")
    lines = [head, "|---|---|---|---|---|---|---|---|---|"]
    everything = ([("learned", None, learned)] if learned else []) + list(rows)
    for align, metres, by in everything:
        base = by.get("nocomm")
        mb = by.get("allcomm", {}).get("mb_per_agent_step")
        runs = next((r.get("episode_runs") for r in by.values()), None)
        cells = [align, "-" if metres is None else f"{metres:g}, {metres:g}", str(runs or ""),
                 f"{base['miou_degraded']:.2f}" if base else "",
                 *(_cell(by.get(p)) for p in POLICIES),
                 f"{mb:.3f}" if mb is not None else ""]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def figure(rows, learned: dict | None, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for align, marker, color in (("pose", "o", "tab:blue"), ("pose+learned", "s", "tab:orange")):
        pts = [(m, by) for a, m, by in rows if a == align and "oracle" in by]
        if not pts:
            continue
        xs = [m for m, _ in pts]
        for policy, ls in (("oracle", "-"), ("bestsubset1", ":")):
            ys = [by[policy]["gain_degraded"] for _, by in pts if policy in by]
            es = [by[policy]["gain_degraded_se"] for _, by in pts if policy in by]
            if len(ys) == len(xs):
                ax.errorbar(xs, ys, yerr=es, marker=marker, ls=ls, color=color, capsize=3,
                            label=f"{align}: {'oracle' if policy == 'oracle' else 'best single'}"
                                  f" peer")
    if learned and "oracle" in learned:
        ax.axhline(learned["oracle"]["gain_degraded"], color="grey", ls="--",
                   label="learned (unregistered): oracle peer")
    ax.axhline(0, color="black", lw=0.6)
    ax.set_xscale("symlog", linthresh=0.2)
    ax.set_xlim(-0.03, 6.0)
    ax.set_xticks([0, 0.2, 1, 2, 5])
    ax.set_xticklabels(["0", "0.2", "1", "2", "5"])
    ax.set_xlabel("pose noise sigma (metres and degrees, every drone)")
    ax.set_ylabel("mIoU gain in the degraded region (points)")
    ax.set_title("MAIN's gain from a peer against pose error (demo test, 64 x 4 runs)",
                 fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", nargs="*", default=["runs/registered-sweep"],
                    help="sweep folders (rows of the same alignment and noise: the first)")
    ap.add_argument("--figure", default=None, help="write the figure here (PNG)")
    ap.add_argument("--learned", default=None,
                    help="a policy-eval folder (or its results.json) of the unregistered "
                         "MAIN, same protocol")
    args = ap.parse_args()
    rows, seen = [], set()
    for row in _rows([Path(o) for o in args.out]):
        if row[:2] not in seen:
            seen.add(row[:2])
            rows.append(row)
    learned = None
    if args.learned:
        learned_path = Path(args.learned)
        if learned_path.is_dir():
            learned_path = learned_path / "results.json"
        doc = json.loads(learned_path.read_text())
        learned = {r["policy"]: r for r in doc["rows"]}
    print(table(rows, learned))
    if args.figure:
        figure(rows, learned, Path(args.figure))


if __name__ == "__main__":
    main()
