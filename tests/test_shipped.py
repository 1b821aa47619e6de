"""The shipped lite checkpoints: small, loadable, and they segment freshly generated test
episodes (the test run's `tiny` test split: a city none of them was trained on).

MAIN's Table I margin over Inpainting is not met (see experiments/results/README.md); this
file guards what the shipped weights do today, so a broken export fails here."""

from __future__ import annotations

import pytest
import torch

from main_env.learn.evaluate import evaluate_checkpoint
from main_env.models.checkpoint import load_checkpoint, paths, shipped_checkpoint
from main_env.models.main import MAIN


def test_shipped_weights_are_small_and_load():
    total = 0
    for variant in ("main", "inpainting", "backbone"):
        stem = shipped_checkpoint(variant)
        model, meta = load_checkpoint(stem, variant, "lite")
        total += paths(stem)[0].stat().st_size
        assert meta["dataset"]["preset"] == "swarm-city-v1" and meta["dtype"] == "float16"
    for p in (paths(shipped_checkpoint("main"))[0].parents[2] / "policies" / "weights").glob(
            "*/*.safetensors"):
        total += p.stat().st_size
    from main_env.models.window import WEIGHTS  # pose+learned's windowed smoother

    total += WEIGHTS.with_suffix(".safetensors").stat().st_size
    assert total < 20 * 2**20  # every shipped weight file together
    assert isinstance(load_checkpoint(shipped_checkpoint("main"))[0], MAIN)


def test_shipped_backbone_segments_vehicles_in_unseen_frames(tiny):
    # The backbone every retrained row starts from: it must segment the small classes
    # the plain loss never learned (measured on swarm-city-v1 test cities: car 39, bus 47).
    from main_env.learn.pretrain import evaluate_backbone

    model, meta = load_checkpoint(shipped_checkpoint("backbone"), "backbone", "lite")
    assert meta["class_frequency"]["car"] > 0 and meta["train_config"]["class_weighting"]
    res = evaluate_backbone(model, tiny, "test", samples=36, progress=False)
    clean = res["clean"]
    assert clean["mean_iou"] > 30.0, clean["mean_iou"]
    # (the unweighted loss reached car 8.5 at the same budget; this one 33 on tiny)
    assert clean["class_iou"]["car"] and clean["class_iou"]["car"] > 15.0, clean["class_iou"]
    assert isinstance(load_checkpoint(shipped_checkpoint("main"))[0], MAIN)


def test_shipped_models_segment_unseen_episodes(tiny):
    torch.manual_seed(0)
    for variant in ("main", "inpainting"):
        res = evaluate_checkpoint(shipped_checkpoint(variant), tiny, split="cross",
                                  part="test", max_samples=60, progress=False)
        full = res["full_frame"]
        assert full["mean_iou"] > 25.0, (variant, full["mean_iou"])
        assert full["class_iou"]["building"] > 60.0 and full["class_iou"]["road"] > 60.0
        assert res["degraded_region"]["mean_iou"] < full["mean_iou"]


def test_shipped_main_beats_inpainting_with_the_oracles_peer(tiny):
    """In the environment, on freshly generated test episodes (a city the weights never
    saw): fusing the covering peer's features beats the degraded drone's local-only output
    (Inpainting's role) in its degraded region (measured +2.1 points over 48 degraded
    agent-steps). Over random Cross pairs it does not (experiments/results/README.md): the gain
    needs the right peer, which is what the environment asks a policy to find."""
    from main_env import swarm_perception_v0
    from policies.evaluate import run_episodes
    from policies.registry import make_policy

    env = swarm_perception_v0.parallel_env(data=tiny, split="test", degradation_pool=0)
    r = run_episodes(make_policy("oracle", env), env, episodes=8, seed=0)
    assert r["agent_steps"] == 8 * 6 * 6
    assert r["gain_degraded"] > 0.5, r


def test_shipped_policies_are_checksummed_and_name_no_machine_paths(tmp_path):
    import json
    import shutil

    from main_env.errors import CheckpointError
    from policies.registry import WEIGHTS_DIR, make_policy

    for doc_path in WEIGHTS_DIR.glob("*/*.json"):
        text = doc_path.read_text()
        assert '"/' not in text, f"{doc_path} stores an absolute path"
        assert len(json.loads(text)["weights_sha256"]) == 64
    torn = tmp_path / "handshake-lite"
    shutil.copytree(WEIGHTS_DIR / "handshake-lite", torn)
    weights = torn / "handshake.safetensors"
    weights.write_bytes(weights.read_bytes()[:-7])
    with pytest.raises(CheckpointError, match="fails its checksum"):
        make_policy(f"handshake:{torn}")


def test_a_registered_policy_outside_its_swarm_names_the_flags_it_needs(tiny):
    from main_env import swarm_perception_v0 as sp
    from main_env.errors import CheckpointError
    from policies.base import reset_policy
    from policies.registry import make_policy

    env = sp.parallel_env(data=tiny, max_cycles=2)  # the paper's MAIN, no poses observed
    env.reset(seed=0)
    with pytest.raises(CheckpointError, match=r"trained with --alignment pose \(here "
                       r"alignment='learned'\), --observe-poses \(here observe_poses=False\)"):
        reset_policy(make_policy("ppo-pose"), env)
