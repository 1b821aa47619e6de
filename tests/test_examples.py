"""The examples run as a user would run them (small settings, the tiny dataset)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_quickstart(tiny_root, tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "quickstart.py"),
                          "--data", str(tiny_root), "--steps", "3"],
                         capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = [line for line in out.stdout.splitlines() if line.startswith("step")]
    assert len(lines) == 3 and "mIoU in the degraded region" in lines[0]


@pytest.mark.slow
def test_train_ppo(tiny_root, tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "train_ppo.py"),
                          "--data", str(tiny_root), "--timesteps", "96", "--max-cycles", "3",
                          "--out", str(tmp_path / "ppo")],
                         capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "| ppo:" in out.stdout and "| oracle |" in out.stdout
    assert (tmp_path / "ppo" / "policy.safetensors").exists()


def _run(script, *args, cwd, timeout=600):
    out = subprocess.run([sys.executable, str(ROOT / "examples" / script), *map(str, args)],
                         capture_output=True, text=True, timeout=timeout, cwd=cwd)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def test_custom_policy(tiny_root, tmp_path):
    text = _run("custom_policy.py", "--data", tiny_root, "--episodes", "1", "--max-cycles",
                "2", cwd=tmp_path)
    rows = [line.split("|")[1].strip() for line in text.splitlines()
            if line.startswith("| ") and not line.startswith("| policy")]
    assert rows == ["nearestkey", "nocomm", "random1", "oracle"]


def test_bandwidth_sweep(tiny_root, tmp_path):
    text = _run("bandwidth_sweep.py", "--data", tiny_root, "--episodes", "1",
                "--max-cycles", "2", "--codecs", "fp16,int8", "--budgets", "none,1000",
                cwd=tmp_path)
    rows = [line.split("|")[1:-1] for line in text.splitlines() if line.startswith("| fp")
            or line.startswith("| int8")]
    assert len(rows) == 2 * 2 * 2
    # A 1 kB budget admits no feature map: nothing is received beyond the keys.
    starved = [r for r in rows if r[1].strip() == "1000"]
    assert all(float(r[6]) == 0.0 for r in starved)


def test_render_episode(tiny_root, tmp_path):
    text = _run("render_episode.py", "--data", tiny_root, "--max-cycles", "2", "--out",
                tmp_path / "e.gif", cwd=tmp_path)
    assert "2 frames" in text and (tmp_path / "e.gif").stat().st_size > 1000


@pytest.mark.slow  # (kept out of the quick suite)
def test_single_file_ppo_runs_on_a_registered_swarm(tiny_root, tmp_path):
    text = _run("ppo_who2ask.py", "--data", tiny_root, "--num-drones", 3, "--copies", 2,
                "--num-steps", 4, "--total-steps", 24, "--eval-episodes", 1,
                "--alignment", "pose", "--pose-noise", "0.5,0.5", "--observe-poses",
                "--send", "needed", "--out", tmp_path / "run", cwd=tmp_path)
    assert "update 1/1" in text
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    # one update of 4 steps x 2 copies x 3 drones, then an evaluation that met dirt
    assert metrics["agent_steps"] == 24 and metrics["degraded_agent_steps"] > 0
    assert -100 <= metrics["gain_degraded"] <= 100 and metrics["gain_degraded_se"] >= 0


@pytest.mark.slow  # (kept out of the quick suite)
def test_single_file_ppo_trains_on_an_outcome_table(tiny_root, tmp_path):
    from main_env import swarm_perception_v0 as sp
    from main_env.env.outcomes import build_outcomes

    env = {"num_drones": 3, "degradation_pool": 2}
    build_outcomes(tmp_path / "table", sp.parallel_env(data=str(tiny_root), **env),
                   splits=("train", "val", "test"), progress=False)
    text = _run("ppo_who2ask.py", "--data", tiny_root, "--outcomes", tmp_path / "table",
                "--num-drones", 3, "--degradation-pool", 2, "--copies", 2, "--num-steps", 6,
                "--total-steps", 72, "--eval-episodes", 1, "--out", tmp_path / "run",
                "--select-split", "val", "--select-every", 1, "--select-episodes", 1,
                cwd=tmp_path)
    assert "update 2/2" in text
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    # held-out selection: scored after each update, the best one kept and evaluated
    scores = [h["reward_per_agent_step"] for h in metrics["selection"]]
    assert [h["update"] for h in metrics["selection"]] == [1, 2]
    assert metrics["selected_update"] == 1 + int(np.argmax(scores))
    assert metrics["live_steps"] == 0 and metrics["table_lookups"] == 12
    # evaluation: 2 copies x one 6-step test episode, one degraded drone each
    assert metrics["agent_steps"] == 72 and metrics["degraded_agent_steps"] == 2 * 6
    assert np.isfinite(metrics["gain_degraded"]) and 0 <= metrics["clean_ask_rate"] <= 100
    assert list((tmp_path / "run" / "tb").glob("events.out.tfevents.*"))
    assert (tmp_path / "run" / "agent.safetensors").exists()
