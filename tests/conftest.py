"""Shared fixtures: the `tiny` dataset (recorded once per session), a random-weight lite
MAIN and an environment factory over both."""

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
