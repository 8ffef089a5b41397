"""File writing shared by every stage: atomic writes (temporary file in the same folder, fsync,
then ``os.replace``, so a crash leaves the old file or the new one, never half of one) and
hashing."""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path

__all__ = ["atomic_write_bytes", "atomic_write_json", "atomic_write_text", "read_verified"]


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically, with the usual permissions (``0666 & ~umask``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    umask = os.umask(0)
    os.umask(umask)
    try:
        os.fchmod(fd, 0o666 & ~umask)  # mkstemp makes 0600 files
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: dict) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1, sort_keys=False) + "\n")



def read_verified(path: str | os.PathLike, expected_sha256: str | None, owner: str,
                  problem: str = "corrupt or truncated") -> bytes:
    """The bytes of ``path``, refused (``ValueError``) unless their sha256 is ``expected_sha256``
    as recorded in ``owner`` (the metadata file that names it); ``FileNotFoundError`` if absent."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{owner}: the file it names, {path}, is missing")
    data = path.read_bytes()
    sha = hashlib.sha256(data).hexdigest()
    if sha != expected_sha256:
        raise ValueError(f"{path}: sha256 {sha} does not match {owner}'s {expected_sha256} "
                         f"({problem})")
    return data
