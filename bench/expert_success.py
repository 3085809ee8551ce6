"""Success rate of the scripted experts over fresh robosuite seeds (physics only, no rendering).

For each task and each seed s in [start, start + N): a fresh ``robosuite.make(task, seed=s)``
(the seed drives robosuite's placement sampler, which reads ``env.rng``, not ``np.random``), one
reset, and one expert episode with ``np.random.default_rng(s)`` until success has held 3 steps
or the 400-step horizon ends. Prints a Markdown table: successes/N, rate, mean steps of the
successful episodes, seconds per episode (reset + rollout; env creation, ~1 s, excluded).

    python bench/expert_success.py --tasks Lift PickPlaceCan NutAssemblySquare Stack --seeds 50
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np
import robosuite
from robosuite.utils.log_utils import ROBOSUITE_DEFAULT_LOGGER

from synih.envs.experts import make_expert, run_expert_episode, supported_tasks

HORIZON = 400
SUCCESS_HOLD = 3


def make_plain_env(task: str, seed: int, horizon: int = HORIZON):
    """A robosuite env without cameras or renderer, Panda + the default OSC pose controller."""
    return robosuite.make(
        task, robots="Panda", has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False,
        control_freq=20, horizon=horizon, hard_reset=False, ignore_done=True, seed=seed,
    )


def run_task(task: str, seeds: range) -> dict:
    """Run one episode per seed; returns counts, mean steps to success and seconds per episode."""
    steps, seconds, failed = [], [], []
    for s in seeds:
        env = make_plain_env(task, s)
        start = time.perf_counter()
        env.reset()
        result = run_expert_episode(env, make_expert(task, np.random.default_rng(s)), HORIZON, SUCCESS_HOLD)
        seconds.append(time.perf_counter() - start)
        env.close()
        if result.success:
            steps.append(result.steps)
        else:
            failed.append(s)
    return {"task": task, "n": len(seeds), "ok": len(steps), "steps": steps, "seconds": seconds, "failed": failed}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=list(supported_tasks()), help="robosuite env names")
    p.add_argument("--seeds", type=int, default=50, help="episodes (seeds) per task")
    p.add_argument("--start-seed", type=int, default=0)
    args = p.parse_args()
    for t in args.tasks:
        if t not in supported_tasks():
            p.error(f"--tasks: no expert for {t!r}; supported: {', '.join(supported_tasks())}")
    if args.seeds < 1:
        p.error(f"--seeds: expected >= 1, got {args.seeds}")
    ROBOSUITE_DEFAULT_LOGGER.setLevel(logging.WARNING)
    seeds = range(args.start_seed, args.start_seed + args.seeds)
    print(f"seeds {seeds.start}..{seeds.stop - 1}, horizon {HORIZON}, success held {SUCCESS_HOLD} steps\n")
    print("| task | successes/N | rate | mean steps to success | s / episode | failed seeds |")
    print("|---|---|---|---|---|---|")
    for t in args.tasks:
        r = run_task(t, seeds)
        mean_steps = f"{np.mean(r['steps']):.0f}" if r["steps"] else "-"
        print(f"| {t} | {r['ok']}/{r['n']} | {r['ok'] / r['n']:.0%} | {mean_steps} | "
              f"{np.mean(r['seconds']):.2f} | {' '.join(map(str, r['failed'])) or '-'} |", flush=True)


if __name__ == "__main__":
    main()
