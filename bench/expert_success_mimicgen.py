"""Scripted-expert success on our MimicGen-style tasks (or any task with a registered expert).

Runs N seeded episodes per task on a physics-only robosuite env (no rendering: the experts read
the simulator, and rendering does not change the dynamics) and prints one table row per task:
successes/N, mean steps of the successful episodes, wall seconds per episode. An episode
succeeds when the task's success holds for 3 consecutive steps within the horizon.

    python bench/expert_success_mimicgen.py                       # Coffee and MugCleanup, 50 seeds
    python bench/expert_success_mimicgen.py --tasks Coffee --episodes 5
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import robosuite  # noqa: E402
from robosuite.controllers import load_composite_controller_config  # noqa: E402

import synih.envs.experts  # noqa: E402,F401  (registers every expert)
import synih.envs.tasks  # noqa: E402,F401  (registers the Coffee / MugCleanup envs)
from synih.envs.experts import make_expert, run_expert_episode, supported_tasks  # noqa: E402

DEFAULT_HORIZON = {"Coffee": 400, "MugCleanup": 500}


def run_task(task: str, episodes: int, seed: int, horizon: int | None = None) -> dict:
    """Success statistics of the ``task`` expert over seeds ``seed .. seed + episodes - 1``.

    Episode i resets the env's generator to ``seed + i`` (object placement, robot noise) and
    gives the expert ``default_rng(10_000 + seed + i)`` (its style and noise)."""
    horizon = horizon or DEFAULT_HORIZON.get(task, 400)
    env = robosuite.make(
        task, robots="Panda", controller_configs=load_composite_controller_config(robot="Panda"),
        has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False,
        hard_reset=False, ignore_done=True, horizon=horizon, seed=seed,
    )
    successes, steps, t0 = [], [], time.perf_counter()
    for i in range(episodes):
        env.rng.bit_generator.state = np.random.default_rng(seed + i).bit_generator.state
        env.reset()
        result = run_expert_episode(env, make_expert(task, np.random.default_rng(10_000 + seed + i)), horizon)
        successes.append(result.success)
        if result.success:
            steps.append(result.steps)
    seconds = (time.perf_counter() - t0) / episodes
    env.close()
    failed = [seed + i for i, ok in enumerate(successes) if not ok]
    return dict(task=task, successes=sum(successes), n=episodes, mean_steps=float(np.mean(steps)) if steps else
                float("nan"), s_per_episode=seconds, failed_seeds=failed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["Coffee", "MugCleanup"], choices=supported_tasks())
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error(f"--episodes: expected >= 1, got {args.episodes}")
    rows = [run_task(t, args.episodes, args.seed) for t in args.tasks]
    print("| task | successes/N | mean steps (successes) | s/episode | failed seeds |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['task']} | {r['successes']}/{r['n']} | {r['mean_steps']:.0f} | {r['s_per_episode']:.1f} | "
              f"{r['failed_seeds'] or '-'} |")


if __name__ == "__main__":
    main()
