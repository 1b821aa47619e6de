"""Reliability promises (docs/reliability.md): bounded memory, no lost work under SIGKILL,
hostile inputs, fault injection and determinism across processes."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from main_env.cli import main
from main_env.data.store import Dataset
from main_env.errors import ActionError, CheckpointError, DatasetError
from main_env.models.checkpoint import load_checkpoint, save_checkpoint

HERE = Path(__file__).resolve().parent
CLI = [sys.executable, "-c", "import sys; from main_env.cli import main; sys.exit(main())"]


# ----------------------------------------------------------------- bounded memory
@pytest.mark.slow
def test_soak_memory_and_caches_stay_bounded(tiny_root):
    """5,000 agent-steps of random actions over some 140 episodes in a fresh process, under
    a 128 MB cache limit that must evict (asserted): in the slow group. It was 10,000
    steps until CI took 44 of its 45 minutes on a slow machine, 19 of them this soak; the
    documented 20,000-step soak is the measurement beside (docs/reliability.md)."""
    out = subprocess.run([sys.executable, str(HERE / "soak.py"), str(tiny_root),
                          "--agent-steps", "5000", "--cache-mb", "128", "--series", "1000"],
                         capture_output=True, text=True, timeout=3000)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["agent_steps"] >= 5000 and r["episodes"] > 125
    assert r["peak_cache_bytes"] <= r["cache_limit_bytes"]
    assert r["evictions"] > 0  # the bound was reached and enforced
    assert r["open_shards"] <= r["max_open_shards"]
    # Measured (docs/reliability.md): peak 1,555 MB, RSS between 563 and 1,183 MB and no
    # trend (2.8 GB before env.reset trimmed glibc's heap).
    # RSS swings by hundreds of MB with the allocator (a 10,000-step run here: 774 MB at
    # 1,000 steps, 1,241 MB near the end), so the checks are bounds, not a trend.
    assert r["peak_rss_mb"] < 1800, {k: v for k, v in r.items() if k != "series"}
    assert r["rss_end_mb"] < 1400, {k: v for k, v in r.items() if k != "series"}


# ----------------------------------------------------------------- no lost work
def _kill_when(cmd: list[str], ready, timeout: float = 600) -> bool:
    """Start ``cmd``; SIGKILL it as soon as ``ready()``. False if it finished first."""
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.monotonic()
    try:
        while p.poll() is None:
            if ready():
                p.send_signal(signal.SIGKILL)
                p.wait()
                return True
            if time.monotonic() - t0 > timeout:
                raise AssertionError(f"{cmd} neither finished nor became ready")
            time.sleep(0.02)
        return False
    finally:
        if p.poll() is None:
            p.kill()


@pytest.mark.parametrize("shards", [1, 3])
def test_killed_generation_resumes_to_the_same_bytes(tiny_root, tmp_path, shards):
    out = tmp_path / "gen"
    cmd = CLI + ["dataset", "generate", "--out", str(out), "--preset", "tiny", "--workers",
                 "1", "--quiet"]
    killed = _kill_when(cmd, lambda: len(list(out.glob("episode_*.npz"))) >= shards)
    assert killed, "generation finished before the kill point"
    with pytest.raises(DatasetError, match="incomplete|manifest"):
        Dataset(out)  # never read as complete
    assert main(cmd[3:]) == 0
    want = json.loads((tiny_root / "manifest.json").read_text())
    got = json.loads((out / "manifest.json").read_text())
    assert [e["sha256"] for e in got["episodes"]] == [e["sha256"] for e in want["episodes"]]
    assert main(["dataset", "verify", str(out)]) == 0
    assert not list(out.glob(".*tmp"))  # no temporary left behind


def test_killed_model_training_resumes_to_the_same_weights(tiny_root, tmp_path):
    args = ["model", "train", "--variant", "main", "--split", "cross", "--data",
            str(tiny_root), "--iterations", "6", "--batch-size", "2", "--checkpoint-every",
            "2", "--quiet"]
    meta = tmp_path / "killed.json"

    def after_first_checkpoint():
        try:
            return json.loads(meta.read_text())["iteration"] >= 2
        except (OSError, ValueError, KeyError):
            return False

    assert _kill_when(CLI + args + ["--out", str(tmp_path / "killed")],
                      after_first_checkpoint)
    state = tmp_path / "killed.train.pt"
    try:
        at_kill = {"checkpoint": json.loads(meta.read_text()).get("iteration")}
    except (OSError, ValueError):
        at_kill = {"checkpoint": "unreadable"}
    at_kill["state"] = (torch.load(state, weights_only=True)["iteration"] if state.exists()
                        else None)
    assert main(args + ["--out", str(tmp_path / "killed")]) == 0
    assert main(args + ["--out", str(tmp_path / "straight")]) == 0
    a = load_checkpoint(tmp_path / "killed", "main", "lite")[0].state_dict()
    b = load_checkpoint(tmp_path / "straight", "main", "lite")[0].state_dict()
    differ = [k for k in a if not torch.equal(a[k], b[k])]
    # (failed once in a full run and never on a rerun: say where the kill fell and what
    # differs, should it recur)
    assert not differ, (at_kill, differ[:8], len(differ))


@pytest.mark.slow
def test_killed_policy_training_continues_from_its_checkpoint(tiny_root, tmp_path):
    out = tmp_path / "ppo"
    args = ["policy", "train", "--algo", "ppo", "--data", str(tiny_root), "--num-drones",
            "2", "--copies", "1", "--max-cycles", "4", "--timesteps", "384", "--save-every",
            "128", "--out", str(out), "--quiet"]

    def after_first_save():
        try:
            return json.loads((out / "run.json").read_text())["timesteps"] >= 128
        except (OSError, ValueError, KeyError):
            return False

    assert _kill_when(CLI + args, after_first_save)
    saved = json.loads((out / "run.json").read_text())["timesteps"]
    assert main(args) == 0
    run = json.loads((out / "run.json").read_text())
    assert run["timesteps"] >= 384 and run["resumed_from"] >= saved > 0
    assert (out / "policy.safetensors").exists()


# ----------------------------------------------------------------- hostile inputs
def _snapshot(env) -> tuple:
    return (env.world.t, tuple(env.agents), env.state().tobytes(),
            json.dumps(env.np_random.bit_generator.state, default=str))


_junk = st.one_of(
    st.integers(-3, 3), st.floats(allow_nan=True), st.none(), st.text(max_size=3),
    st.lists(st.integers(-2, 3), max_size=4).map(np.array),
    st.lists(st.floats(allow_nan=True), min_size=2, max_size=2).map(np.array),
    st.lists(st.integers(0, 1), min_size=2, max_size=2).map(lambda v: np.array(v, np.int8)),
    st.lists(st.integers(0, 1), min_size=2, max_size=2).map(np.array),  # valid
)


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_random_and_malformed_actions(make, data):
    env, ref = make(num_drones=3, max_cycles=3), make(num_drones=3, max_cycles=3)
    env.reset(seed=0)
    ref.reset(seed=0)
    for _ in range(3):
        if not env.agents:
            break
        names = data.draw(st.lists(st.sampled_from(env.agents + ["drone_7", "x"]),
                                   unique=True, max_size=4))
        acts = {a: data.draw(_junk) for a in names}
        before = _snapshot(env)
        try:
            out = env.step(acts)
        except ActionError as e:
            assert str(e)  # a message naming what was wrong
            assert _snapshot(env) == before
            continue
        assert _snapshot(ref) == before
        want = ref.step(acts)
        assert json.dumps(out, default=repr, sort_keys=True) == json.dumps(
            want, default=repr, sort_keys=True)


@pytest.fixture
def data_copy(tiny_root, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(tiny_root, dst)
    return dst


def _read_everything(root: Path) -> None:
    ds = Dataset(root)
    for ep in ds.episodes:
        for t in range(ep.num_steps):
            ep.timestep(t)


@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(how=st.sampled_from(["flip", "truncate", "zero"]), where=st.floats(0.0, 0.999),
       episode=st.integers(0, 3))
def test_corrupted_shards_raise_dataset_error(data_copy, how, where, episode):
    shard = data_copy / f"episode_{episode:04d}.npz"
    original = shard.read_bytes()
    try:
        blob = bytearray(original)
        i = int(where * len(blob))
        if how == "flip":
            blob[i] ^= 0xFF
        elif how == "truncate":
            blob = blob[:i]
        else:
            blob[i:i + 64] = bytes(len(blob[i:i + 64]))
        if bytes(blob) == original:
            return
        shard.write_bytes(bytes(blob))
        with pytest.raises(DatasetError, match=shard.name):
            _read_everything(data_copy)
    finally:
        shard.write_bytes(original)


_MUTATIONS = st.sampled_from(["delete", "retype", "truncate", "garbage", "episode_field"])


@settings(max_examples=30, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(how=_MUTATIONS, key=st.integers(0, 100), value=st.one_of(
    st.none(), st.integers(-5, 10**6), st.text(max_size=4), st.lists(st.integers(), max_size=2)))
def test_hand_edited_manifests_never_crash_the_reader(data_copy, how, key, value):
    path = data_copy / "manifest.json"
    original = path.read_text()
    doc = json.loads(original)
    try:
        if how in ("truncate", "garbage"):
            text = original[:key * len(original) // 101] if how == "truncate" else "{]" + original
        else:
            target = doc["episodes"][key % len(doc["episodes"])] if how == "episode_field" \
                else doc
            name = sorted(target)[key % len(target)]
            if how == "delete":
                del target[name]
            else:
                target[name] = value
            text = json.dumps(doc)
        path.write_text(text)
        try:
            _read_everything(data_copy)  # a harmless edit may still read
        except DatasetError as e:
            assert "manifest" in str(e) or str(data_copy) in str(e) or ".npz" in str(e)
    finally:
        path.write_text(original)


def test_broken_checkpoints_raise_checkpoint_error(model, tmp_path):
    stem = tmp_path / "ckpt"
    save_checkpoint(stem, model, {})
    weights, meta = stem.with_suffix(".safetensors"), stem.with_suffix(".json")
    good_w, good_m = weights.read_bytes(), meta.read_text()
    cases = {
        "flipped weights": lambda: weights.write_bytes(good_w[:100] + bytes([good_w[100] ^ 1])
                                                       + good_w[101:]),
        "truncated weights": lambda: weights.write_bytes(good_w[:len(good_w) // 2]),
        "truncated metadata": lambda: meta.write_text(good_m[:len(good_m) // 2]),
        "metadata not an object": lambda: meta.write_text("[1, 2]"),
        "another variant": lambda: meta.write_text(good_m.replace('"main"', '"inpainting"')),
        "missing weights": lambda: weights.unlink(),
        "a pickle instead": lambda: weights.write_bytes(b"\x80\x04K\x01."),
    }
    for breaks in cases.values():
        weights.write_bytes(good_w)
        meta.write_text(good_m)
        breaks()
        with pytest.raises(CheckpointError):
            load_checkpoint(stem, "main", "lite")


def test_shards_are_plain_zips_of_npy_members(tiny_root):
    # Nothing is unpickled: every member is .npy, read with allow_pickle=False.
    for shard in tiny_root.glob("episode_*.npz"):
        with zipfile.ZipFile(shard) as z:
            assert all(n.endswith(".npy") for n in z.namelist())
        with np.load(shard, allow_pickle=False) as f:
            for name in f.files[:3]:
                f[name]


# ----------------------------------------------------------------- fault injection
@pytest.mark.parametrize("faults", [
    {"drop_prob": 1.0}, {"drop_prob": 0.5}, {"latency_steps": 3},
    {"faulty_drones": (1, 2), "fault_kind": "nan"},
    {"faulty_drones": (0, 3, 4), "fault_kind": "zero"},
    {"bandwidth_budget": 0}, {"swarm_budget": 0},
    {"drop_prob": 0.3, "latency_steps": 2, "faulty_drones": (5,), "bandwidth_budget": 4e5},
])
def test_faults_run_to_the_end_with_exact_accounting(make, faults):
    env = make(degraded_agents=[0, 1], **faults)
    for episode in range(2):
        env.reset(seed=episode)
        steps = 0
        while env.agents:
            _, rew, _, _, info = env.step({a: np.ones(5, int) for a in env.agents})
            steps += 1
            assert all(np.isfinite(r) for r in rew.values())
            sent = sum(i["bytes_sent"] for i in info.values())
            got = sum(i["bytes_received"] for i in info.values())
            lost = sum(i["bytes_lost"] for i in info.values())
            asks = sum(int(i["granted"].sum()) for i in info.values()) * env.request_bytes
            assert sent == got + lost + asks  # requests are sent, never received
            for i in info.values():
                assert np.isfinite(i["miou"])
                if not i["delivered"].any():  # nothing usable arrived: the local output
                    assert i["miou"] == i["miou_local"]
        assert steps == env.world.length  # ran to the end of its window


# ----------------------------------------------------------------- determinism
def _digest_in(data: Path, *extra: str, **env_vars: str) -> str:
    env = {**os.environ, **env_vars}
    out = subprocess.run([sys.executable, str(HERE / "rollout_digest.py"), str(data), *extra],
                         capture_output=True, text=True, timeout=600, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.strip()


@pytest.mark.slow
def test_same_numbers_across_processes_and_hash_seeds(tiny_root, make):
    import importlib.util

    spec = importlib.util.spec_from_file_location("rollout_digest", HERE / "rollout_digest.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    here = mod.digest(make(max_cycles=4))
    runs = [_digest_in(tiny_root, PYTHONHASHSEED="0"),
            _digest_in(tiny_root, PYTHONHASHSEED="12345"),
            _digest_in(tiny_root, "--deterministic", PYTHONHASHSEED="7")]
    assert runs == [here] * 3
