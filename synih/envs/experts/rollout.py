"""Run one expert episode on a plain robosuite env until success holds or the horizon ends."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass(frozen=True)
class EpisodeResult:
    """success: success held ``success_hold`` consecutive steps; steps: env steps taken;
    actions: (steps, 7) float64 actions sent."""

    success: bool
    steps: int
    actions: np.ndarray


def run_expert_episode(
    env,
    expert,
    horizon: int,
    success_hold: int = 3,
    on_step: Callable[[int, np.ndarray], None] | None = None,
) -> EpisodeResult:
    """Step ``env`` (already reset) with ``expert`` (reset here) for at most ``horizon`` steps.

    Stops once ``env._check_success()`` has held for ``success_hold`` consecutive steps, so demos
    end shortly after the task is solved. ``on_step(t, action)`` is called after each step (e.g.
    to record observations).
    """
    if horizon < 1 or success_hold < 1:
        raise ValueError(f"horizon/success_hold: expected >= 1, got {horizon}/{success_hold}")
    expert.reset(env)
    actions, streak = [], 0
    for t in range(horizon):
        a = expert.act(env)
        env.step(a)
        actions.append(a)
        if on_step is not None:
            on_step(t, a)
        streak = streak + 1 if env._check_success() else 0
        if streak >= success_hold:
            break
    return EpisodeResult(success=streak >= success_hold, steps=len(actions), actions=np.asarray(actions))
