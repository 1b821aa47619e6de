"""The IoU-vs-bandwidth evaluation of communication policies.

Every policy runs the same seeded test episodes (same episodes, degradations and link
draws: the environment is reset with the same seeds), at each per-agent budget. Reported
per (policy, budget), as mean and standard deviation over seeds: mIoU in the degraded
region over degraded agent-steps, mIoU over the whole frame over all agent-steps, the
gain over the local output, megabytes received per agent per step, links per agent-step,
the "who" accuracy (share of degraded agent-steps whose requests include a peer
covering the most degraded cells, When2com's selection accuracy) and the share of clean
agent-steps that asked for help. For the degraded region also standard errors: over
episode runs (the honest one: the steps of a run share its drones, rectangle and views)
and over degraded agent-steps as if independent (a lower bound), and the gain at each step
of the window (``gain_by_step``: what a policy with memory learns within an episode).
"""

from __future__ import annotations

import csv
import json
import os
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from main_env.files import atomic_write_bytes, atomic_write_json
from policies.base import policy_actions, reset_policy, to_env_action
from policies.registry import make_policy

METRICS = ("miou_degraded", "gain_degraded", "miou_all", "mb_per_agent_step",
           "links_per_agent_step", "who_accuracy", "clean_ask_rate")


def run_episodes(policy, env, episodes: int, seed: int) -> dict:
    """One seed: ``episodes`` episodes of ``policy`` on ``env``; the metrics above."""
    sums = {"deg": [], "deg_local": [], "all": [], "rx": [], "links": [], "who": [],
            "clean_ask": [], "run": [], "step": [], "reward": []}
    situations, kinds = [], []
    for e in range(episodes):
        obs, infos = env.reset(seed=seed * 1000 + e)
        w = env.world  # what the run meets: its episode, window and configuration
        situations.append(repr((w.episode.name, w.t0, w.configuration)))
        kinds.append("+".join(sorted(w.pool_kind(d, v) for d, v in w.variant.items())))
        reset_policy(policy, env, seed=seed * 1000 + e)
        step = 0
        while env.agents:
            bits = policy_actions(policy, obs, infos)
            obs, rewards, _, _, infos = env.step({a: to_env_action(env, b)
                                                  for a, b in bits.items()})
            sums["reward"].extend(rewards.values())
            for a, info in infos.items():
                truth = env.privileged(a)  # the evaluator's, never the policy's
                sums["all"].append(info["miou"])
                sums["rx"].append(info["bytes_received"])
                sums["links"].append(int(info["delivered"].sum()))
                if truth["degraded"]:
                    sums["deg"].append(info["miou_degraded_region"])
                    sums["deg_local"].append(info["miou_degraded_region_local"])
                    sums["run"].append(e)
                    sums["step"].append(step)
                    if truth["oracle_peers"].any():
                        sums["who"].append(bool((info["requested"]
                                                 & truth["oracle_peers"]).any()))
                else:
                    sums["clean_ask"].append(bool(info["requested"].any()))
            step += 1

    def mean(v):
        return float(np.mean(v)) if len(v) else float("nan")

    gains = 100 * (np.asarray(sums["deg"], float) - np.asarray(sums["deg_local"], float))
    return {"miou_degraded": 100 * mean(sums["deg"]),
            "gain_degraded": 100 * (mean(sums["deg"]) - mean(sums["deg_local"])),
            "miou_all": 100 * mean(sums["all"]), "mb_per_agent_step": mean(sums["rx"]) / 1e6,
            "links_per_agent_step": mean(sums["links"]),
            "who_accuracy": 100 * mean(sums["who"]),
            "clean_ask_rate": 100 * mean(sums["clean_ask"]),
            "agent_steps": len(sums["all"]),
            "reward_per_agent_step": mean(sums["reward"]),  # what PPO maximises
            # per degraded agent-step, for standard errors pooled over seeds
            "gain_values": gains, "miou_degraded_values": 100 * np.asarray(sums["deg"], float),
            "run_values": np.asarray(sums["run"], int),
            "step_values": np.asarray(sums["step"], int), "situations": situations,
            "kinds": kinds}


def evaluate_policies(names: list[str], env_config: dict, budgets: list[float | None],
                      episodes: int = 4, seeds: tuple[int, ...] = (0, 1, 2),
                      out: str | os.PathLike | None = None, progress: bool = True) -> dict:
    """Every policy at every budget over ``seeds``; writes results.json/.csv and
    pareto.png to ``out`` if given."""
    from main_env import swarm_perception_v0

    rows = []
    model = None
    total = len(names) * len(budgets) * len(seeds)
    bar = None
    for budget in budgets:
        cfg = {"split": "test", **env_config, "bandwidth_budget": budget}
        if model is not None:
            cfg["model"] = model
        env = swarm_perception_v0.parallel_env(**cfg)
        model = env.model  # one model (and one load) for every budget
        if bar is None:  # drawn once the first environment opened: a bad config errs first
            bar = tqdm(total=total, desc="eval policies", unit="run", disable=not progress)
        for name in names:
            policy = make_policy(name, env)
            per_seed = []
            table = env.outcomes
            hits0, misses0 = (table.hits, table.misses) if table is not None else (0, 0)
            t0 = time.perf_counter()
            for s in seeds:
                per_seed.append(run_episodes(policy, env, episodes, s))
                bar.update(1)
            row = {"policy": name, "budget_bytes": budget, "seeds": list(seeds),
                   "episodes_per_seed": episodes, "privileged": policy.privileged,
                   "seconds": time.perf_counter() - t0}
            if table is not None:  # scores looked up, and those that ran live MAIN
                row["table_hits"] = table.hits - hits0
                row["table_misses"] = table.misses - misses0
            for k in METRICS:
                vals = np.array([r[k] for r in per_seed], float)
                row[k] = float(np.nanmean(vals)) if np.isfinite(vals).any() else None
                row[k + "_std"] = float(np.nanstd(vals)) if np.isfinite(vals).any() else None
            row["agent_steps"] = int(sum(r["agent_steps"] for r in per_seed))
            runs = np.concatenate([r["run_values"] + i * episodes
                                   for i, r in enumerate(per_seed)])
            for k, field in (("gain", "gain_degraded_se"),
                             ("miou_degraded", "miou_degraded_se")):
                values = np.concatenate([r[f"{k}_values"] for r in per_seed])
                row[field] = _cluster_se(values, runs)
                row[field + "_steps"] = _se(values)
            row["episode_runs"] = len(seeds) * episodes
            row["situations"] = len({x for r in per_seed for x in r["situations"]})
            # each run's mean gain (every policy meets the same runs: paired comparisons)
            gains = np.concatenate([r["gain_values"] for r in per_seed])
            row["gain_per_run"] = [float(gains[runs == k].mean()) if (runs == k).any()
                                   else None for k in range(len(seeds) * episodes)]
            # each run's degradation kinds (its degraded drones', "+"-joined)
            row["degradation_per_run"] = [k for r in per_seed for k in r["kinds"]]
            row["degraded_agent_steps"] = int(sum(len(r["gain_values"]) for r in per_seed))
            row["gain_by_step"] = _by_step(gains, runs, np.concatenate(
                [r["step_values"] for r in per_seed]))
            rows.append(row)
        env.close()
    if bar is not None:
        bar.close()
    doc = {"env_config": {k: str(v) for k, v in env_config.items()}, "budgets": budgets,
           "episodes_per_seed": episodes, "seeds": list(seeds), "rows": rows}
    if out is not None:
        write_results(doc, Path(out))
    return doc


def _by_step(gains: np.ndarray, runs: np.ndarray, steps: np.ndarray) -> list[dict]:
    """Per step of the window (0 the first): the degraded agent-steps' mean gain there
    and its standard error over runs (what a memory learns shows as later steps gaining
    more than the first)."""
    out = []
    for k in range(int(steps.max()) + 1 if len(steps) else 0):
        at = steps == k
        out.append({"step": k, "degraded_agent_steps": int(at.sum()),
                    "gain": float(gains[at].mean()) if at.any() else None,
                    "gain_se": _cluster_se(gains[at], runs[at]) if at.any() else None})
    return out


def _se(values: np.ndarray) -> float | None:
    """Standard error of the mean over degraded agent-steps as if they were independent.
    Steps of one episode are correlated (the same drones, rectangles and views), so this
    is a lower bound on the uncertainty; None with fewer than two steps."""
    return float(np.std(values, ddof=1) / np.sqrt(len(values))) if len(values) > 1 else None


def _cluster_se(values: np.ndarray, clusters: np.ndarray) -> float | None:
    """Standard error of the mean of ``values`` with the episode run as the independent
    unit (the cluster-robust, linearised estimate: runs may hold different numbers of
    degraded steps). It is what the figure moves by from one set of seeds to another;
    None with fewer than two runs."""
    ids, inverse = np.unique(clusters, return_inverse=True)
    if len(ids) < 2:
        return None
    resid = np.bincount(inverse, weights=values - values.mean(), minlength=len(ids))
    c = len(ids)
    return float(np.sqrt(c / (c - 1) * np.sum(resid ** 2)) / len(values))


def settings(doc: dict) -> str:
    """One line saying how large the evaluation behind a table or figure is."""
    cfg = doc.get("env_config", {})
    steps = cfg.get("max_cycles", "None")
    steps = "full episodes" if steps in ("None", None) else f"{steps} steps each"
    deg = sorted({r.get("degraded_agent_steps") for r in doc["rows"]} - {None})
    return (f"{len(doc['seeds'])} seed(s) x {doc['episodes_per_seed']} test episode(s), "
            f"{steps}; {', '.join(map(str, deg)) or '?'} degraded agent-steps per policy; "
            + ("± is the standard error over episode runs" if any(
                "episode_runs" in r for r in doc["rows"])
               else "± is the standard error over those steps")
            + f"; {swarm_setting(cfg)}")


def swarm_setting(cfg: dict) -> str:
    """How an evaluation's swarm aligns what it receives, from its ``env_config`` (values
    as given, or as a results file holds them, as strings, a scenario's options beneath
    them): the paper's learned alignment, or a registered one with its pose noise and
    send mode."""
    import ast

    from main_env.env.config import DEFAULT_POSE_NOISE
    from main_env.env.scenarios import scenario
    from main_env.errors import ConfigError

    try:  # (a results file's scenario may be a user's, no longer importable)
        named = None if cfg.get("scenario") is None else scenario(cfg["scenario"])
    except ConfigError:
        named = None
    cfg = {**(named.config if named else {}), **cfg}

    def value(key):
        v = cfg.get(key)
        if isinstance(v, str):
            try:
                v = ast.literal_eval(v)
            except (ValueError, SyntaxError):  # a bare word: "pose", "needed"
                pass
        return v

    align = getattr(value("alignment"), "name", value("alignment")) or "learned"
    if align == "learned":
        return "alignment learned (the paper's MAIN)"
    metres, degrees = value("pose_noise") or DEFAULT_POSE_NOISE
    return (f"alignment {align}, pose noise {metres:g} m / {degrees:g} deg"
            + (", send needed" if value("send") == "needed" else ""))


def write_results(doc: dict, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "results.json", doc)
    keys = ["policy", "budget_bytes", *[k for m in METRICS for k in (m, m + "_std")],
            "gain_degraded_se", "miou_degraded_se", "gain_degraded_se_steps",
            "miou_degraded_se_steps", "agent_steps", "degraded_agent_steps", "episode_runs",
            "privileged", "table_hits", "table_misses"]
    tmp = out / ".results.tmp.csv"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(doc["rows"])
    os.replace(tmp, out / "results.csv")
    atomic_write_bytes(out / "pareto.png", pareto_png(doc))


def run_labels(docs: list[dict]) -> list[str]:
    """A short label per evaluation, naming the environment options in which they differ
    (``send=needed``, ``pose_noise=(2.0, 2.0)``; an option a run left at its default is
    shown with the default). Empty labels for a single run or for runs that do not differ."""
    from dataclasses import fields

    from main_env.env.config import EnvConfig

    defaults = {f.name: str(getattr(EnvConfig(), f.name)) for f in fields(EnvConfig)}
    configs = [{k: str(v) for k, v in d.get("env_config", {}).items()} for d in docs]
    keys = sorted({k for c in configs for k in c} - {"cache_mb"})
    differ = [k for k in keys
              if len({c.get(k, defaults.get(k, "-")) for c in configs}) > 1]
    return [", ".join(f"{k}={c.get(k, defaults.get(k, '-'))}" for k in differ)
            for c in configs]


def _short(policy: str) -> str:
    """A policy's name for a legend: a weights path shortened to its last two parts."""
    kind, _, path = policy.partition(":")
    return f"{kind}:{'/'.join(Path(path).parts[-2:])}" if path else policy


def pareto_png(doc: dict | list[dict], labels: list[str] | None = None) -> bytes:
    """IoU in the degraded region against MB received per agent per step (log x), one
    curve per policy across budgets, error bars over seeds. Several evaluations (a list,
    as ``main-env policy plot`` gives) share the axes: a policy keeps its colour and each
    evaluation gets its own marker, labelled by ``labels`` (default: the options in
    which the runs differ, ``run_labels``); runs with the same label are one series."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    docs = [doc] if isinstance(doc, dict) else list(doc)
    if labels is None:
        labels = run_labels(docs)
    if len(labels) != len(docs):
        raise ValueError(f"{len(labels)} labels for {len(docs)} evaluations")
    # Runs given the same label are one series (a policy and budget measured in two of
    # them is drawn once, from the first).
    series: dict[str, dict[tuple, dict]] = {}
    for d, run in zip(docs, labels, strict=True):
        rows = series.setdefault(run, {})
        for r in d["rows"]:
            rows.setdefault((r["policy"], r.get("budget_bytes")), r)
    fig, ax = plt.subplots(figsize=(6.4, 4.2) if len(series) == 1 else (9.6, 4.6), dpi=120)
    colours: dict[str, str] = {}
    markers = "osD^vP*X"
    for i, (run, rows_of) in enumerate(series.items()):
        by_policy: dict[str, list] = {}
        for r in rows_of.values():
            by_policy.setdefault(r["policy"], []).append(r)
        for name, rows in by_policy.items():
            rows = sorted(rows, key=lambda r: r["mb_per_agent_step"] or 0)
            x = [max(r["mb_per_agent_step"] or 0, 1e-4) for r in rows]
            y = [r["miou_degraded"] for r in rows]
            e = [r.get("miou_degraded_se") or 0.0 for r in rows]
            label = _short(name) + (" (privileged)" if rows[0].get("privileged") else "")
            if run:
                label += f" [{run}]"
            line = ax.errorbar(x, y, yerr=e, marker=markers[i % len(markers)], capsize=3,
                               label=label, color=colours.get(name),
                               linestyle="-" if i == 0 else "--")
            colours.setdefault(name, line[0].get_color())
    ax.set_xscale("log")
    ax.set_xlabel("MB received per agent per step (log)")
    ax.set_ylabel("mIoU in the degraded region (%)")
    ax.grid(alpha=0.3)
    if len(series) == 1:
        ax.legend(fontsize=8)
    else:  # the runs' labels are long: beside the axes
        ax.legend(fontsize=6.5, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    swarms = sorted({swarm_setting(d.get("env_config", {})) for d in docs})
    ax.set_title("IoU against bandwidth, per policy"
                 + (f" ({swarms[0]})" if len(swarms) == 1 else ""), fontsize=9)
    notes = list(dict.fromkeys(settings(d) for d in docs))
    fig.text(0.01, 0.01, "; ".join(notes).replace("±", "error bars:"), fontsize=6.5,
             color="0.3", wrap=True)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def markdown(doc: dict) -> str:
    lines = [settings(doc) + ".", "",
             "| policy | budget (bytes) | mIoU degraded | gain | mIoU all | MB/agent/step | "
             "links | who acc. | clean ask |", "|---|---|---|---|---|---|---|---|---|"]

    def f(v, p=2):
        return "-" if v is None or v != v else f"{v:.{p}f}"

    for r in doc["rows"]:
        g = r.get
        lines.append(f"| {r['policy']} | {g('budget_bytes') or 'none'} | "
                     f"{f(g('miou_degraded'))} ± {f(g('miou_degraded_se'))} | "
                     f"{f(g('gain_degraded'))} ± {f(g('gain_degraded_se'))} | "
                     f"{f(g('miou_all'))} | "
                     f"{f(g('mb_per_agent_step'), 4)} | {f(g('links_per_agent_step'))} | "
                     f"{f(g('who_accuracy'), 1)} | {f(g('clean_ask_rate'), 1)} |")
    return "\n".join(lines) + "\n"


def load_results(path: str | os.PathLike) -> dict:
    """A ``results.json`` of ``evaluate_policies`` (or its folder), checked for what a
    table or figure reads; anything else raises ``ConfigError`` naming what it lacks."""
    from main_env.errors import ConfigError

    given, path = path, Path(path)
    path = path / "results.json" if path.is_dir() else path
    want = "expected a results.json written by `main-env policy eval`"
    if not path.is_file():
        raise ConfigError(f"{given}: no such results file ({want}, or its folder)")
    try:
        doc = json.loads(path.read_text())
    except (UnicodeDecodeError, ValueError) as e:
        raise ConfigError(f"{path}: not JSON ({e}); {want}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("rows"), list):
        raise ConfigError(f"{path}: no 'rows' list; {want}")
    lacks = [k for k in ("seeds", "episodes_per_seed") if k not in doc]
    if lacks:
        raise ConfigError(f"{path}: no {', '.join(lacks)}; {want}")
    for r in doc["rows"]:
        lacks = [k for k in ("policy", "miou_degraded", "mb_per_agent_step")
                 if not isinstance(r, dict) or k not in r]
        if lacks:
            raise ConfigError(f"{path}: a row lacks {', '.join(lacks)}; expected rows of "
                              f"`main-env policy eval` (a table's transcribed figures "
                              f"cannot be drawn)")
    return doc
