"""The golden trace (tests/golden.py): every scenario's ParallelEnv and BatchedSwarm, live
and on an outcome table, give the numbers they gave when the trace was recorded."""

from __future__ import annotations

import json
from pathlib import Path

import golden

TRACE = Path(__file__).parent / "golden" / "trace.json"


def test_every_scenario_and_path_replays_the_golden_trace(tiny, model, tmp_path):
    want = json.loads(TRACE.read_text())
    got = golden.traces(tiny, model, tmp_path / "tables")
    bad = golden.compare(want, got)
    assert not bad, f"{len(bad)} departures from {TRACE}, first: " + "\n".join(bad[:5])


def test_the_comparison_sees_a_changed_reward():
    step = {"rewards": golden.fingerprint({"drone_0": 0.25, "drone_1": -0.5})}
    moved = {"rewards": golden.fingerprint({"drone_0": 0.25, "drone_1": -0.4999})}
    swapped = {"rewards": golden.fingerprint({"drone_0": -0.5, "drone_1": 0.25})}
    assert golden.compare({"r": [step]}, {"r": [step]}) == []
    assert golden.compare({"r": [step]}, {"r": [moved]})
    assert golden.compare({"r": [step]}, {"r": [swapped]})
