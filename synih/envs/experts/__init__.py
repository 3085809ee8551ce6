"""Scripted waypoint experts for robosuite tasks (Lift, PickPlaceCan, NutAssemblySquare, Stack, Coffee, MugCleanup).

``make_expert(env_name, rng)`` returns an expert; ``expert.reset(env)`` after ``env.reset()``,
then ``env.step(expert.act(env))``. ``run_expert_episode`` runs one episode to success.
A new task registers its expert class with ``@register_expert("EnvName")`` in its own module
and is imported below.
"""

from . import can, lift, mimicgen, square, stack  # noqa: F401  (register the experts)
from .base import Phase, Target, WaypointExpert
from .registry import make_expert, register_expert, supported_tasks
from .rollout import EpisodeResult, run_expert_episode

__all__ = [
    "EpisodeResult",
    "Phase",
    "Target",
    "WaypointExpert",
    "make_expert",
    "register_expert",
    "run_expert_episode",
    "supported_tasks",
]
