"""The policy re-fit pipeline (experiments/refit_policies.sh) at a tiny size: tables, the
handshake fit, PPO with held-out checkpoint selection and the evaluation all run, and
every evaluated step is a lookup."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow  # (kept out of the quick suite)
def test_refit_pipeline_runs_on_its_tables(tmp_path):
    env = {**os.environ, "TINY": "1", "OUT": str(tmp_path / "refit"), "SHIP": "1",
           "WEIGHTS": str(tmp_path / "weights"),
           "PATH": f"{Path(sys.executable).parent}:{os.environ.get('PATH', '')}"}
    run = subprocess.run(["bash", str(ROOT / "experiments" / "refit_policies.sh")], env=env,
                         capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    out = tmp_path / "refit"
    doc = json.loads((out / "eval" / "results.json").read_text())
    names = [r["policy"] for r in doc["rows"]]
    assert names == ["nocomm", "oracle", f"handshake:{out}/handshake", f"ppo:{out}/ppo/best"]
    assert all(r["table_hits"] > 0 and r["table_misses"] == 0 for r in doc["rows"])
    ppo = json.loads((out / "ppo" / "best" / "policy.json").read_text())
    assert ppo["image_downsample"] == 4 and ppo["train_config"]["env"]["outcomes"]
    # the evaluated (and shipped) PPO is the checkpoint best on the val split
    sel = json.loads((out / "ppo" / "selection.json").read_text())
    assert sel["split"] == "val" and len(sel["history"]) >= 1
    assert ppo["timesteps"] == sel["best"]["timesteps"]
    assert (out / "handshake" / "handshake.safetensors").exists()
    assert "all done" in (out / "refit.log").read_text()
    # Shipped as the package ships them: same weights, JSON naming no absolute path.
    for folder, stem in (("handshake-lite", "handshake"), ("ppo-lite", "policy")):
        src = out / ("handshake" if stem == "handshake" else "ppo/best")
        dst = tmp_path / "weights" / folder
        assert (dst / f"{stem}.safetensors").read_bytes() == (
            src / f"{stem}.safetensors").read_bytes()
        text = (dst / f"{stem}.json").read_text()
        assert '"/' not in text
    # (its table's path, made relative when shipped)
    assert '"/' in (out / "ppo" / "best" / "policy.json").read_text()
    # Rerun: the table is complete, so no episode is rebuilt.
    again = subprocess.run(["bash", str(ROOT / "experiments" / "refit_policies.sh")], env=env,
                           capture_output=True, text=True, timeout=900)
    assert again.returncode == 0 and "0 episodes written" in again.stdout


@pytest.mark.slow
def test_refit_pipeline_on_a_registered_swarm(tmp_path):
    """The same pipeline with the registered flags: tables of each episode's
    first steps, a geometric handshake and PPO over it, the evaluation run live on
    another split's data, and the weights shipped under other names."""
    out = tmp_path / "refit"
    env = {**os.environ, "TINY": "1", "OUT": str(out), "SHIP": "1",
           "WEIGHTS": str(tmp_path / "weights"), "SHIP_AS": "ppo-pose handshake-pose",
           "REGISTER": "--alignment pose --pose-noise 0.2,0.2 --pose-noise-pool 1 --observe-poses",
           "MAX_STEPS": "2", "GEOMETRY": "1", "EVAL_LIVE": "1",
           "EVAL_DATA": str(out / "tiny"),
           "PATH": f"{Path(sys.executable).parent}:{os.environ.get('PATH', '')}"}
    run = subprocess.run(["bash", str(ROOT / "experiments" / "refit_policies.sh")], env=env,
                         capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    table = json.loads((out / "outcomes" / "outcomes.json").read_text())
    assert table["alignment"] == "pose" and table["pose_noise"] == [0.2, 0.2]
    built = [json.loads(p.read_text()) for p in (out / "outcomes").glob("*.outcomes.json")]
    assert built and all(b["steps"] == 2 for b in built)
    hs = json.loads((out / "handshake" / "handshake.json").read_text())
    assert hs["config"]["geometry"] is True
    ppo = json.loads((out / "ppo" / "best" / "policy.json").read_text())
    assert ppo["extractor"]["geometry"] and ppo["extractor"]["prior_geometry"]
    assert ppo["train_config"]["env"]["max_cycles"] == 2
    doc = json.loads((out / "eval" / "results.json").read_text())
    assert [r["policy"] for r in doc["rows"]] == [
        "nocomm", "oracle", f"handshake:{out}/handshake", f"ppo:{out}/ppo/best"]
    assert "outcomes" not in doc["env_config"] and doc["env_config"]["alignment"] == "pose"
    for folder in ("ppo-pose", "handshake-pose"):
        assert list((tmp_path / "weights" / folder).glob("*.safetensors"))
