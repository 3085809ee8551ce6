"""Registry of scripted experts by robosuite env name (``register_expert``, ``make_expert``)."""

from __future__ import annotations

from typing import Callable

import numpy as np

_EXPERTS: dict[str, Callable[[np.random.Generator], object]] = {}


def register_expert(env_name: str):
    """Class decorator: make ``make_expert(env_name, rng)`` build this expert class."""

    def deco(cls):
        if env_name in _EXPERTS:
            raise ValueError(f"expert for {env_name!r} already registered ({_EXPERTS[env_name].__name__})")
        _EXPERTS[env_name] = cls
        return cls

    return deco


def supported_tasks() -> tuple[str, ...]:
    """robosuite env names that have an expert."""
    return tuple(sorted(_EXPERTS))


def make_expert(env_name: str, rng: np.random.Generator):
    """The scripted expert for robosuite env ``env_name``, randomised by ``rng``."""
    if env_name not in _EXPERTS:
        raise ValueError(f"env_name: no scripted expert for {env_name!r}; supported: {', '.join(supported_tasks())}")
    return _EXPERTS[env_name](rng)
