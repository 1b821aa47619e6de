"""Steps at RL speed: an outcome table, stepped by ``BatchedSwarm``, against mpe2.

On the demo preset's test split with the shipped MAIN, an outcome table is built (pool 1,
one degraded drone: the lookup cost does not depend on the pool; the build's cost per
segmentation does not either, so the full table's build time is that figure times its
segmentation count, reported too). Measured in one run: random-action stepping with the
table (``BatchedSwarm`` at several copy counts; the ParallelEnv with the table) and
mpe2 1.1's ``simple_spread_v3`` (N = 6); SB3's PPO (``SwarmVecEnv``, images at full
size and pooled 4 x 4 as ``policy train`` now defaults to) and the single-file PPO
(``examples/ppo_who2ask.py``) end to end (rollouts and updates) on the table.
"""

from __future__ import annotations

import importlib.util
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.bench_env import _loop, bench_simple_spread, reference_env

HERE = Path(__file__).resolve().parent


def _table(data, pool: int) -> tuple[Path, dict]:
    """The benchmark's table in the user cache (built once per MAIN and dataset)."""
    from main_env import swarm_perception_v0 as sp
    from main_env.data.generate import cache_dir
    from main_env.env.outcomes import build_outcomes
    from main_env.env.precompute import model_fingerprint

    env = sp.parallel_env(data=data, degradation_pool=pool, split="test")
    root = cache_dir() / "bench" / f"outcomes-test-pool{pool}-{model_fingerprint(env.model)[:12]}"
    counts = build_outcomes(root, env, splits=("test",), progress=False)
    size = sum(f.stat().st_size for f in root.iterdir())
    # the build's own record (a table built by an earlier run is reused)
    return root, {"bytes": size, **counts, **_table_cost(root)}


def _table_cost(root: Path) -> dict:
    """What building the table at ``root`` took: distinct segmentations and seconds,
    summed over the finished episodes' records (a table built by an earlier run says
    what that run spent)."""
    from main_env.files import read_json

    segs = secs = 0.0
    for meta in root.glob("*.outcomes.json"):
        info = read_json(meta)
        segs += info.get("segmentations", 0)
        secs += info.get("build_seconds", 0.0)
    return {"segmentations": int(segs), "build_seconds": secs}


def _batched(config: dict, copies: int, steps: int) -> float:
    from main_env.env.batched import BatchedSwarm

    venv = BatchedSwarm(copies, seed=0, **config)
    venv.reset()
    n = venv.n
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 2, (steps, copies, n, n - 1))
    for a in actions[:10]:  # first touches: memory maps, frame reads
        venv.step(a)
    rates = []
    for _ in range(3):  # the median of three rounds: one round moves by up to 20 %
        t0 = time.perf_counter()
        for a in actions:
            venv.step(a)
        rates.append(steps * copies * n / (time.perf_counter() - t0))
    assert venv.live_steps == 0, "the table did not answer every step"
    return float(np.median(rates))


def _image_floor(config: dict, copies: int, steps: int) -> float:
    """Agent-steps/s if a batched step did nothing but write its observation's images:
    one gather of ``copies`` x N recorded frames into the (copies, N, H, W, 3) array a
    step returns, the step's least memory traffic (its ceiling on this machine)."""
    from main_env import swarm_perception_v0 as sp

    env = sp.parallel_env(**config)
    env.reset(seed=0)
    frames = np.concatenate([env.world.rgb(t) for t in range(env.world.t0,
                                                            env.world.t0 + 8)])
    n = env.n
    out = np.empty((copies, n) + frames.shape[1:], np.uint8)
    picks = np.random.default_rng(0).integers(0, len(frames), (steps, copies, n))
    for idx in picks[:5]:
        np.take(frames, idx, axis=0, out=out)
    rates = []
    for _ in range(3):
        t0 = time.perf_counter()
        for idx in picks:
            np.take(frames, idx, axis=0, out=out)
        rates.append(steps * copies * n / (time.perf_counter() - t0))
    return float(np.median(rates))


def _sb3_ppo(config: dict, timesteps: int, image_downsample: int) -> float:
    from stable_baselines3 import PPO

    from main_env.wrappers.sb3 import SwarmVecEnv
    from policies.sb3 import policy_kwargs

    venv = SwarmVecEnv(config, copies=16, seed=0, image_downsample=image_downsample)
    model = PPO("MultiInputPolicy", venv, n_steps=32, batch_size=512, n_epochs=4,
                gamma=0.9, policy_kwargs=policy_kwargs(), verbose=0, seed=0, device="cpu")
    t0 = time.perf_counter()
    model.learn(timesteps)
    return model.num_timesteps / (time.perf_counter() - t0)


def _single_file_ppo(config: dict, timesteps: int, out: Path) -> float:
    spec = importlib.util.spec_from_file_location("ppo_who2ask",
                                                  HERE.parent / "examples" / "ppo_who2ask.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # (its dataclass looks its module up)
    spec.loader.exec_module(mod)
    args = mod.Args(out=str(out), data=config["data"], outcomes=str(config["outcomes"]),
                    degradation_pool=config["degradation_pool"], copies=16,
                    total_steps=timesteps, eval_episodes=1, tensorboard=False,
                    train_split="test")  # the split the benchmark's table holds
    t0 = time.perf_counter()
    metrics = mod.main(args)
    return metrics["agent_steps"] / (time.perf_counter() - t0)


def run(quick: bool = False, data=None) -> dict:
    import tempfile

    from main_env.data.generate import ensure_preset

    data = data or str(ensure_preset("demo"))
    pool = 1
    root, build = _table(data, pool)
    config = {"data": data, "split": "test", "degradation_pool": pool, "outcomes": str(root)}
    steps = 20 if quick else 200
    out = {"table": {**build, "root": str(root)}}
    out["simple_spread"] = bench_simple_spread(500 if quick else 4000)
    ref = out["simple_spread"]["agent_steps_per_s"]
    for copies in (16, 64):
        rate = _batched(config, copies, steps)
        out[f"batched_{copies}"] = {"agent_steps_per_s": rate, "vs_simple_spread": rate / ref}
    rate = _image_floor(config, 64, steps)
    out["image_floor_64"] = {"agent_steps_per_s": rate, "vs_simple_spread": rate / ref}
    from main_env import swarm_perception_v0 as sp

    env = sp.parallel_env(**config)
    _loop(env, 10, 0)
    # the first pass reads each frame from the dataset; later passes are the figure
    n, seconds = _loop(env, steps, 1)
    out["parallel_env_first_pass"] = {"agent_steps_per_s": n / seconds,
                                      "vs_simple_spread": n / seconds / ref}
    # rounds of the reference and of the env taken in turn, so that a slower spell of the
    # machine falls on both sides of a round's ratio; the median round
    ref_env = reference_env(6)[0]
    rounds = []
    for _ in range(5):
        n_ref, s_ref = _loop(ref_env, 5 * steps, 0)
        n, seconds = _loop(env, steps, 1)
        rounds.append((n / seconds, n / seconds / (n_ref / s_ref)))
    rate, ratio = rounds[int(np.argsort([r[1] for r in rounds])[len(rounds) // 2])]
    out["parallel_env"] = {"agent_steps_per_s": rate, "vs_simple_spread": ratio,
                           "rounds": rounds}
    ts = 2048 if quick else 24_576
    for pool in (1, 4):  # full-size images (the first policies' layout); train_ppo's default
        out[f"sb3_ppo_pool{pool}"] = {"agent_steps_per_s": _sb3_ppo(config, ts, pool),
                                      "timesteps": ts, "image_downsample": pool}
    with tempfile.TemporaryDirectory() as tmp:
        out["single_file_ppo"] = {"agent_steps_per_s": _single_file_ppo(
            config, ts, Path(tmp)), "timesteps": ts}
    return out


def summary(r: dict) -> list[str]:
    t = r["table"]
    if t["segmentations"]:
        per = t["build_seconds"] / t["segmentations"]
        built = (f"built in {t['build_seconds']:.0f} s ({t['segmentations']} segmentations, "
                 f"{per * 1e3:.1f} ms each)")
    else:
        built = "built before build times were recorded"
    lines = [
        f"| outcome table, demo test split, pool 1 | {built}, {t['bytes'] / 1e6:.1f} MB |",
        f"| mpe2 simple_spread_v3, N=6, random | "
        f"{r['simple_spread']['agent_steps_per_s']:.0f} agent-steps/s |"]
    rates = {"batched_16": "batched 16 on the table, random",
             "batched_64": "batched 64 on the table, random",
             # the memory traffic alone, a ceiling on batched 64
             "image_floor_64": "64 copies' observation images gathered, nothing else "
                               "(a batched step's least memory traffic)",
             "parallel_env_first_pass": "parallel env on the table, random, first pass "
                                        "(each frame read from the dataset)",
             "parallel_env": "parallel env on the table, random (the median of 5 rounds, "
                             "each beside its own mpe2 round)"}
    lines += [f"| {label} | {r[k]['agent_steps_per_s']:.0f} agent-steps/s = "
              f"{r[k]['vs_simple_spread']:.2f}x mpe2 |"
              for k, label in rates.items() if k in r]
    lines += [f"| SB3 PPO on the table (16 copies, rollouts + updates), images "
              f"{'full size' if p == 1 else f'pooled {p} x {p}'} | "
              f"{r[f'sb3_ppo_pool{p}']['agent_steps_per_s']:.0f} agent-steps/s |"
              for p in (1, 4) if f"sb3_ppo_pool{p}" in r]
    lines += [
              f"| examples/ppo_who2ask.py on the table | "
              f"{r['single_file_ppo']['agent_steps_per_s']:.0f} agent-steps/s |"]
    return lines
