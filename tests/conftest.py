"""Shared fixtures: the `tiny` dataset is recorded once per test session."""

from __future__ import annotations

import pytest

from main_env.data.generate import generate, preset_config
from main_env.data.store import Dataset


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "tiny"
    generate(root, preset_config("tiny"), seed=0, workers=1, progress=False)
    return root


@pytest.fixture(scope="session")
def tiny(tiny_root):
    return Dataset(tiny_root)


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path, monkeypatch):
    # Nothing a test does may touch the user's real cache.
    monkeypatch.setenv("MAIN_ENV_CACHE", str(tmp_path / "cache"))
