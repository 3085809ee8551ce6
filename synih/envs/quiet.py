"""Import robosuite without its start-up noise.

robosuite announces, on every import (so once per eval/collection worker too), optional pieces
synih never uses: the ``robosuite_models`` robots, the mink IK of the GR1 humanoid, a private
macro file, and gym for its ``GymWrapper`` (two bare ``print`` calls, when ``robosuite.wrappers``
is first imported), plus an INFO line for every controller config it loads. :func:`import_robosuite` drops exactly those messages; any other output of the import, and
every later robosuite warning, passes unchanged.
"""

from __future__ import annotations

import contextlib
import io
import logging
import sys

NOISE = (  # message prefixes of robosuite's start-up announcements about parts synih does not use
    "Could not import robosuite_models",
    "Could not load the mink-based whole-body IK",
    "WARNING! gymnasium is not installed",
    "Warning: make sure gym is installed",
    "Loading controller configuration from",
    "No private macro file found",
    "It is recommended to use a private macro file",
    "To setup, run:",
)


class _DropNoise(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.getMessage()).startswith(NOISE)


def quiet_logs() -> None:
    """Drop :data:`NOISE` from robosuite's log and PyOpenGL's "No OpenGL_accelerate module" line
    (logged when mujoco's EGL backend is first imported, whoever imports it first)."""
    logger = logging.getLogger("robosuite_logs")
    if not any(isinstance(f, _DropNoise) for f in logger.filters):
        logger.addFilter(_DropNoise())
    logging.getLogger("OpenGL.acceleratesupport").setLevel(logging.WARNING)


def import_robosuite():
    """``import robosuite`` with :data:`NOISE` removed from its log and stdout; returns the module."""
    quiet_logs()
    if "robosuite" in sys.modules:
        return sys.modules["robosuite"]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        import robosuite
        import robosuite.wrappers  # noqa: F401  (prints about gym on first import)
    for line in out.getvalue().splitlines():
        if line.strip() and not line.startswith(NOISE):
            print(line)
    return robosuite
