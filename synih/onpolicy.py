"""Frames of the states a policy drives to while it acts on the synthesized in-hand view.

A synthesizer trained on demonstrations is as good on held-out demonstration frames as on its
training frames, yet along the trials a policy drives on its views it draws worse: a policy that
drifts reaches states no demonstration visits, and the view degrades most in the trials that fail
(``results.json``, ``nvs.closed_loop``). DAgger's remedy (Ross et al., 2011) applies to the
synthesizer: run the policy on the synthesized view, render the real in-hand camera along the
way (the simulator can; the policy never reads it) and train the synthesizer on those frames too.

:func:`collect_onpolicy_frames` runs such trials through :func:`synih.rollout.evaluate_policy`
(the evaluation's trial, so a seed's trial is the one an evaluation would run) and writes every
env step's synthesizer inputs and real in-hand image, in the buffer's layout, as a memory-mapped
TensorDict; :func:`load_onpolicy_frames` reads it back for
:class:`synih.data.buffer.WithExtraFrames`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from tensordict import TensorDict

from synih import keys
from synih.data import schema
from synih.data.buffer import NVS_KEYS
from synih.envs import EnvConfig
from synih.files import write_json

# What the env gives at each step for a synthesizer's training frame (the real in-hand image under IH_IMAGE_GT).
STEP_KEYS = (keys.AV_IMAGE, keys.IH_IMAGE_GT, keys.T_AV_IH,
             keys.intrinsic_key(keys.AGENTVIEW), keys.intrinsic_key(keys.EYE_IN_HAND),
             keys.fovy_key(keys.AGENTVIEW), keys.fovy_key(keys.EYE_IN_HAND))
FRAMES_DIR = "frames"
TRIALS_FILE = "trials.json"


def trial_frames(steps: TensorDict, episode: int) -> TensorDict:
    """A recorded trial's env steps [T] (``STEP_KEYS``) as synthesizer training frames [T]:
    ``NVS_KEYS``, the real in-hand image as ``keys.IH_IMAGE``, numbered as ``episode``."""
    missing = [k for k in STEP_KEYS if k not in steps.keys(True, True)]
    if missing:
        raise KeyError(f"trial_frames: the recorded steps lack {missing}")
    n = steps.batch_size[0]
    out = TensorDict({k: steps.get(k) for k in STEP_KEYS if k != keys.IH_IMAGE_GT}, batch_size=[n])
    out.set(keys.IH_IMAGE, steps.get(keys.IH_IMAGE_GT))
    out.set(schema.EPISODE, torch.full((n,), int(episode), dtype=torch.int64))
    out.set(schema.STEP, torch.arange(n, dtype=torch.int64))
    return out.select(*NVS_KEYS)


def collect_onpolicy_frames(policy, env_config: EnvConfig, seeds: Sequence[int], out_dir, *, max_steps: int,
                            in_hand_transform_factory: Callable, workers: int = 1,
                            progress: str | None = "on-policy") -> dict:
    """Run ``policy`` (a policy or its directory) once per seed of ``seeds`` on the in-hand view
    ``in_hand_transform_factory`` writes, and write every env step's frame (:func:`trial_frames`)
    to ``out_dir/frames`` and each trial's record to ``out_dir/trials.json``; each trial's video
    (agent view | real | synthesized in-hand) goes to ``out_dir/videos``. ``out_dir`` should be
    a fresh directory (an :class:`synih.artifacts.Artifact` build). Returns the record:
    {"frames", "success_rate", "trials": [{seed, success, frames, psnr}]}; trials whose worker
    kept dying are left out."""
    from synih.rollout import evaluate_policy

    out_dir = Path(out_dir)
    seeds = [int(s) for s in seeds]
    ev = evaluate_policy(policy, env_config, seeds, repeats=1, max_steps=max_steps,
                         in_hand_transform_factory=in_hand_transform_factory, workers=workers, videos=len(seeds),
                         video_dir=out_dir / "videos", progress=progress, keep=STEP_KEYS)
    parts, trials = [], []
    for i, seed in enumerate(seeds):
        steps = ev.steps.get((seed, 0))
        if steps is None:  # errored: no frames
            continue
        parts.append(trial_frames(steps, i))
        psnr = ev.synthesis_psnr.get((seed, 0), [])
        trials.append({"seed": seed, "success": bool(ev.success[i, 0]), "frames": int(steps.batch_size[0]),
                       "psnr": float(np.mean(psnr)) if psnr else None})
    if not parts:
        raise RuntimeError(f"collect_onpolicy_frames: every trial of seeds {seeds} errored; no frames to write")
    frames = torch.cat(parts)
    frames.memmap_(out_dir / FRAMES_DIR)
    record = {"frames": int(frames.batch_size[0]), "success_rate": float(np.mean([t["success"] for t in trials])),
              "trials": trials}
    write_json(out_dir / TRIALS_FILE, record)
    return record


def load_onpolicy_frames(path) -> TensorDict:
    """The frames :func:`collect_onpolicy_frames` wrote under ``path`` (its ``out_dir``), memory-mapped [N]."""
    path = Path(path)
    if not (path / FRAMES_DIR / "meta.json").is_file():
        raise FileNotFoundError(f"{path}: no on-policy frames ({FRAMES_DIR}/meta.json); collect them first")
    return TensorDict.load_memmap(path / FRAMES_DIR)
