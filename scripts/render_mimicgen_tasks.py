"""Render our Coffee and MugCleanup scenes to PNGs for the docs (and for a look by eye).

For each task: the agent view and the Panda in-hand view at 84 px and 256 px at reset
(``<prefix>_<camera>_<size>.png``), and the agent view at 256 px mid-task, after the expert
has run until a telling phase (``<prefix>_agentview_256_mid.png``: pod in hand over the
holder / mug over the open drawer). Images are flipped upright (robosuite renders OpenGL
bottom-up).

    MUJOCO_GL=egl python scripts/render_mimicgen_tasks.py --out docs/images
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import robosuite  # noqa: E402
from PIL import Image  # noqa: E402
from robosuite.controllers import load_composite_controller_config  # noqa: E402

import synih.envs.experts  # noqa: E402,F401  (registers every expert)
import synih.envs.tasks  # noqa: E402,F401
from synih import keys  # noqa: E402
from synih.envs.experts import make_expert  # noqa: E402

TASKS = {"Coffee": ("coffee", "insert"), "MugCleanup": ("mug_cleanup", "lower")}
CAMERA_FILE_NAMES = {keys.AGENTVIEW: "agentview", keys.EYE_IN_HAND: "eye_in_hand"}


def _save(img: np.ndarray, path: Path) -> None:
    tmp = path.with_suffix(".tmp.png")
    Image.fromarray(img).save(tmp)
    os.replace(tmp, path)


def render_task(task: str, out: Path, seed: int = 0) -> list[Path]:
    prefix, mid_phase = TASKS[task]
    env = robosuite.make(
        task, robots="Panda", controller_configs=load_composite_controller_config(robot="Panda"),
        has_renderer=False, has_offscreen_renderer=True, use_camera_obs=False,
        hard_reset=False, ignore_done=True, seed=seed,
    )
    env.reset()
    written = []

    def shot(camera: str, size: int, suffix: str = "") -> None:
        img = env.sim.render(camera_name=camera, width=size, height=size)[::-1]
        path = out / f"{prefix}_{CAMERA_FILE_NAMES[camera]}_{size}{suffix}.png"
        _save(np.ascontiguousarray(img), path)
        written.append(path)

    for camera in keys.CAMERAS:
        for size in (84, 256):
            shot(camera, size)
    expert = make_expert(task, np.random.default_rng(seed))
    expert.reset(env)
    for _ in range(env.horizon):
        env.step(expert.act(env))
        if expert.phase == mid_phase:
            break
    shot(keys.AGENTVIEW, 256, "_mid")
    env.close()
    return written


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/images"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for task in TASKS:
        for path in render_task(task, args.out, args.seed):
            print(path)


if __name__ == "__main__":
    main()
