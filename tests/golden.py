"""The golden trace: what every scenario's ParallelEnv and BatchedSwarm give, live and on
an outcome table, for fixed seeds and actions on the ``tiny`` dataset, as fingerprints.

Every step's sections (observations, rewards, infos, privileged records) are reduced to
two fingerprints: the sha256 of their integer, boolean and byte arrays (exact), and four
statistics of their float values (count, sum, a fixed random projection, the largest
magnitude), compared with a tolerance that admits float summation order and nothing a
real change would give. ``tests/test_golden.py`` replays it; a refactor of the
environment that changes any number fails it.

    python tests/golden.py record tests/golden/trace.json   # writes the trace
"""

# ruff: noqa: I001  (main_env first: its thread default must be set before torch loads)
from __future__ import annotations

import main_env  # noqa: F401

import argparse
import hashlib
import json
import os
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch

from main_env import swarm_perception_v0 as sp
from main_env.env.batched import BatchedSwarm
from main_env.env.outcomes import build_outcomes
from main_env.env.scenarios import SCENARIOS, ScenarioOverrideWarning

#: Every scenario, and the paper's unregistered swarm (None).
NAMES = [None, *SCENARIOS]

#: The small swarm every trace flies: 3 drones, the test split's one episode, windows of
#: 3 steps at random starts, two episodes per run.
CONFIG = {"num_drones": 3, "split": "test", "max_cycles": 3, "random_start": True,
          "degradation_pool": 2, "pose_noise_pool": 2}
EPISODES = 2
COPIES = 2
SEED = 5


def config(name: str | None) -> dict:
    cfg = dict(CONFIG)
    if name is not None:
        cfg["scenario"] = name
    if name == "contention":
        cfg["degraded_agents"] = 3  # (its own value; three drones, all dirty)
    return cfg


def _leaves(x, path: str, out: list) -> None:
    if isinstance(x, dict):
        for k in sorted(x, key=str):
            _leaves(x[k], f"{path}/{k}", out)
    elif isinstance(x, (list, tuple)):
        for i, v in enumerate(x):
            _leaves(v, f"{path}/{i}", out)
    else:
        out.append((path, x))


def fingerprint(section) -> dict:
    """{"exact": sha256 (its first 16 hex digits) of the integer / bool / byte leaves and
    every leaf's path, dtype and shape; "floats": [count, sum, projection, max |x|] of the
    float leaves}."""
    leaves: list = []
    _leaves(section, "", leaves)
    h = hashlib.sha256()
    floats = []
    for path, v in leaves:
        if isinstance(v, str) or v is None:
            h.update(f"{path}={v!r};".encode())
            continue
        a = np.asarray(v)
        h.update(f"{path}:{a.dtype.kind}{a.shape};".encode())
        if a.dtype.kind == "f":
            floats.append(a.astype(np.float64).ravel())
        else:
            h.update(np.ascontiguousarray(a).tobytes())
    f = np.concatenate(floats) if floats else np.zeros(0)
    finite = np.nan_to_num(f, nan=-7.0, posinf=1e6, neginf=-1e6)
    w = np.random.default_rng(0).uniform(-1, 1, len(f))
    return {"exact": h.hexdigest()[:16],
            "floats": [len(f), float(finite.sum()), float((finite * w).sum()),
                       float(np.abs(finite).max()) if len(f) else 0.0]}


def actions(rng: np.random.Generator, n: int, shape: tuple) -> np.ndarray:
    return rng.integers(0, 2, shape + (n - 1,))


def parallel_run(cfg: dict) -> list:
    env = sp.parallel_env(**cfg)
    rng = np.random.default_rng(SEED)
    trace = []
    for e in range(EPISODES):
        obs, infos = env.reset(seed=SEED if e == 0 else None)
        trace.append({"reset": fingerprint({"obs": obs, "infos": infos}),
                      "privileged": fingerprint({a: env.privileged(a) for a in env.agents})})
        while env.agents:
            act = {a: b for a, b in zip(env.agents, actions(rng, env.n, (env.n,)),
                                        strict=True)}
            agents = list(env.agents)
            obs, rew, term, trunc, infos = env.step(act)
            trace.append({"obs": fingerprint(obs), "rewards": fingerprint(rew),
                          "done": fingerprint([term, trunc]), "infos": fingerprint(infos),
                          "privileged": fingerprint({a: env.privileged(a) for a in agents}),
                          "state": fingerprint(env.state())})
    env.close()
    return trace


def batched_run(cfg: dict) -> list:
    venv = BatchedSwarm(copies=COPIES, seed=SEED, **cfg)
    rng = np.random.default_rng(SEED)
    obs = venv.reset()
    trace = [{"reset": fingerprint({"obs": obs, "infos": venv.reset_infos}),
              "privileged": fingerprint(venv.privileged)}]
    for _ in range(EPISODES * cfg["max_cycles"] + 1):  # one step past an autoreset
        obs, rew, term, trunc, infos = venv.step(actions(rng, venv.n, (COPIES, venv.n)))
        trace.append({"obs": fingerprint(obs), "rewards": fingerprint(rew),
                      "done": fingerprint([term, trunc]), "infos": fingerprint(infos),
                      "reset_infos": fingerprint(venv.reset_infos),
                      "privileged": fingerprint(venv.privileged)})
    venv.close()
    return trace


def traces(data, model, table_dir: Path) -> dict:
    """{run name: [step fingerprints]} for every scenario, both environments, live and
    on a table built here."""
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ScenarioOverrideWarning)
        for name in NAMES:
            cfg = dict(config(name), data=data, model=model)
            root = table_dir / str(name)
            build_outcomes(root, sp.parallel_env(**cfg), splits=("test",), progress=False)
            tabled = dict(cfg, outcomes=root, strict_outcomes=True)
            for kind, c in (("live", cfg), ("table", tabled)):
                out[f"{name}/parallel/{kind}"] = parallel_run(c)
                out[f"{name}/batched/{kind}"] = batched_run(c)
    return out


def model_for_trace():
    """The conftest's random-weight lite MAIN (seeded)."""
    from main_env.models.variants import build_model

    torch.manual_seed(0)
    return build_model("main", "lite").eval()


def close(want: list, got: list, rtol: float = 1e-6, atol: float = 1e-6) -> bool:
    return want[0] == got[0] and np.allclose(got[1:], want[1:], rtol=rtol, atol=atol)


def compare(want: dict, got: dict) -> list[str]:
    """Every run, step and section where ``got`` departs from ``want``."""
    bad = []
    if sorted(want) != sorted(got):
        bad.append(f"runs differ: {sorted(set(want) ^ set(got))}")
    for run in sorted(set(want) & set(got)):
        if len(want[run]) != len(got[run]):
            bad.append(f"{run}: {len(got[run])} steps, trace has {len(want[run])}")
            continue
        for i, (w, g) in enumerate(zip(want[run], got[run], strict=True)):
            for section in sorted(set(w) | set(g)):
                a, b = w.get(section), g.get(section)
                if a is None or b is None or a["exact"] != b["exact"] or not close(
                        a["floats"], b["floats"]):
                    bad.append(f"{run} step {i} {section}: {b} != trace {a}")
    return bad


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=["record"])
    ap.add_argument("out")
    args = ap.parse_args()
    from main_env.data.generate import generate, preset_config

    with tempfile.TemporaryDirectory() as tmp:
        os.environ["MAIN_ENV_CACHE"] = str(Path(tmp) / "cache")
        root = Path(tmp) / "tiny"
        generate(root, preset_config("tiny"), seed=0, workers=1, progress=False)
        got = traces(root, model_for_trace(), Path(tmp) / "tables")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = out.with_suffix(".tmp")
    tmp_out.write_text(json.dumps(got, separators=(",", ":"), sort_keys=True) + "\n")
    os.replace(tmp_out, out)
    sys.stdout.write(f"{len(got)} runs, {sum(len(v) for v in got.values())} steps -> "
                     f"{out}\n")


if __name__ == "__main__":
    main()
