"""The scenario benchmark's table and figure from experiments/scenario_suite.sh's evaluations.

Usage: python experiments/scenario_report.py OUT [--markdown FILE] [--figure FILE.png]
                                         [--json FILE] [--kinds FILE [--kinds-from DIR]]

OUT/eval/SCENARIO holds one evaluation (results.json) or several over disjoint seed
ranges (OUT/eval/SCENARIO/*/results.json: the protocol run in parts), merged here.

Per scenario: NoComm's mIoU in the degraded region; each policy's gain over it (mean over
runs, each run one situation: an episode window with its degradations and pose draw),
its standard error over runs and its kB per agent-step; each learned policy's paired
difference from the strongest rule over the same runs, with its standard error; and the
share of the gap between the rule and the best single peer in hindsight ``ppo-suite``
closes.
``--kinds`` splits ``unseen-dirt`` by the degradation kind each run drew (evaluations
that record ``degradation_per_run``; ``--kinds-from``: another OUT holding them), with
the learned policy's gain as a share of the Oracle's.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from main_env.env.scenarios import SCENARIOS

ORDER = tuple(SCENARIOS)
COLUMNS = (("allcomm", "AllComm"), ("poseoverlap", "poseoverlap"),
           ("guarded", "guarded, tuned"), ("suite", "ppo-suite"),
           ("own", "trained on the scenario alone"),
           ("sv", "subsetvalue"), ("sv_own", "subsetvalue, the scenario alone"),
           ("benchmarl", "BenchMARL MAPPO"), ("oracle", "Oracle"),
           ("bestsubset1", "best peer"), ("bestjoint", "best joint"))
# The strongest rule per scenario: the guarded variant best on the training split's
# tables (scenario_suite.sh's grid): guarded2 on five scenarios, and on contention the
# one that leaves a small need to others and a peer that sees little of it unasked.
RULES = {"contention": "guarded:backoff=1,min_dirt=0.1,min_share=0.6"}
RULE = "guarded2"
ALIASES = {"suite": ("ppo-suite",), "benchmarl": ("benchmarl:",)}


def _trained_on(policy: str) -> set[str]:
    """The scenarios a ``subsetvalue:DIR`` policy was regressed on (its record)."""
    meta = Path(policy.split(":", 1)[1]) / "subsetvalue.json"
    if not meta.is_file():
        raise SystemExit(f"{policy}: no {meta} (the report reads which scenarios it was "
                         f"trained on)")
    return {c["scenario"] for c in json.loads(meta.read_text())["configs"]}


def _matches(policy: str, name: str, scenario: str) -> bool:
    """Whether the evaluated ``policy`` fills column ``name``: the suite column is the
    shipped ``ppo-suite`` or scenario_suite.sh's OUT/ppo-suite; "own" its
    OUT/suite-SCENARIO (trained on that scenario's table alone); "sv" a subsetvalue
    policy regressed on several scenarios' tables, "sv_own" one on this scenario's
    alone."""
    if name in ("sv", "sv_own"):
        if not policy.startswith("subsetvalue:"):
            return False
        on = _trained_on(policy)
        return len(on) > 1 if name == "sv" else on == {scenario}
    if name == "guarded":
        return policy == RULES.get(scenario, RULE)
    suite = policy == "ppo-suite" or (policy.startswith("suite:")
                                      and policy.rstrip("/").endswith("/ppo-suite"))
    if name == "suite":
        return suite
    if name == "own":
        return policy.startswith("suite:") and policy.rstrip("/").endswith(f"/suite-{scenario}")
    names = ALIASES.get(name, (name,))
    return any(policy == n or (n.endswith(":") and policy.startswith(n)) for n in names)


def load(out: Path, scenario: str) -> dict | None:
    """{policy: merged row} of the scenario's evaluation(s), or None if there is none."""
    d = out / "eval" / scenario
    files = [d / "results.json"] if (d / "results.json").exists() else sorted(
        d.glob("*/results.json"))
    if not files:
        return None
    merged: dict[str, dict] = {}
    for f in files:
        doc = json.loads(f.read_text())
        for r in doc["rows"]:
            m = merged.setdefault(r["policy"], {"runs": [], "mb": [], "miou": [], "kinds": [],
                                                "seeds": 0, "situations": 0, "seen": set()})
            if m["seen"] & set(r["seeds"]):
                raise SystemExit(f"{f}: {r['policy']}'s seeds "
                                 f"{sorted(m['seen'] & set(r['seeds']))} already counted")
            m["seen"] |= set(r["seeds"])
            m["runs"] += r["gain_per_run"]
            m["kinds"] += r.get("degradation_per_run") or [None] * len(r["gain_per_run"])
            m["mb"].append((len(r["seeds"]), r["mb_per_agent_step"]))
            m["miou"].append((len(r["seeds"]), r["miou_degraded"]))
            m["seeds"] += len(r["seeds"])
            m["situations"] += r["situations"]
    rows: dict = {"__scenario__": scenario}
    for name, m in merged.items():
        gains = np.array([g for g in m["runs"] if g is not None], float)
        w = np.array([n for n, _ in m["mb"]], float)
        rows[name] = {
            "policy": name, "runs": len(m["runs"]), "situations": m["situations"],
            "gain": float(gains.mean()),
            "gain_se": float(gains.std(ddof=1) / math.sqrt(len(gains))),
            "kb": 1000 * float(np.dot(w, [v for _, v in m["mb"]]) / w.sum()),
            "miou": float(np.dot(w, [v for _, v in m["miou"]]) / w.sum()),
            "gain_per_run": m["runs"], "kinds": m["kinds"], "seeds": m["seeds"]}
    return rows


def _row(rows: dict, name: str) -> dict | None:
    return next((r for p, r in rows.items()
                 if p != "__scenario__" and _matches(p, name, rows["__scenario__"])), None)


def paired(a: dict, b: dict) -> tuple[float, float, int]:
    """Mean and standard error of a's gain minus b's over the runs both measured."""
    x = np.array([u - v for u, v in zip(a["gain_per_run"], b["gain_per_run"], strict=True)
                  if u is not None and v is not None], float)
    if len(x) < 2:
        return float("nan"), float("nan"), len(x)
    return float(x.mean()), float(x.std(ddof=1) / math.sqrt(len(x))), len(x)


def table(out: Path) -> tuple[str, dict]:
    lines = ["| scenario | runs | NoComm mIoU | "
             + " | ".join(label for _, label in COLUMNS)
             + " | ppo-suite - rule | gap closed | alone - rule | subsetvalue - rule "
               "| subsetvalue alone - rule |",
             "|---|---|---|" + "---|" * len(COLUMNS) + "---|---|---|---|---|"]
    summary = {}
    for s in ORDER:
        rows = load(out, s)
        if rows is None:
            continue
        base = _row(rows, "nocomm")
        cells = []
        for name, _ in COLUMNS:
            r = _row(rows, name)
            cells.append("-" if r is None else f"{r['gain']:+.2f} ± {r['gain_se']:.2f} "
                         f"({r['kb']:.1f} kB)")
        suite, rule, best = _row(rows, "suite"), _row(rows, "guarded"), _row(rows,
                                                                             "bestsubset1")
        diff = closed = "-"
        entry = {k: {"gain": r["gain"], "gain_se": r["gain_se"], "kb": r["kb"]}
                 for k, _ in COLUMNS if (r := _row(rows, k)) is not None}
        entry.update(runs=base["runs"], nocomm_miou=base["miou"])
        if suite and rule:
            m, se, _ = paired(suite, rule)
            diff = f"{m:+.2f} ± {se:.2f}"
            entry.update(paired=m, paired_se=se)
            if best and best["gain"] > rule["gain"]:
                share = (suite["gain"] - rule["gain"]) / (best["gain"] - rule["gain"])
                closed = f"{100 * share:.0f} %"
                entry["gap_closed"] = share
        against = []
        for name in ("own", "sv", "sv_own"):
            r, text = _row(rows, name), "-"
            if r and rule:
                m, se, _ = paired(r, rule)
                text = f"{m:+.2f} ± {se:.2f}"
                entry.update({f"{name}_paired": m, f"{name}_paired_se": se})
            against.append(text)
        summary[s] = entry
        lines.append(f"| `{s}` | {base['runs']} | {base['miou']:.1f} | " + " | ".join(cells)
                     + f" | {diff} | {closed} | " + " | ".join(against) + " |")
    return "\n".join(lines) + "\n", summary


def kinds_table(out: Path, scenario: str = "unseen-dirt") -> tuple[str, dict]:
    """``scenario``'s gains per degradation kind (the runs that drew it), and the learned
    policy's as a share of the Oracle's."""
    rows = load(out, scenario)
    if rows is None:
        return "", {}
    base = _row(rows, "nocomm")
    kinds = sorted({k for k in base["kinds"] if k is not None})
    cols = [(n, label) for n, label in COLUMNS if _row(rows, n) is not None]
    lines = ["| kind | runs | " + " | ".join(label for _, label in cols)
             + " | ppo-suite / Oracle |", "|---|---|" + "---|" * len(cols) + "---|"]
    summary = {}
    for kind in kinds:
        cells, entry = [], {}
        for name, _ in cols:
            r = _row(rows, name)
            g = np.array([v for v, k in zip(r["gain_per_run"], r["kinds"], strict=True)
                          if k == kind and v is not None], float)
            if r["kinds"] != base["kinds"] or len(g) < 2:
                cells.append("-")
                continue
            entry[name] = {"gain": float(g.mean()),
                           "gain_se": float(g.std(ddof=1) / math.sqrt(len(g)))}
            cells.append(f"{g.mean():+.2f} ± {entry[name]['gain_se']:.2f}")
        ratio = "-"
        if "suite" in entry and "oracle" in entry and entry["oracle"]["gain"] > 0:
            entry["suite_of_oracle"] = entry["suite"]["gain"] / entry["oracle"]["gain"]
            ratio = f"{100 * entry['suite_of_oracle']:.0f} %"
        n = sum(k == kind for k in base["kinds"])
        entry["runs"] = n
        summary[kind] = entry
        lines.append(f"| {kind} | {n} | " + " | ".join(cells) + f" | {ratio} |")
    return "\n".join(lines) + "\n", summary


def figure(out: Path, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    loaded = {s: rows for s in ORDER if (rows := load(out, s)) is not None}
    names = list(loaded)
    fig, ax = plt.subplots(figsize=(11, 5))
    width = 0.8 / len(COLUMNS)
    colours = plt.get_cmap("tab20").colors
    for k, (name, label) in enumerate(COLUMNS):
        rows = [_row(loaded[s], name) for s in names]
        vals = [np.nan if r is None else r["gain"] for r in rows]
        errs = [0 if r is None else r["gain_se"] for r in rows]
        ax.bar(np.arange(len(names)) + k * width, vals, width, yerr=errs, label=label,
               color=colours[k % len(colours)])
    ax.set_xticks(np.arange(len(names)) + 0.4 - width / 2, names)
    ax.set_ylabel("mIoU gain in the degraded region (points)")
    ax.legend(ncol=6, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.08))
    ax.set_title("Scenarios on swarm-city-v1's test split (± SE over runs)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("out")
    p.add_argument("--markdown", default=None)
    p.add_argument("--figure", default=None)
    p.add_argument("--json", default=None, help="the table's figures as JSON")
    p.add_argument("--kinds", default=None, help="unseen-dirt per degradation kind "
                                                 "(markdown; its figures join --json)")
    p.add_argument("--kinds-from", default=None,
                   help="the OUT whose unseen-dirt evaluation --kinds reads (default: OUT)")
    args = p.parse_args()
    text, summary = table(Path(args.out))
    if args.kinds:
        kinds, summary["unseen-dirt by kind"] = kinds_table(Path(args.kinds_from or args.out))
        Path(args.kinds).write_text(kinds)
        print(kinds)
    print(text)
    if args.markdown:
        Path(args.markdown).write_text(text)
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
    if args.figure:
        figure(Path(args.out), Path(args.figure))


if __name__ == "__main__":
    main()
