"""Frames per second of RobosuiteEnv: one serial env vs ParallelEnv and MultiSyncCollector workers.

Random policy, the cameras of --cameras (default both) at --image-size px, cheap render unless
--full-render. Start-up (worker spawn, first reset) is excluded: each measurement runs a warm-up
batch first. A "frame" is one env step of one env. Prints a Markdown table.

    python bench/env_fps.py --task Lift --steps 40 --workers 1 2 4
"""

from __future__ import annotations

import argparse
import time

import torch

from synih import keys
from synih.envs import EnvConfig, env_factory, make_env


def _serial(config: EnvConfig, steps: int) -> tuple[int, float]:
    env = make_env(config)
    try:
        env.rollout(5, break_when_any_done=False)  # warm-up
        start = time.perf_counter()
        env.rollout(steps, break_when_any_done=False)
        return steps, time.perf_counter() - start
    finally:
        env.close()


def _parallel(config: EnvConfig, steps: int, workers: int) -> tuple[int, float]:
    from torchrl.envs import ParallelEnv

    env = ParallelEnv(workers, env_factory(config))
    try:
        env.rollout(5, break_when_any_done=False)
        start = time.perf_counter()
        env.rollout(steps, break_when_any_done=False)
        return steps * workers, time.perf_counter() - start
    finally:
        env.close(raise_if_closed=False)


def _multisync(config: EnvConfig, steps: int, workers: int) -> tuple[int, float]:
    from torchrl.collectors import MultiSyncCollector

    batch = 10 * workers
    n_batches = max(1, (steps * workers) // batch)
    collector = MultiSyncCollector(
        [env_factory(config)] * workers, policy=None, frames_per_batch=batch, total_frames=batch * (n_batches + 1)
    )
    try:
        it = iter(collector)
        next(it)  # warm-up batch (includes the workers' first resets)
        start = time.perf_counter()
        frames = sum(b.numel() for b in it)
        return frames, time.perf_counter() - start
    finally:
        collector.shutdown()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="Lift")
    parser.add_argument("--steps", type=int, default=40, help="env steps per env (per worker) to time")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--image-size", type=int, default=84)
    parser.add_argument("--cameras", nargs="+", default=list(keys.CAMERAS), choices=list(keys.CAMERAS))
    parser.add_argument("--modes", nargs="+", default=["parallel", "multisync"], choices=["parallel", "multisync"])
    parser.add_argument("--full-render", action="store_true", help="MSAA, shadows, reflections, skybox on")
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = EnvConfig(
        args.task,
        image_size=args.image_size,
        render_cameras=tuple(args.cameras),
        cheap_render=not args.full_render,
        horizon=10**6,
    )
    rows = []
    frames, seconds = _serial(config, args.steps)
    serial_fps = frames / seconds
    rows.append(("serial env", 1, frames, seconds))
    runners = {"parallel": ("ParallelEnv rollout", _parallel), "multisync": ("MultiSyncCollector", _multisync)}
    for mode in args.modes:
        name, run = runners[mode]
        for workers in args.workers:
            frames, seconds = run(config, args.steps, workers)
            rows.append((name, workers, frames, seconds))
    cams = "+".join(args.cameras)
    render = "full" if args.full_render else "cheap"
    print(f"\n{args.task}, cameras {cams} at {args.image_size} px, {render} render, random policy\n")
    print("| mode | workers | frames | s | frames/s | ratio vs serial |")
    print("|---|---|---|---|---|---|")
    for name, workers, frames, seconds in rows:
        fps = frames / seconds
        print(f"| {name} | {workers} | {frames} | {seconds:.1f} | {fps:.1f} | {fps / serial_fps:.2f} |")


if __name__ == "__main__":
    main()
