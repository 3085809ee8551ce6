"""Load a script of bench/ as a module (bench/ is a folder of scripts, not a package)."""

from __future__ import annotations

import functools
import importlib.util
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench"


@functools.cache
def load(name: str):
    """``bench/<name>.py`` as a module, loaded once per test session."""
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
