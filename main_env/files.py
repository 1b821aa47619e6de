"""Files written safely and read with a clear error: the one home of the project's
atomic writes, checksums and JSON reading (datasets, checkpoints, policies, results and
pictures all use them).

Every write goes to a temporary file in the target's folder and is renamed into place,
so a reader never sees half a file and an interrupted write loses nothing already there;
what is written is readable by others as the process's umask allows (``mkstemp`` alone
makes 0600).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

_UMASK = os.umask(0)
os.umask(_UMASK)


def make_shareable(path: str | os.PathLike) -> None:
    """Give a file made by ``mkstemp`` (0600) the mode a plain ``open`` would: 0666 less
    the umask."""
    os.chmod(path, 0o666 & ~_UMASK)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        make_shareable(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def check_sha256(path: Path, expected: str | None, error: type[Exception]) -> None:
    """Raise ``error`` if ``path`` is missing or (when ``expected`` is given: files
    written before checksums were recorded have none) its sha256 differs."""
    path = Path(path)
    if not path.exists():
        raise error(f"{path} is missing (its JSON is there; copy or retrain both)")
    if expected is not None and (got := sha256_file(path)) != expected:
        raise error(f"{path} fails its checksum (sha256 {got[:12]}..., its JSON says "
                    f"{expected[:12]}...): truncated or overwritten; copy it again or "
                    f"retrain it")


def read_json(path: Path, error: type[Exception] = ValueError):
    """The JSON document at ``path``; ``error`` names the file if it does not parse."""
    try:
        return json.loads(Path(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise error(f"{path} is not valid JSON ({e})") from None


# ---------------------------------------------------------------- checkpoints
# The project's one checkpoint format: STEM.safetensors (a module's weights) and
# STEM.json, its record: {"format", "version", "dtype", "weights_sha256", ...what the
# kind of model needs to be rebuilt and what it was trained on}. Every model, need map,
# smoother, key model and policy is saved and loaded through these three functions.

def checkpoint_paths(stem: str | os.PathLike) -> tuple[Path, Path]:
    """(weights, record) of a checkpoint named by its stem (a suffix of either is
    dropped)."""
    p = Path(stem)
    if p.suffix in (".safetensors", ".json"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".safetensors"), p.with_name(p.name + ".json")


def save_checkpoint_files(stem: str | os.PathLike, module, fmt: str, record: dict,
                          version: int = 1, half: bool = False) -> Path:
    """Write ``module``'s tensors (floating ones as float16 with ``half``; a tensor it
    holds under several names stored once, the others named in the file's metadata),
    then its record: ``fmt``, ``version``, the dtype, the weights' sha256 and
    ``record``. Both atomically, the weights first (a record names only weights that
    are there). Returns the weights' path."""
    import torch
    from safetensors.torch import save_file

    weights, info = checkpoint_paths(stem)
    weights.parent.mkdir(parents=True, exist_ok=True)
    state, aliases, seen = {}, {}, {}
    for name, v in module.state_dict().items():
        if not isinstance(v, torch.Tensor):
            continue  # (a module's extra state: rebuilt with the module)
        shared = (v.data_ptr(), tuple(v.shape), tuple(v.stride()), v.dtype)
        if v.numel() and shared in seen:
            aliases[name] = seen[shared]
            continue
        seen[shared] = name
        v = v.detach().cpu()
        state[name] = (v.half() if half and v.is_floating_point() else v).contiguous()
    fd, tmp = tempfile.mkstemp(prefix=f".{weights.name}.", suffix=".tmp", dir=weights.parent)
    os.close(fd)
    try:
        save_file(state, tmp, metadata=aliases or None)
        digest = sha256_file(Path(tmp))
        make_shareable(tmp)
        os.replace(tmp, weights)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    atomic_write_json(info, {"format": fmt, "version": version,
                             "dtype": "float16" if half else "float32",
                             "weights_sha256": digest, **record})
    return weights


def read_checkpoint_record(stem: str | os.PathLike, fmt: str, what: str, hint: str,
                           version: int = 1) -> dict:
    """The record of the checkpoint at ``stem``, checked: both files there (else naming
    them, ``what`` it should be and ``hint``: how to make one), the JSON readable, of
    format ``fmt`` and a version this code reads. ``CheckpointError`` otherwise."""
    from main_env.errors import CheckpointError

    weights, info = checkpoint_paths(stem)
    if not info.is_file() or not weights.is_file():
        raise CheckpointError(f"no {what} at {info.parent / info.stem} (expected {info.name} "
                              f"and {weights.name}; {hint})")
    doc = read_json(info, CheckpointError)
    if not isinstance(doc, dict) or doc.get("format") != fmt:
        got = doc.get("format") if isinstance(doc, dict) else None
        raise CheckpointError(f"{info} is not a {what} (format {got!r}, expected {fmt!r})")
    if not isinstance(doc.get("version"), int) or doc["version"] > version:
        raise CheckpointError(f"{info} has {what} version {doc.get('version')!r}; this "
                              f"main-env reads versions up to {version}")
    if not doc.get("weights_sha256"):
        raise CheckpointError(f"{info} records no weights_sha256 (not written by main-env)")
    return doc


def load_checkpoint_weights(stem: str | os.PathLike, module, record: dict, what: str):
    """``module`` (built from ``record``) with the checkpoint's weights (each tensor in
    the module's own dtype), in eval mode; ``CheckpointError`` where the weights fail
    their checksum or do not fit it (naming the tensors missing, unexpected or of another
    shape)."""
    import torch
    from safetensors import safe_open
    from safetensors.torch import load_file

    from main_env.errors import CheckpointError

    weights, info = checkpoint_paths(stem)
    check_sha256(weights, record["weights_sha256"], CheckpointError)
    try:
        state = load_file(str(weights))
        with safe_open(str(weights), "pt") as f:
            aliases = f.metadata() or {}
    except Exception as e:  # not a safetensors file
        raise CheckpointError(f"cannot read {weights}: {e}") from None
    for name, kept in aliases.items():  # a tensor the module holds under several names
        if kept in state and name not in state:
            state[name] = state[kept]
    own = {k: v for k, v in module.state_dict().items() if isinstance(v, torch.Tensor)}
    missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    shapes = sorted(k for k in own if k in state and own[k].shape != state[k].shape)
    if missing or unexpected or shapes:
        raise CheckpointError(f"{weights} does not fit the {what} its {info.name} "
                              f"describes: missing {missing[:5]}, unexpected "
                              f"{unexpected[:5]}, another shape {shapes[:5]}")
    full = module.state_dict()  # (what is not a tensor stays the rebuilt module's own)
    full.update({k: v.to(own[k].dtype) for k, v in state.items()})
    module.load_state_dict(full)
    return module.eval()
