"""The on-disk store: verification, bad input, atomic and resumable generation, laziness."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from main_env.cli import main as cli_main
from main_env.data import generate as gen
from main_env.data.generate import generate, preset_config
from main_env.data.schema import SCHEMA_VERSION
from main_env.data.store import MANIFEST, Dataset, verify
from main_env.errors import ConfigError, DatasetError
from main_env.files import sha256_file

TWO_STEPS = dict(steps=2)


def small_cfg(episodes=3):
    return preset_config("tiny", episodes=episodes, **TWO_STEPS)


def test_verify_passes_then_names_a_flipped_shard(tiny_root, tmp_path, capsys):
    assert verify(tiny_root)["episodes"] == 4
    copy = tmp_path / "copy"
    shutil.copytree(tiny_root, copy)
    victim = copy / "episode_0002.npz"
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0x01
    victim.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="episode_0002.npz"):
        verify(copy)
    assert cli_main(["dataset", "verify", str(copy)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "episode_0002.npz" in err[0] and "checksum" in err[0]
    # Reading the corrupt shard is refused too, naming it.
    ds = Dataset(copy)
    with pytest.raises(DatasetError, match="episode_0002.npz"):
        ds.episodes[2].timestep(0)


def test_bad_dataset_paths_give_clear_errors(tmp_path, tiny_root):
    with pytest.raises(DatasetError, match="does not exist"):
        Dataset(tmp_path / "nope")
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(DatasetError, match="is a file"):
        Dataset(f)
    with pytest.raises(DatasetError, match="no manifest.json"):
        Dataset(tmp_path)
    newer = tmp_path / "newer"
    shutil.copytree(tiny_root, newer)
    m = json.loads((newer / MANIFEST).read_text())
    m["schema_version"] = SCHEMA_VERSION + 1
    (newer / MANIFEST).write_text(json.dumps(m))
    with pytest.raises(DatasetError, match="newer than this main-env reads"):
        Dataset(newer)
    (newer / MANIFEST).write_text("{not json")
    with pytest.raises(DatasetError, match="not valid JSON"):
        Dataset(newer)


def test_unknown_preset_and_bad_episode_count():
    with pytest.raises(ConfigError, match="unknown preset 'nope'.*tiny"):
        preset_config("nope")
    with pytest.raises(ConfigError, match="positive integer"):
        preset_config("tiny", episodes=0)
    assert sum(preset_config("swarm-city-v1", episodes=10).episodes) == 10


def test_interrupted_generation_resumes_and_keeps_written_shards(tmp_path, monkeypatch):
    cfg = small_cfg()
    ref = tmp_path / "ref"
    generate(ref, cfg, seed=3, progress=False)
    root = tmp_path / "run"
    real = gen._write_episode
    calls = []

    def crash_on_third(*args):
        calls.append(args)
        if len(calls) == 3:
            raise KeyboardInterrupt  # as if the user pressed Ctrl-C mid-run
        return real(*args)

    monkeypatch.setattr(gen, "_write_episode", crash_on_third)
    with pytest.raises(KeyboardInterrupt):
        generate(root, cfg, seed=3, progress=False)
    with pytest.raises(DatasetError, match="incomplete"):
        Dataset(root)  # an interrupted dataset never looks complete
    kept = {p.name: (p.stat().st_mtime_ns, p.stat().st_ino) for p in root.glob("*.npz")}
    assert len(kept) == 2
    monkeypatch.setattr(gen, "_write_episode", real)
    generate(root, cfg, seed=3, progress=False)
    for name, stamp in kept.items():
        p = root / name
        assert (p.stat().st_mtime_ns, p.stat().st_ino) == stamp, f"{name} was rewritten"
    # The resumed dataset is byte-identical to an uninterrupted run.
    for p in sorted(ref.glob("*.npz")):
        assert sha256_file(root / p.name) == sha256_file(p)
    assert (root / MANIFEST).read_text() == (ref / MANIFEST).read_text()
    assert not list(root.glob(".*.tmp"))


def test_generation_never_overwrites_other_content(tmp_path):
    cfg = small_cfg(episodes=3)
    root = tmp_path / "d"
    generate(root, cfg, seed=0, progress=False)
    before = {p.name: p.read_bytes() for p in root.iterdir()}
    with pytest.raises(DatasetError, match="another config or seed"):
        generate(root, cfg, seed=1, progress=False)
    with pytest.raises(DatasetError, match="another config or seed"):
        generate(root, small_cfg(episodes=4), seed=0, progress=False)
    assert {p.name: p.read_bytes() for p in root.iterdir()} == before
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match="not empty"):
        generate(other, cfg, seed=0, progress=False)
    assert [p.name for p in other.iterdir()] == ["notes.txt"]
    # A corrupt shard is regenerated on resume, identical to the original.
    victim = root / "episode_0001.npz"
    victim.write_bytes(b"garbage")
    generate(root, cfg, seed=0, progress=False)
    assert victim.read_bytes() == before["episode_0001.npz"]


def test_parallel_generation_matches_serial(tmp_path):
    cfg = small_cfg(episodes=3)
    generate(tmp_path / "a", cfg, seed=9, workers=1, progress=False)
    generate(tmp_path / "b", cfg, seed=9, workers=2, progress=False)
    for p in sorted((tmp_path / "a").iterdir()):
        assert p.read_bytes() == (tmp_path / "b" / p.name).read_bytes(), p.name


def test_reading_is_lazy_and_bounded(tiny_root):
    ds = Dataset(tiny_root, max_open_shards=2)
    assert ds.open_shards == 0
    ep = ds.episodes[0]
    f = ep.frame(3, 2)
    assert f.rgb.shape == (128, 128, 3) and f.rgb.dtype == np.uint8
    assert f.depth.dtype == np.float32 and f.instance.dtype == np.int32
    assert f.pose.shape == (4, 4) and f.K.shape == (3, 3)
    assert ds.open_shards == 1
    for e in ds.episodes:
        e.timestep(0)
    assert ds.open_shards == 2
    with pytest.raises(IndexError, match="timestep 99"):
        ep.timestep(99)
    with pytest.raises(DatasetError, match="no split 'nope'"):
        ds.split("nope")


def test_shards_are_plain_npz_without_pickles(tiny_root):
    with np.load(tiny_root / "episode_0000.npz", allow_pickle=False) as z:
        assert z["rgb/000000"].shape == (6, 128, 128, 3)
        assert z["poses"].shape == (6, 6, 4, 4)
    assert oct(os.stat(tiny_root / "episode_0000.npz").st_mode & 0o777) != "0o600"
