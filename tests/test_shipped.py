"""The shipped lite checkpoints: they load, and MAIN beats Inpainting in the degraded region
on freshly generated test episodes (the session's `tiny` test split: an unseen city)."""

from __future__ import annotations

import pytest

from main_env.learn.evaluate import evaluate_checkpoint
from main_env.models.checkpoint import load_checkpoint, paths, shipped_checkpoint


def test_shipped_weights_are_small_and_load():
    total = 0
    for variant in ("main", "inpainting"):
        stem = shipped_checkpoint(variant)
        model, meta = load_checkpoint(stem, variant, "lite")
        total += paths(stem)[0].stat().st_size
        assert meta["dataset"]["preset"] == "swarm-city-v1"
    assert total < 20 * 2**20


@pytest.mark.slow
def test_main_beats_inpainting_on_fresh_test_episodes(tiny):
    res = {v: evaluate_checkpoint(shipped_checkpoint(v), tiny, split="cross", part="test",
                                  max_samples=120, progress=False)
           for v in ("main", "inpainting")}
    main = res["main"]["degraded_region"]["mean_iou"]
    inp = res["inpainting"]["degraded_region"]["mean_iou"]
    assert main > inp + 3.0, f"MAIN {main:.1f} vs Inpainting {inp:.1f} mIoU (degraded region)"
