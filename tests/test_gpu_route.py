"""The GPU route (experiments/gpu_route.sh), run here on CPU at a tiny size: every phase runs
and leaves its results where the device call fetches them."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow  # (kept out of the quick suite)
def test_gpu_route_runs_end_to_end_at_a_tiny_size(tmp_path):
    env = {**os.environ, "TINY": "1", "DEVICE": "cpu", "OUT": str(tmp_path / "out"),
           "WORK": str(tmp_path / "work"), "PATH": f"{Path(sys.executable).parent}:"
           f"{os.environ.get('PATH', '')}"}
    run = subprocess.run(["bash", str(ROOT / "experiments" / "gpu_route.sh")], env=env,
                         capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    out = tmp_path / "out"
    table = json.loads((out / "table" / "table1.json").read_text())
    assert set(table["rows"]) == {"inpainting/sequence", "main/sequence"}
    assert table["config"]["backbone"].endswith("backbone-lite")
    bb = json.loads((out / "backbone-lite-eval.json").read_text())
    assert {"clean", "degraded_full", "degraded_region"} <= set(bb)
    shipped = sorted(p.parent.name for p in (out / "weights").glob("*/*.safetensors"))
    assert shipped == ["backbone", "inpainting-cross", "main-sequence"]
    assert "all done" in (out / "route.log").read_text()
