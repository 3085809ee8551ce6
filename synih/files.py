"""Atomic file writes: a reader sees the old file or the new one, never a partial one.

Every file synih writes goes through :func:`atomic_path`: the content goes to a temporary name
in the target's folder (with host, pid and a random part, so writers sharing a data root never
collide), is flushed to disk, and is renamed over the target. An exception (or a kill) leaves
the target as it was; the temporary file is removed on an exception.
"""

from __future__ import annotations

import json
import os
import socket
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator


def temp_name(path: Path, suffix: str | None = None) -> Path:
    """A fresh temporary path beside ``path``: ``.<stem>.tmp-<host>-<pid>-<rand><suffix>`` (the
    target's own suffix by default, so libraries that pick a format by extension still can)."""
    path = Path(path)
    tag = f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    return path.with_name(f".{path.stem}.tmp-{tag}{path.suffix if suffix is None else suffix}")


def fsync_file(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


@contextmanager
def atomic_path(path) -> Iterator[Path]:
    """Yield a temporary path to write ``path``'s new content to; on exit it is fsynced and renamed
    over ``path`` (parent folders created). Nothing is renamed if the block raises.

    >>> with atomic_path("out/table.csv") as tmp:  # doctest: +SKIP
    ...     tmp.write_text("a,b\\n")
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_name(path)
    try:
        yield tmp
        fsync_file(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text(path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically; returns the path."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json(path, obj: Any) -> Path:
    """Write ``obj`` as JSON (indent 2, sorted keys: diffable and stable) atomically; returns the path."""
    return write_text(path, json.dumps(obj, indent=2, sort_keys=True))


__all__ = ["atomic_path", "fsync_file", "temp_name", "write_json", "write_text"]
