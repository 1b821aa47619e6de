"""An on-disk store of MAIN alignments, so environment steps run warm from the first one.

The costly part of a cold step is aligning each requested peer's features into the
receiver's grid (the smoothing network runs over the whole correspondence volume). With a
degradation pool (``degradation_pool > 0``) and a fixed rectangle (``degradation_drift =
0``), the frames an environment can show are finite: per recorded (episode, t, drone) the
clean frame and one degraded frame per pool variant. ``precompute`` aligns every receiver
frame with every sender frame it can be fused with and writes, per episode, what the
selection needs (B's best cell per A cell, the match score, the no-match probability).
Encoding and decoding stay on line: they are cheap next to the alignments.

Layout: ``ROOT/store.json`` (what the store was made with: model fingerprint, dataset
checksums, codec, degradation settings) and per episode ``EP.index.npy`` int16 (P, Hs, Ws),
``EP.scores.npy`` float32 (P, 2, Hs, Ws) and ``EP.keys.json`` (the P pair keys; written
last, so an episode without it is incomplete and is recomputed on resume). The arrays are
memory-mapped, so an environment holds only the rows it reads.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from main_env.errors import ConfigError
from main_env.files import atomic_write_json, read_json
from main_env.models.main import Match

STORE = "store.json"
FORMAT = "main-env-alignments"
VERSION = 2  # 2: clean frame keys carry all six FrameKey fields


def model_fingerprint(model: torch.nn.Module) -> str:
    """sha256 over a model's state dict (names, dtypes, shapes and bytes) and its MAIN
    config: two models share a fingerprint only if they compute the same thing."""
    h = hashlib.sha256(repr(getattr(model, "cfg", None)).encode())
    for name, t in sorted(model.state_dict().items()):
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        flat = t.detach().contiguous().cpu().reshape(-1)
        h.update(flat.view(torch.uint8).numpy().tobytes() if flat.numel() else b"")
    return h.hexdigest()


def dataset_fingerprint(ds) -> str:
    """sha256 over the dataset's episode shard checksums (in manifest order)."""
    h = hashlib.sha256()
    for e in ds.manifest["episodes"]:
        h.update(f"{e['name']}:{e['sha256']}".encode())
    return h.hexdigest()


def kind_identity(kind) -> str | list[str]:
    """A config's degradation as stores and tables record it: one kind, or the list of
    kinds drawn among (as JSON reads it back)."""
    return kind if isinstance(kind, str) else [str(k) for k in kind]


def store_identity(env) -> dict:
    """What a store must agree on with an environment to be used by it."""
    cfg = env.config
    return {"format": FORMAT, "version": VERSION,
            "model": model_fingerprint(env.model), "dataset": dataset_fingerprint(env.dataset),
            "codec": cfg.codec, "degradation": kind_identity(cfg.degradation),
            "degradation_size": [float(v) for v in cfg.degradation_size],
            "degradation_pool": cfg.degradation_pool, "image": [env.h, env.w]}


def _check_precomputable(env) -> None:
    cfg = env.config
    if cfg.degradation_pool <= 0:
        raise ConfigError("precompute needs degradation_pool > 0 (with a fresh degradation "
                          "every episode the frames are not finite)")
    if cfg.degradation_drift > 0:
        raise ConfigError("precompute needs degradation_drift = 0 (a drifting rectangle "
                          "makes new frames every step)")


def identity_diff(have: dict, want: dict, defaults: dict | None = None) -> list[str]:
    """The fields of ``want`` that ``have`` (a store's recorded identity) disagrees on,
    each with both values ("degradation_pool (stored 2, wanted 1)"; long values cut);
    fields of ``defaults`` count as recorded with that value where either omits them."""
    if defaults:
        have, want = {**defaults, **have}, {**defaults, **want}

    def short(v) -> str:
        text = repr(v)
        return text if len(text) <= 40 else text[:37] + "..."

    return [f"{k} (stored {short(have.get(k))}, wanted {short(want[k])})"
            for k in sorted(want) if have.get(k) != want[k]]


def claim_folder(root: Path, marker: str, ident: dict, held: str, kind: str,
                 defaults: dict | None = None) -> None:
    """Make ``root`` a store of ``ident`` (its identity JSON ``marker``), or go on filling
    the one already there; refuse a store made with another identity (naming the fields;
    ``defaults`` as in ``identity_diff``) and a folder holding anything else (which is
    left untouched)."""
    if (root / marker).exists():
        diff = identity_diff(read_json(root / marker, ConfigError), ident, defaults)
        if diff:
            raise ConfigError(f"{root} holds {held} made with other {', '.join(diff)}; choose "
                              f"another folder or delete it")
    elif root.exists() and any(root.iterdir()):
        raise ConfigError(f"{root} exists and is not {kind}; refusing to write into it")
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_json(root / marker, ident)


def _json_key(key):
    """A (nested) tuple key as JSON lists, numbers as Python ints."""
    if isinstance(key, tuple):
        return [_json_key(k) for k in key]
    return int(key) if isinstance(key, np.integer) else key


def _tuple_key(item):
    return tuple(_tuple_key(k) for k in item) if isinstance(item, list) else item


def precompute(root: str | os.PathLike, env, splits: tuple[str, ...] | None = None,
               batch: int = 32, progress: bool = True) -> dict:
    """Fill ``root`` with the alignments of the episodes of ``splits`` (names of
    ``Dataset.split``, "all" included; default: every split), resumable per episode; an
    unknown name or a store of no episode is refused before anything is written.

    Returns counts: episodes written and skipped, pairs aligned."""
    _check_precomputable(env)
    root = Path(root)
    episodes = env.dataset.splits(splits)
    if not episodes:
        raise ConfigError(f"an alignment store of splits {list(splits or ['all'])} would "
                          f"hold no episode of {env.dataset.root}")
    claim_folder(root, STORE, store_identity(env), "alignments", "an alignment store")
    counts = {"episodes_written": 0, "episodes_skipped": 0, "pairs": 0}
    model = env.model
    bar = tqdm(total=len(episodes), desc="precompute", unit="episode", disable=not progress)
    for ep in episodes:
        if (root / f"{ep.name}.keys.json").exists():
            counts["episodes_skipped"] += 1
            bar.update(1)
            continue
        world = env.world
        world.use_episode(ep)
        pairs = []
        for t in range(ep.num_steps):
            keys = [world.frame_keys(d, t) for d in range(env.n)]
            for a in range(env.n):
                for b in range(env.n):
                    if a != b:
                        pairs += [(ka, kb) for ka in keys[a] for kb in keys[b]
                                  if world.can_coexist(ka, kb)]
        hs, ws = model.grid
        index = np.empty((len(pairs), hs, ws), np.int16)
        scores = np.empty((len(pairs), 2, hs, ws), np.float32)
        with torch.no_grad():
            for s in range(0, len(pairs), batch):
                chunk = pairs[s:s + batch]
                feats = env.perception.features([k for p in chunk for k in p], world.image)
                fa = torch.stack(feats[0::2])
                fb = torch.stack([env.perception.received(f, env.config.codec, None)
                                  for f in feats[1::2]])
                got = model.infer_match(fa, fb)
                index[s:s + len(chunk)] = got.index.numpy()
                scores[s:s + len(chunk), 0] = got.score.numpy()
                scores[s:s + len(chunk), 1] = got.nomatch.numpy()
        for name, arr in (("index", index), ("scores", scores)):
            tmp = root / f".{ep.name}.{name}.tmp.npy"
            np.save(tmp, arr)
            os.replace(tmp, root / f"{ep.name}.{name}.npy")
        atomic_write_json(root / f"{ep.name}.keys.json", [_json_key(p) for p in pairs])
        counts["episodes_written"] += 1
        counts["pairs"] += len(pairs)
        bar.update(1)
    bar.close()
    return counts


class AlignmentStore:
    """Read side of a precomputed store: ``get(receiver_key, sender_key)`` -> (index
    int64 (Hs, Ws), match score, no-match probability) tensors, or None."""

    def __init__(self, root: str | os.PathLike, env) -> None:
        self.root = Path(root)
        path = self.root / STORE
        if not path.exists():
            raise ConfigError(f"precomputed={self.root} is not an alignment store (no {STORE}); "
                              f"make one with `main-env env precompute --out {self.root}`")
        have = read_json(path, ConfigError)
        want = store_identity(env)
        diff = identity_diff(have, want)
        if diff:
            raise ConfigError(f"precomputed store {self.root} was made with other "
                              f"{', '.join(diff)} than this environment uses; precompute "
                              f"again for this config")
        self._episodes: dict[str, tuple | None] = {}
        self.hits = 0

    def _episode(self, name: str):
        if name not in self._episodes:
            keys = self.root / f"{name}.keys.json"
            if not keys.exists():
                self._episodes[name] = None
            else:
                rows = {_tuple_key(p): i for i, p in enumerate(read_json(keys, ConfigError))}
                self._episodes[name] = (
                    rows, np.load(self.root / f"{name}.index.npy", mmap_mode="r"),
                    np.load(self.root / f"{name}.scores.npy", mmap_mode="r"))
        return self._episodes[name]

    def get(self, receiver, sender):
        ep = self._episode(receiver.episode)
        if ep is None:
            return None
        row = ep[0].get((receiver, sender))
        if row is None:
            return None
        self.hits += 1
        s = torch.from_numpy(np.array(ep[2][row]))
        return Match(torch.from_numpy(ep[1][row].astype(np.int64)), s[0], s[1])

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_episodes"] = {}  # memory maps are reopened after unpickling
        return state
