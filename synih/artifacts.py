"""Artifacts cached by a hash of the config that produced them.

A trained model lives in ``<root>/<kind>/<hash>/``; the hash covers only the config entries that
change the artifact, so a sweep over ``views=av_gtih,av_synih`` trains the shared policy once.
Building holds an exclusive file lock, so concurrent sweep jobs wait for each other instead of
training the same entry twice; an entry counts as built only once its ``DONE`` marker exists,
which is written last (a killed build leaves no marker and is redone).
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import socket
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator

from synih.files import write_json


def config_hash(spec: dict[str, Any]) -> str:
    """Stable 12-hex-digit hash of a JSON-serialisable dict (key order does not matter)."""
    blob = json.dumps(spec, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


@contextmanager
def file_lock(path: Path, what: str | None = None, timeout_s: float | None = None) -> Iterator[None]:
    """Exclusive advisory lock on ``path`` (created if missing), released on exit; works across
    processes and, on filesystems with POSIX locks, across hosts. The holder writes
    ``<pid>@<host>`` into the file; a caller that has to wait prints once
    ``waiting for <what>, held by <pid>@<host>``. ``timeout_s``: give up with TimeoutError."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            print(f"waiting for {what or path}, held by {holder}", flush=True)
            deadline = None if timeout_s is None else time.monotonic() + timeout_s
            while True:
                try:
                    fcntl.flock(f, fcntl.LOCK_EX | (fcntl.LOCK_NB if deadline is not None else 0))
                    break
                except BlockingIOError:
                    if time.monotonic() >= deadline:
                        raise TimeoutError(f"{what or path}: still held by {holder} after {timeout_s:.0f} s") from None
                    time.sleep(0.2)
        try:
            f.seek(0)
            f.truncate()
            f.write(f"{os.getpid()}@{socket.gethostname()}\n")
            f.flush()
            yield
        finally:
            f.seek(0)
            f.truncate()
            f.flush()
            fcntl.flock(f, fcntl.LOCK_UN)


class Artifact:
    """One cache entry: ``root/kind/hash`` with the spec that defines it in ``spec.json``."""

    def __init__(self, root: str | Path, kind: str, spec: dict[str, Any]):
        self.spec = spec
        self.hash = config_hash(spec)
        self.dir = Path(root) / kind / self.hash
        self.kind = kind

    @property
    def done(self) -> bool:
        return (self.dir / "DONE").exists()

    def lock(self):
        """The entry's exclusive lock (``file_lock``): hold it to check ``done`` and build."""
        return file_lock(self.dir.parent / f"{self.hash}.lock", f"the {self.kind} artifact {self.hash}")

    def open(self) -> Path:
        """Create the entry's directory with its ``spec.json`` (under the lock, before building)."""
        self.dir.mkdir(parents=True, exist_ok=True)
        write_json(self.dir / "spec.json", self.spec)
        return self.dir

    def commit(self) -> None:
        """Mark the entry built: its ``DONE`` marker, written last."""
        (self.dir / "DONE").touch()

    def build(self, fn: Callable[[Path], Any], force: bool = False) -> tuple[Path, bool]:
        """Run ``fn(dir)`` unless the entry is built; returns (dir, built_now). Safe under
        concurrent callers: the second waits on the lock, then finds the entry built."""
        with self.lock():
            if self.done and not force:
                return self.dir, False
            fn(self.open())
            self.commit()
            return self.dir, True


def find(root: str | Path, kind: str, **match: Any) -> list[Path]:
    """The built entries of ``kind`` under ``root`` whose spec has every ``match`` value (e.g.
    ``find("data/artifacts", "policy", task="lift", cameras=["agentview"])``), newest first: how
    a notebook picks up the models ``python train.py`` trained."""
    folder = Path(root) / kind
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no {kind} artifacts here (train one with python train.py)")
    found = []
    for d in folder.iterdir():
        if not (d / "DONE").exists():
            continue
        spec = json.loads((d / "spec.json").read_text())
        if all(spec.get(k) == v for k, v in match.items()):
            found.append(d)
    if not found:
        raise FileNotFoundError(f"{folder}: no built {kind} artifact with {match}")
    return sorted(found, key=lambda d: (d / "DONE").stat().st_mtime, reverse=True)
