"""The examples run as a user would run them (small settings, the tiny dataset)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_quickstart(tiny_root, tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "quickstart.py"),
                          "--data", str(tiny_root), "--steps", "3"],
                         capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = [line for line in out.stdout.splitlines() if line.startswith("step")]
    assert len(lines) == 3 and "mIoU in the degraded region" in lines[0]


def test_train_ppo(tiny_root, tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "train_ppo.py"),
                          "--data", str(tiny_root), "--timesteps", "96", "--max-cycles", "3",
                          "--out", str(tmp_path / "ppo")],
                         capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "| ppo:" in out.stdout and "| oracle |" in out.stdout
    assert (tmp_path / "ppo" / "policy.safetensors").exists()
