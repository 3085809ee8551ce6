"""The deployment log: every control step of a run, in a folder that survives a kill.

Layout of a log folder::

    RUN/meta.json              {"format", "meta"}: written when the run starts
    RUN/steps-00000000.npz     steps 0..k-1, one array [k, *shape] per row name
    RUN/steps-0000000k.npz     the next chunk, ...
    RUN/end.json               {"stop_reason", "final", "steps"}: written when the run ends

Rows are buffered in memory and written ``chunk_steps`` at a time, each chunk to a temporary
name, fsynced and renamed, so a file is either absent or whole: a process killed at any moment
leaves a log that replays every step up to its last chunk (it loses at most ``chunk_steps - 1``
steps, and only the newest). An existing folder is never written into: one run, one log.
A reader stops at the first missing or unreadable chunk with one warning line, and returns
everything before it.
"""

from __future__ import annotations

import json
import logging
import zipfile
from pathlib import Path
from typing import Iterator

import numpy as np

from synih.files import atomic_path, write_json

logger = logging.getLogger("synih.deploy")

LOG_FORMAT = "synih-deploy-log/2"
TIMINGS = ("observe_ms", "nvs_ms", "policy_ms", "act_ms", "work_ms")
FRAME_ROWS = ("obs/agentview_image", "synth/robot0_eye_in_hand_image", "obs/robot0_eye_in_hand_image")


def _chunk_name(start: int) -> str:
    return f"steps-{start:08d}.npz"


class DeployLog:
    """Append-only log of one run, one row per control step (see the module docstring).

    Each row is a flat ``{name: array or scalar}``; the first row fixes the names, shapes and
    dtypes, later rows must match. ``path`` must not exist yet. ``meta`` (JSON) describes the run.
    """

    def __init__(self, path, meta: dict, chunk_steps: int = 10):
        if not isinstance(chunk_steps, int) or chunk_steps < 1:
            raise ValueError(f"DeployLog: chunk_steps={chunk_steps!r}, expected a positive int")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.path.mkdir()
        except FileExistsError:
            raise ValueError(f"{self.path}: exists; a deployment log is never overwritten, pass a new --log") from None
        write_json(self.path / "meta.json", {"format": LOG_FORMAT, "meta": meta})
        self.chunk_steps = chunk_steps
        self.steps = self.written = 0
        self.closed = False
        self._spec: dict[str, tuple[tuple[int, ...], np.dtype]] | None = None
        self._rows: list[dict[str, np.ndarray]] = []

    def append(self, row: dict) -> None:
        """Add one step; every ``chunk_steps`` steps the buffered chunk is committed."""
        if self.closed:
            raise RuntimeError(f"DeployLog {self.path}: closed")
        arrays = {k: np.asarray(v) for k, v in row.items()}
        if self._spec is None:
            self._spec = {k: (a.shape, a.dtype) for k, a in arrays.items()}
        elif set(arrays) != set(self._spec):
            diff = sorted(set(arrays) ^ set(self._spec))
            raise ValueError(f"DeployLog {self.path}: step {self.steps} has keys differing from the first step's: {diff}")
        for k, a in arrays.items():
            if a.shape != self._spec[k][0]:
                raise ValueError(f"DeployLog {self.path}: {k!r} at step {self.steps} has shape {a.shape}, expected {self._spec[k][0]}")
        self._rows.append(arrays)
        self.steps += 1
        if len(self._rows) >= self.chunk_steps:
            self.flush()

    def flush(self) -> None:
        """Commit the buffered rows as one chunk file (nothing if none are buffered)."""
        if not self._rows:
            return
        stacked = {k: np.stack([r[k] for r in self._rows]).astype(self._spec[k][1], copy=False) for k in self._spec}
        with atomic_path(self.path / _chunk_name(self.written)) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **stacked)
        self.written += len(self._rows)
        self._rows = []

    def close(self, stop_reason: str, final: dict | None = None) -> None:
        """Commit the buffered rows and the end record; idempotent."""
        if self.closed:
            return
        self.closed = True
        self.flush()
        write_json(self.path / "end.json", {"stop_reason": stop_reason, "final": final or {}, "steps": self.steps})


# ------------------------------------------------------------------------------ reading
def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: unreadable ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None


def _check(path) -> tuple[Path, dict]:
    path = Path(path)
    if not path.is_dir():
        raise ValueError(f"{path}: no such deployment log folder")
    head = _read_json(path / "meta.json")
    if head.get("format") != LOG_FORMAT:
        raise ValueError(f"{path}/meta.json: format is {head.get('format')!r}, expected {LOG_FORMAT!r} (not a deployment log)")
    return path, head


def _chunks(path: Path, warn: bool = True) -> Iterator[dict[str, np.ndarray]]:
    """The intact chunks in step order; stops (one warning) at a gap or an unreadable chunk."""
    start = 0
    names = sorted(p.name for p in path.glob("steps-*.npz"))
    for name in names:
        problem = None
        if name != _chunk_name(start):
            problem = f"steps from {start} are missing (next chunk is {name})"
        else:
            try:
                with np.load(path / name) as z:
                    chunk = {k: z[k] for k in z.files}
                lengths = {len(a) for a in chunk.values()}
                if len(lengths) != 1:
                    raise ValueError(f"rows of unequal length {sorted(lengths)}")
            except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
                problem = f"{name} is damaged ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})"
        if problem:
            if warn:
                logger.warning("%s: %s; replaying the %d steps before it", path, problem, start)
            return
        yield chunk
        start += lengths.pop()


def replay(path) -> Iterator[dict[str, np.ndarray]]:
    """The logged steps in order, each ``{name: value}`` (the names :class:`~synih.deploy.DeployLoop`
    writes: ``obs/agentview_image`` uint8 [H, W, 3], ``synth/robot0_eye_in_hand_image``, ``action``
    [A], ``pose/T_av_ih`` [4, 4], ``timing/*_ms``, ...)."""
    path, _ = _check(path)
    for chunk in _chunks(path):
        n = len(next(iter(chunk.values())))
        for i in range(n):
            yield {k: a[i] for k, a in chunk.items()}


def read_columns(path, warn: bool = True) -> dict[str, np.ndarray]:
    """Every row name as one array [steps, *shape] (empty dict for a log without steps)."""
    path, _ = _check(path)
    chunks = list(_chunks(path, warn))
    return {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]} if chunks else {}


def _summary(path: Path, head: dict, cols: dict[str, np.ndarray]) -> dict:
    end = _read_json(path / "end.json") if (path / "end.json").exists() else None
    return {"meta": head["meta"], "steps": len(cols["step"]) if cols else 0,
            "stop_reason": end["stop_reason"] if end else "no end record (running or killed)",
            "final": end["final"] if end else {}, "shapes": {k: tuple(a.shape[1:]) for k, a in cols.items()}}


def read_meta(path) -> dict:
    """{"meta", "steps", "stop_reason", "final", "shapes"} of a log. A log without an end record
    (still running, or killed) has stop_reason "no end record (running or killed)"."""
    path, head = _check(path)
    return _summary(path, head, read_columns(path, warn=False))


def summarize_log(path) -> dict:
    """Counts and mean timings of a log (what ``python -m synih.deploy replay`` prints); the log
    is read once."""
    path, head = _check(path)
    cols = read_columns(path)
    info = _summary(path, head, cols)
    get = lambda k: cols.get(k, np.zeros(0))  # noqa: E731
    n = info["steps"]
    return {"steps": n, "queries": int(get("queried").sum()), "synthesized": int(get("synth/valid").sum()),
            "overruns": int(get("timing/overrun").sum()), "stop_reason": info["stop_reason"], "final": info["final"],
            "mean_ms": {k: float(np.mean(cols[f"timing/{k}"])) if n and f"timing/{k}" in cols else float("nan") for k in TIMINGS},
            "shapes": info["shapes"]}


def write_frames(log_path, out_png, every: int = 1, max_columns: int = 16) -> Path:
    """PNG grid of a log: columns are steps (every ``every``-th, at most ``max_columns``), rows
    the agent view, the synthesized in-hand view (black where not synthesized) and, if logged,
    the real in-hand view. Written atomically."""
    from synih.images import write_png

    if every < 1 or max_columns < 1:
        raise ValueError(f"write_frames: every={every}, max_columns={max_columns}: expected >= 1")
    cols = read_columns(log_path, warn=False)
    if not cols:
        raise ValueError(f"{log_path}: the log has no steps")
    idx = list(range(0, len(cols["step"]), every))[:max_columns]
    rows = [np.concatenate(list(cols[k][idx]), axis=1) for k in FRAME_ROWS if k in cols]
    width = max(r.shape[1] for r in rows)
    grid = np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows], axis=0)
    return write_png(out_png, grid)


__all__ = ["DeployLog", "LOG_FORMAT", "read_columns", "read_meta", "replay", "summarize_log", "write_frames"]
