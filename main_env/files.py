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
