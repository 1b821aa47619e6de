"""`main-env model train` under torchrun: two CPU processes (gloo) train data-parallel,
hold identical weights afterwards, and resume like a one-process run."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from main_env.errors import ConfigError
from main_env.learn.train import TrainConfig, state_digest, train
from main_env.models.checkpoint import load_checkpoint


def _torchrun(tiny_root, out, iterations: int, *extra: str) -> None:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--standalone", "-m", "main_env", "model", "train", "--variant", "main",
           "--split", "cross", "--data", str(tiny_root), "--out", str(out),
           "--iterations", str(iterations), "--batch-size", "4", "--checkpoint-every", "2",
           "--device", "cpu", "--quiet", *extra]
    env = {**os.environ, "MAIN_ENV_THREADS": "1"}
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]


@pytest.mark.slow  # (kept out of the quick suite)
def test_two_processes_hold_identical_weights_and_resume(tiny_root, tmp_path):
    out = tmp_path / "ddp"
    _torchrun(tiny_root, out, 4)
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["iteration"] == 4 and meta["processes"] == 2
    digests = meta["rank_digests"]
    assert len(digests) == 2 and digests[0] == digests[1]
    model, _ = load_checkpoint(out)
    assert state_digest(model) == digests[0]  # what was saved is what the ranks hold
    # Stopped after 2 iterations, then the same command again: the weights of the
    # uninterrupted run, bit for bit.
    parts = tmp_path / "parts"
    _torchrun(tiny_root, parts, 4, "--max-iterations", "2")
    assert json.loads(parts.with_suffix(".json").read_text())["iteration"] == 2
    _torchrun(tiny_root, parts, 4)
    again = json.loads(parts.with_suffix(".json").read_text())
    assert again["iteration"] == 4 and again["rank_digests"] == digests


def test_batch_must_split_over_the_processes(tiny, tmp_path, monkeypatch):
    monkeypatch.setattr("main_env.learn.train.distributed", lambda: (0, 3))
    with pytest.raises(ConfigError, match="multiple of the process count"):
        train(TrainConfig(iterations=1, batch_size=4), tiny, tmp_path / "x", progress=False)
    assert not (tmp_path / "x.safetensors").exists()


def test_cuda_device_without_cuda_is_a_clear_error(tiny, tmp_path):
    import torch
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(ConfigError, match="CUDA is not available"):
        train(TrainConfig(iterations=1, batch_size=2), tiny, tmp_path / "x", progress=False,
              device="cuda")
