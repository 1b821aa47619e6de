"""The benchmarks' own references import and run (they are not part of the suite's
timing: benchmarks/README.md)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_env import REFERENCE, _loop, reference_env  # noqa: E402


def test_the_speed_reference_is_the_pinned_mpe2_simple_spread():
    env, version = reference_env(6)
    assert env.metadata["name"] == REFERENCE and version.startswith("1.1")
    agent_steps, _ = _loop(env, 30, 0)  # a reset mid-way: 25 cycles per episode
    assert agent_steps == 30 * 6
