"""Demonstration files (robomimic schema + camera poses): writing, validation, collection,
re-rendering, and the on-disk replay buffer the policy and NVS training sample from.

Imports are kept light: ``synih.data.collect`` / ``synih.data.rerender`` import the envs (robosuite)
only when used.
"""

from synih.data.buffer import DemoBuffer, PolicyWindows, WindowSampler, buffer_dir, build_buffer, load_buffer
from synih.data.hdf5 import DemoReader, DemoWriter, Episode, open_dataset
from synih.data.validate import DatasetError, validate_dataset

__all__ = [
    "DatasetError",
    "DemoBuffer",
    "DemoReader",
    "DemoWriter",
    "Episode",
    "PolicyWindows",
    "WindowSampler",
    "buffer_dir",
    "build_buffer",
    "load_buffer",
    "open_dataset",
    "validate_dataset",
]
