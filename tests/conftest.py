"""Shared fixtures: the `tiny` dataset (recorded once per session), a random-weight lite
MAIN, an environment factory over both, and a small faulty-peer outcome table."""

# ruff: noqa: I001  (main_env first: its thread default must be set before torch loads)
from __future__ import annotations

import main_env  # noqa: F401

from functools import partial

import pytest
import torch

from main_env import swarm_perception_v0 as sp
from main_env.data.generate import generate, preset_config
from main_env.data.store import Dataset
from main_env.models.variants import build_model


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "tiny"
    generate(root, preset_config("tiny"), seed=0, workers=1, progress=False)
    return root


@pytest.fixture(scope="session")
def tiny(tiny_root):
    return Dataset(tiny_root)


@pytest.fixture(scope="session")
def model():
    """A lite MAIN with seeded random weights: the environment's cost without training."""
    torch.manual_seed(0)
    return build_model("main", "lite").eval()


@pytest.fixture
def make(tiny, model):
    """parallel_env on the tiny dataset with that model; keyword arguments are config."""
    return partial(sp.parallel_env, data=tiny, model=model)


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path, monkeypatch):
    # Nothing a test does may touch the user's real cache.
    monkeypatch.setenv("MAIN_ENV_CACHE", str(tmp_path / "cache"))


@pytest.fixture
def faulty_table(tiny, tmp_path):
    """The config of a 3-drone faulty-peer swarm with feedback on the tiny test split, 2
    fixed steps, and the outcome table built for it (strict: no live MAIN)."""
    import warnings

    from main_env.env.outcomes import build_outcomes
    from main_env.env.scenarios import ScenarioOverrideWarning

    cfg = dict(scenario="faulty-peer", data=tiny, num_drones=3, split="test", max_cycles=2,
               random_start=False, degradation_pool=1, pose_noise_pool=1,
               observe_feedback=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ScenarioOverrideWarning)
        build_outcomes(tmp_path / "t", sp.parallel_env(**cfg), splits=("test",),
                       progress=False, max_steps=2)
    return {**cfg, "outcomes": tmp_path / "t", "strict_outcomes": True}
