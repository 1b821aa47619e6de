"""Environment speed: agent-steps per second with random actions, N = 6.

Cold: a fresh environment (empty caches) walks episodes once, so every encoder output,
alignment and decode is computed. Warm: the same environment walks the same episodes
again with the same seeded actions, so everything comes from its caches (what RL training
over a recorded dataset sees after the first pass). Both are measured in the same process
as PettingZoo's reference ``mpe2`` ``simple_spread_v3`` (N = 6) random-action loop, and the
ratios are taken within this run. Also: the cold step cost for N = 2..6.
"""

from __future__ import annotations

import time

import numpy as np


def _loop(env, steps: int, seed: int) -> tuple[int, float]:
    """Run ``steps`` parallel steps (resetting as needed); (agent-steps, seconds)."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    spaces = {a: env.action_space(a) for a in env.possible_agents}
    agent_steps = 0
    t0 = time.perf_counter()
    for _ in range(steps):
        if not env.agents:
            env.reset()
        acts = {}
        for a in env.agents:
            sp = spaces[a]
            acts[a] = (rng.integers(0, 2, sp.nvec.shape) if hasattr(sp, "nvec")
                       else int(rng.integers(sp.n)))
        env.step(acts)
        agent_steps += len(acts)
    return agent_steps, time.perf_counter() - t0


#: The reference every figure here was measured against: mpe2 1.1's ``simple_spread_v3``
#: (the ``bench`` extra pins ``mpe2>=1.1,<1.2``; mpe2 1.2 renamed it ``simple_spread_v4``
#: and changed how a success on the last cycle ends an episode).
REFERENCE = "simple_spread_v3"


def reference_env(num_agents: int = 6):
    """mpe2's ``simple_spread_v3`` parallel env (N agents, 25 cycles) and mpe2's version;
    ImportError naming the pin when the installed mpe2 has no such module."""
    import importlib
    import importlib.metadata

    try:
        version = importlib.metadata.version("mpe2")
    except importlib.metadata.PackageNotFoundError:
        raise ImportError("the speed reference needs mpe2: pip install -e '.[bench]'") from None
    try:
        mod = importlib.import_module(f"mpe2.{REFERENCE}")
    except ImportError:
        raise ImportError(f"mpe2 {version} has no {REFERENCE} (1.2 renamed it); the "
                          f"measured reference is mpe2 1.1: pip install 'mpe2>=1.1,<1.2'"
                          ) from None
    return mod.parallel_env(N=num_agents, max_cycles=25), version


def bench_simple_spread(steps: int = 2000) -> dict:
    env, version = reference_env(6)
    n, sec = _loop(env, steps, 0)
    return {"agent_steps": n, "seconds": sec, "agent_steps_per_s": n / sec,
            "reference": f"mpe2 {version} {REFERENCE}"}


def bench_swarm(data, steps: int = 60, num_drones: int = 6, model=None) -> dict:
    from main_env import swarm_perception_v0

    env = swarm_perception_v0.parallel_env(data=data, model=model, num_drones=num_drones,
                                           cache_mb=1024)
    n, cold = _loop(env, steps, 0)
    n2, warm = _loop(env, steps, 0)  # same seed: same episodes, same actions
    return {"num_drones": num_drones, "agent_steps": n, "cold_seconds": cold,
            "cold_agent_steps_per_s": n / cold, "warm_seconds": warm,
            "warm_agent_steps_per_s": n2 / warm, "perception": dict(env.perception.counts),
            "cache": env.perception.cache.stats()}


def bench_precomputed(data, steps: int = 64, num_drones: int = 6) -> dict:
    """Cold steps with and without a precomputed alignment store (test split, pool 1):
    the store leaves encodes and decodes on line and removes every alignment."""
    import tempfile

    from main_env import swarm_perception_v0
    from main_env.env.precompute import precompute

    cfg = {"data": data, "num_drones": num_drones, "split": "test", "degradation_pool": 1,
           "cache_mb": 1024}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        counts = precompute(tmp, swarm_perception_v0.parallel_env(**cfg), splits=("test",),
                            progress=False)
        made = time.perf_counter() - t0
        plain = swarm_perception_v0.parallel_env(**cfg)
        n, cold = _loop(plain, steps, 0)
        stored = swarm_perception_v0.parallel_env(**cfg, precomputed=tmp)
        n2, warm = _loop(stored, steps, 0)
    return {"pairs": counts["pairs"], "precompute_seconds": made,
            "cold_agent_steps_per_s": n / cold, "precomputed_agent_steps_per_s": n2 / warm,
            "aligned_with_store": stored.perception.counts["aligned"],
            "aligned_without": plain.perception.counts["aligned"]}


#: The alignments (and send modes) whose cold stepping ``bench_alignments`` compares.
ALIGNMENT_MODES = ({"alignment": "learned"}, {"alignment": "pose"},
                   {"alignment": "pose", "send": "needed"}, {"alignment": "pose+learned"})


def bench_alignments(data, steps: int = 64, num_drones: int = 6) -> dict:
    """Cold stepping (a fresh environment, random requests, no store or table) of each
    alignment in ``ALIGNMENT_MODES``, at the default pose noise, in one run."""
    from main_env import swarm_perception_v0

    out = {}
    model = None
    for mode in ALIGNMENT_MODES:
        env = swarm_perception_v0.parallel_env(data=data, model=model, num_drones=num_drones,
                                               cache_mb=1024, **mode)
        model = env.model
        n, cold = _loop(env, steps, 0)
        name = mode["alignment"] + (f", send={mode['send']}" if "send" in mode else "")
        out[name] = {"agent_steps": n, "cold_seconds": cold,
                     "cold_agent_steps_per_s": n / cold,
                     "perception": dict(env.perception.counts)}
    return out


def run(quick: bool = False, data=None) -> dict:
    from main_env.data.generate import ensure_preset

    data = data or ensure_preset("demo", progress=False)
    spread = bench_simple_spread(300 if quick else 3000)
    ours = bench_swarm(data, steps=8 if quick else 64)
    scaling = {n: bench_swarm(data, steps=6 if quick else 24, num_drones=n)
               ["cold_agent_steps_per_s"] for n in (range(2, 7) if not quick else (2, 6))}
    return {
        "simple_spread_v3_agent_steps_per_s": spread["agent_steps_per_s"],
        "reference": spread["reference"],
        "swarm": ours,
        "warm_over_simple_spread": ours["warm_agent_steps_per_s"] / spread["agent_steps_per_s"],
        "cold_agent_steps_per_s_by_n": scaling,
        **({} if quick else {"precomputed": bench_precomputed(data, steps=64)}),
        "cold_by_alignment": bench_alignments(data, steps=8 if quick else 64),
    }


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2, default=str))


def summary(r: dict) -> list[str]:
    s = r["swarm"]
    by_n = ", ".join(f"N={n}: {v:.1f}" for n, v in r["cold_agent_steps_per_s_by_n"].items())
    return [
        f"| {r.get('reference', 'mpe2 simple_spread_v3')}, N=6, random actions | "
        f"{r['simple_spread_v3_agent_steps_per_s']:.0f} agent-steps/s |",
        f"| swarm_perception_v0, N=6, random actions, cold | "
        f"{s['cold_agent_steps_per_s']:.1f} agent-steps/s |",
        f"| swarm_perception_v0, N=6, random actions, warm | "
        f"{s['warm_agent_steps_per_s']:.0f} agent-steps/s "
        f"({r['warm_over_simple_spread']:.2f}x simple_spread in the same run) |",
        f"| swarm_perception_v0 cold, agent-steps/s by N | {by_n} |",
    ] + ([] if "precomputed" not in r else [
        f"| swarm_perception_v0, N=6, test split, pool 1: cold vs precomputed alignments | "
        f"{r['precomputed']['cold_agent_steps_per_s']:.1f} vs "
        f"{r['precomputed']['precomputed_agent_steps_per_s']:.1f} agent-steps/s "
        f"({r['precomputed']['pairs']} alignments precomputed in "
        f"{r['precomputed']['precompute_seconds']:.0f} s) |"])
