"""Checkpoints as a directory: model.safetensors + config.json (+ optional extra state), no pickles.

A checkpoint directory is written whole into a temporary sibling and renamed into place, so a
reader sees either the previous complete checkpoint or the new one. Generic over modules: the
policy and the NVS model both use it. ``extra_state`` is any tree of dicts/lists/tuples of
tensors and JSON scalars (optimizer, scheduler, EMA, step): tensors go to
extra_state.safetensors, the structure to extra_state.json.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import uuid
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

log = logging.getLogger(__name__)

MODEL_FILE, CONFIG_FILE = "model.safetensors", "config.json"
EXTRA_TENSORS_FILE, EXTRA_JSON_FILE = "extra_state.safetensors", "extra_state.json"


def _flatten(tree: Any, prefix: str, tensors: dict[str, torch.Tensor]) -> Any:
    """Tree -> JSON structure with tensors replaced by {"__tensor__": name} (name keys ``tensors``)."""
    if isinstance(tree, torch.Tensor):
        tensors[prefix] = tree.detach().cpu().contiguous().clone()
        return {"__tensor__": prefix}
    if isinstance(tree, dict):
        items = [[k, _flatten(v, f"{prefix}.{k}", tensors)] for k, v in tree.items()]
        if all(isinstance(k, str) and not k.startswith("__") for k in tree):
            return dict(items)
        if not all(isinstance(k, (str, int)) for k in tree):
            raise TypeError(f"checkpoint extra_state {prefix!r}: dict keys must be str or int")
        return {"__items__": items}
    if isinstance(tree, (list, tuple)):
        out = [_flatten(v, f"{prefix}.{i}", tensors) for i, v in enumerate(tree)]
        return {"__tuple__": out} if isinstance(tree, tuple) else out
    if tree is None or isinstance(tree, (bool, int, float, str)):
        return tree
    raise TypeError(f"checkpoint extra_state {prefix!r}: unsupported type {type(tree).__name__}")


def _unflatten(tree: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(tree, list):
        return [_unflatten(v, tensors) for v in tree]
    if isinstance(tree, dict):
        if "__tensor__" in tree:
            return tensors[tree["__tensor__"]]
        if "__tuple__" in tree:
            return tuple(_unflatten(v, tensors) for v in tree["__tuple__"])
        if "__items__" in tree:
            return {k: _unflatten(v, tensors) for k, v in tree["__items__"]}
        return {k: _unflatten(v, tensors) for k, v in tree.items()}
    return tree


def _write_json(path: Path, obj: Any) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())


def _fsync(path: Path) -> None:
    """Flush a written file (or a directory's entries) to disk, so a crash after the rename that
    publishes it cannot leave an empty or partial file behind a complete-looking checkpoint."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def save_checkpoint(
    directory: str | os.PathLike,
    module: nn.Module | dict[str, torch.Tensor],
    config: dict[str, Any],
    extra_state: dict[str, Any] | None = None,
) -> Path:
    """Write ``module``'s state_dict (or a state dict), ``config`` (JSON-able) and ``extra_state``.

    Atomic: files go to a temporary sibling directory that is renamed to ``directory``; an existing
    checkpoint there is moved aside first and deleted after (``load_checkpoint`` falls back to it
    if a crash hits between the two renames).
    """
    directory = Path(directory)
    state = module.state_dict() if isinstance(module, nn.Module) else module
    try:
        config_text = json.dumps(config)
    except TypeError as e:
        raise TypeError(f"save_checkpoint {directory}: config is not JSON-serializable ({e})") from None
    directory.parent.mkdir(parents=True, exist_ok=True)
    tag = uuid.uuid4().hex[:8]
    tmp = directory.with_name(f".{directory.name}.tmp-{tag}")
    tmp.mkdir()
    try:
        save_file({k: v.detach().cpu().contiguous().clone() for k, v in state.items()}, str(tmp / MODEL_FILE))
        _fsync(tmp / MODEL_FILE)
        _write_json(tmp / CONFIG_FILE, json.loads(config_text))
        if extra_state is not None:
            tensors: dict[str, torch.Tensor] = {}
            structure = _flatten(extra_state, "extra", tensors)
            save_file(tensors, str(tmp / EXTRA_TENSORS_FILE))
            _fsync(tmp / EXTRA_TENSORS_FILE)
            _write_json(tmp / EXTRA_JSON_FILE, structure)
        _fsync(tmp)
        old = None
        if directory.exists():
            old = directory.with_name(f".{directory.name}.old-{tag}")
            os.replace(directory, old)
        os.replace(tmp, directory)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _fsync(directory.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return directory


def _resolve(directory: Path) -> Path:
    """``directory``, or the previous version left aside by a save interrupted mid-swap."""
    if (directory / CONFIG_FILE).is_file():
        return directory
    olds = sorted(directory.parent.glob(f".{directory.name}.old-*"), key=lambda p: p.stat().st_mtime)
    for old in reversed(olds):
        if (old / CONFIG_FILE).is_file() and (old / MODEL_FILE).is_file():
            return old
    raise FileNotFoundError(f"checkpoint {directory}: no {CONFIG_FILE}/{MODEL_FILE} there")


def load_checkpoint(directory: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read (state_dict, config) written by ``save_checkpoint``; tensors on CPU."""
    directory = _resolve(Path(directory))
    try:
        state = load_file(str(directory / MODEL_FILE))
        config = json.loads((directory / CONFIG_FILE).read_text())
    except Exception as e:  # safetensors/json raise several types for a damaged file
        raise ValueError(f"checkpoint {directory}: unreadable ({type(e).__name__}: {e})") from None
    return state, config


def load_extra_state(directory: str | os.PathLike) -> dict[str, Any] | None:
    """The ``extra_state`` tree saved with the checkpoint, or None if it was saved without one."""
    directory = _resolve(Path(directory))
    if not (directory / EXTRA_JSON_FILE).is_file():
        return None
    try:
        tensors = load_file(str(directory / EXTRA_TENSORS_FILE))
        structure = json.loads((directory / EXTRA_JSON_FILE).read_text())
    except Exception as e:
        raise ValueError(f"checkpoint {directory}: extra state unreadable ({type(e).__name__}: {e})") from None
    return _unflatten(structure, tensors)


STEP_DIR_RE = re.compile(r"^step_(\d{8})$")  # resumable training checkpoints: <root>/step_00001234/


def step_dir(root: str | os.PathLike, step: int) -> Path:
    """Directory of the resumable checkpoint of ``step`` under ``root``."""
    return Path(root) / f"step_{step:08d}"


def step_checkpoints(root: str | os.PathLike) -> list[Path]:
    """Complete step checkpoints under ``root`` (those with a config.json), oldest first."""
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted((p for p in root.iterdir() if STEP_DIR_RE.match(p.name) and (p / "config.json").is_file()),
                  key=lambda p: p.name)


def newest_readable(root: str | os.PathLike) -> tuple[Path, dict[str, torch.Tensor], dict[str, Any], dict | None] | None:
    """(path, state_dict, config, extra_state) of the newest step checkpoint under ``root`` that
    reads back whole, or None if there is none. A damaged newer one (a crash mid-write on a disk
    that lost the data) is skipped with a one-line warning: resume loses one checkpoint interval."""
    for path in reversed(step_checkpoints(root)):
        try:
            state, config = load_checkpoint(path)
            return path, state, config, load_extra_state(path)
        except ValueError as e:
            log.warning("skipping damaged checkpoint %s: %s", path, e)
    return None
