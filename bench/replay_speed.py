"""Seconds per demonstration of a replay from its states, what re-rendering and the reprojection of
the agent view do: every demonstration rebuilt from its MJCF (robomimic's replay) against a rebuild
only when the MJCF differs from the one last loaded (``RobosuiteEnv.reset_to_state``; a task's
demonstrations mostly share one). The first arm gives each demonstration a distinct MJCF string
(the same model, one XML comment apart), so both go through the same public call.

    python bench/replay_speed.py data/lift/demos.hdf5 --demos 5 --repeats 3

Both arms render the demonstrations' own cameras at their own size, in this process, one thread.
Prints a Markdown table (medians over ``--repeats``) and checks that both arms render the same
frames.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from synih import keys
from synih.data import schema
from synih.data.collect import env_config_from_env_args
from synih.data.hdf5 import open_dataset
from synih.envs import make_env


def replay(env, episodes, rebuild_each: bool) -> tuple[float, torch.Tensor]:
    """Seconds to replay ``episodes`` and every frame's agent view [frames, 3, H, W]."""
    start, frames = time.perf_counter(), []
    for i, ep in enumerate(episodes):
        xml = ep.model_file + (f"<!-- replay {i} -->" if rebuild_each else "")  # never the plain one loaded last
        for t, state in enumerate(ep.states):
            frames.append(env.reset_to_state(state, model_file=xml if t == 0 else None)[keys.AV_IMAGE])
    return time.perf_counter() - start, torch.stack(frames)


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("demos", help="a demonstration file (data/<task>/demos.hdf5)")
    p.add_argument("--demos", dest="num_demos", type=int, default=5, help="demonstrations replayed per run")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    with open_dataset(args.demos) as src:
        names = list(src.demos)[: args.num_demos]
        episodes = [src.episode(n, fields=schema.DEMO_FIELDS) for n in names]
        env = make_env(env_config_from_env_args(src.env_args, int(src.image_hw[0])))
    frames = sum(len(ep.states) for ep in episodes)
    try:
        replay(env, episodes[:1], rebuild_each=False)  # warm-up: the first rebuild, GL context, caches
        times = {True: [], False: []}
        last = {}
        for _ in range(args.repeats):
            for arm in (True, False):  # interleaved, so a busy machine slows both alike
                seconds, last[arm] = replay(env, episodes, arm)
                times[arm].append(seconds)
    finally:
        env.close()
    if not torch.equal(last[True], last[False]):
        raise SystemExit("replay_speed: the two arms rendered different frames")
    base = statistics.median(times[True])
    rows = []
    print(f"{len(episodes)} demonstrations, {frames} frames, median of {args.repeats}\n")
    print("| replay | s / demo | frames / s | speed-up |\n|---|---|---|---|")
    for arm, name in ((True, "rebuild every demonstration"), (False, "rebuild when the MJCF changes")):
        med = statistics.median(times[arm])
        rows.append({"replay": name, "s_per_demo": med / len(episodes), "frames_per_s": frames / med,
                     "speedup": base / med})
        print(f"| {name} | {med / len(episodes):.2f} | {frames / med:.1f} | {base / med:.2f}x |")
    return rows


if __name__ == "__main__":
    main()
