"""Re-render a demonstration file from its ``states`` into our schema (images + camera poses), or
into the agent view reprojected into the in-hand camera (:func:`render_warps`; for a recording
with its agent camera's depth, :func:`reproject_recorded` does the same without a replay).

For robomimic files that carry ``states`` and ``model_file`` but no images (the public
``low_dim`` files) or for re-rendering our own files at another resolution. Like robomimic's
``dataset_states_to_obs.py``: per demo, rebuild the sim from ``model_file``, then set each
flattened state, forward and render. Demos are rendered in parallel worker processes (spawn,
one env per process); the parent writes them in order through the crash-safe DemoWriter,
keeping each demo's name, its ``mask/train`` / ``mask/valid`` split, actions, states, rewards,
dones and, where the source has them, its proprio observations.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from pathlib import Path

import numpy as np
import torch

from synih import keys
from synih.data import schema
from synih.data.collect import env_config_from_env_args
from synih.data.hdf5 import DemoWriter, Episode, open_dataset

_WORKER: dict = {}


def _init(config, src_path: str, warp_size: int | None = None) -> None:
    torch.set_num_threads(1)
    try:  # a raising Pool initializer makes the pool respawn workers forever: report it instead
        from synih.envs import make_env

        _WORKER.update(env=make_env(config), src=open_dataset(src_path, require_rendered=False), size=warp_size)
    except Exception as e:
        _WORKER["error"] = f"{type(e).__name__}: {e}"


def render_demo(env, ep: Episode) -> Episode:
    """``ep`` with every rendered field (images, camera poses) replayed from its states in ``env``;
    proprio is kept from ``ep`` where present, else taken from the replay."""
    frames = [env.reset_to_state(s, model_file=ep.model_file if t == 0 else None) for t, s in enumerate(ep.states)]
    obs = schema.tensordict_to_obs(torch.stack(frames))
    for f in schema.PROPRIO_FIELDS:
        if f.name in ep.obs:
            obs[f.name] = np.asarray(ep.obs[f.name], dtype=f.dtype)
    return Episode(actions=ep.actions, states=ep.states, rewards=ep.rewards, dones=ep.dones, obs=obs,
                   model_file=ep.model_file, attrs=ep.attrs)


def _render(name: str):
    if "error" in _WORKER:
        raise RuntimeError(f"rerender worker could not start: {_WORKER['error']}")
    src = _WORKER["src"]
    return name, render_demo(_WORKER["env"], src.episode(name, fields=schema.DEMO_FIELDS + schema.PROPRIO_FIELDS))


class _Serial:
    def imap(self, fn, it):
        return map(fn, it)

    def terminate(self):
        for k in ("src", "env"):
            if k in _WORKER:
                _WORKER[k].close()
        _WORKER.clear()

    join = lambda self: None


def rerender(src_path, dst_path, image_size: int = 84, workers: int = 2, *, compression: str | None = "gzip",
             progress: bool = True) -> dict:
    """Write ``dst_path``: ``src_path``'s demos with images and camera poses rendered at
    ``image_size`` (square) from their states. ``workers`` processes (0: this process).
    Returns {"demos", "seconds", "seconds_per_demo"}. ``dst_path`` must differ from ``src_path``.
    """
    from tqdm.auto import tqdm

    src_path, dst_path = Path(src_path), Path(dst_path)
    if src_path.resolve() == dst_path.resolve():
        raise ValueError(f"rerender: dst_path {dst_path} must differ from src_path")
    with open_dataset(src_path, require_rendered=False) as src:
        env_args, demos = src.env_args, list(src.demos)
        valid = set(src.mask("valid"))
    config = env_config_from_env_args(env_args, image_size)
    t0 = time.perf_counter()
    if workers == 0:
        _init(config, str(src_path))
        pool = _Serial()
    else:
        pool = mp.get_context("spawn").Pool(workers, initializer=_init, initargs=(config, str(src_path)))
    try:
        with DemoWriter(dst_path, env_args, compression=compression) as writer:
            for name, ep in tqdm(pool.imap(_render, demos), total=len(demos), desc="rerender", unit="demo",
                                 disable=not progress):
                writer.add(ep, name=name, split="valid" if name in valid else "train")
    finally:
        pool.terminate()
        pool.join()
    dt = time.perf_counter() - t0
    return {"demos": len(demos), "seconds": dt, "seconds_per_demo": dt / len(demos)}


def _warp(name: str):
    if "error" in _WORKER:
        raise RuntimeError(f"rerender worker could not start: {_WORKER['error']}")
    from synih.transforms import ReprojectAgentView

    env, ep = _WORKER["env"], _WORKER["src"].episode(name, fields=schema.DEMO_FIELDS)
    frames = torch.stack([env.reset_to_state(s, model_file=ep.model_file if t == 0 else None)
                          for t, s in enumerate(ep.states)])
    av = keys.AV_IMAGE_NVS if env.config.nvs_image_size else keys.AV_IMAGE
    return name, ReprojectAgentView(_WORKER["size"], av)(frames).select(keys.AV_WARP, keys.T_AV_IH)


def render_warps(src_path, out_dir, order: dict[str, list[str]], size: int, source_size: int | None = None,
                 workers: int = 2, progress: bool = True) -> dict:
    """Write ``out_dir``: per split of ``order`` ({split: demo names}), a memmap TensorDict [frames]
    of every frame's ``keys.AV_WARP`` (the agent view at ``source_size``, default the file's image
    size, reprojected into the in-hand camera at ``size``; uint8 [3, size, size]) and its
    ``keys.T_AV_IH``, the demos' frames concatenated in the given order (a buffer's). Replayed from
    the states in ``workers`` spawned processes (0: this one); written to a temporary directory and
    renamed. Returns {"frames", "seconds"}."""
    import dataclasses

    from tqdm.auto import tqdm

    out = Path(out_dir)
    with open_dataset(src_path) as src:  # its agent views give the size the policy reads
        env_args, image_hw = src.env_args, src.image_hw
    config = env_config_from_env_args(env_args, int(image_hw[0]))
    config = dataclasses.replace(config, render_cameras=(keys.AGENTVIEW,), nvs_depth=True,
                                 nvs_image_size=int(source_size) if source_size else None)
    names = [n for split in order.values() for n in split]
    t0 = time.perf_counter()
    if workers == 0:
        _init(config, str(src_path), int(size))
        pool = _Serial()
    else:
        pool = mp.get_context("spawn").Pool(workers, initializer=_init, initargs=(config, str(src_path), int(size)))
    done = {}
    try:
        for name, frames in tqdm(pool.imap(_warp, names), total=len(names), desc="reproject", unit="demo",
                                 disable=not progress):
            done[name] = frames
    finally:
        pool.terminate()
        pool.join()
    _write_splits(done, order, out)
    return {"frames": sum(len(f) for f in done.values()), "seconds": time.perf_counter() - t0}


def reproject_recorded(src_path, out_dir, order: dict[str, list[str]], size: int, progress: bool = True) -> dict:
    """:func:`render_warps` for a recording: the same ``out_dir`` layout, reprojected from the
    recorded agent view and its recorded depth (``obs/agentview_depth``, an RGB-D camera's) instead
    of a replay. Raises a one-line ValueError naming the file when it has no depth."""
    from tqdm.auto import tqdm

    from synih.transforms import ReprojectAgentView

    t0, done = time.perf_counter(), {}
    reproject = ReprojectAgentView(int(size), keys.AV_IMAGE)
    with open_dataset(src_path) as src:
        names = [n for split in order.values() for n in split]
        for name in tqdm(names, desc="reproject", unit="demo", disable=not progress):
            ep = src.episode(name, fields=(*schema.ALL_FIELDS, schema.DEPTH_FIELD))
            if schema.DEPTH_FIELD.name not in ep.obs:
                raise ValueError(f"{src_path}: {name} has no {schema.DEPTH_FIELD.name}, the agent view's depth that the "
                                 "reprojection reads (import the recording with its RGB-D agent camera's depth)")
            frames = schema.obs_to_tensordict(ep.obs, [len(ep)])
            depth = torch.from_numpy(np.asarray(ep.obs[schema.DEPTH_FIELD.name], dtype=np.float32)).movedim(-1, -3)
            frames.set(keys.AV_DEPTH, depth)
            done[name] = reproject(frames).select(keys.AV_WARP, keys.T_AV_IH)
    _write_splits(done, order, Path(out_dir))
    return {"frames": sum(len(f) for f in done.values()), "seconds": time.perf_counter() - t0}


def _write_splits(done: dict, order: dict[str, list[str]], out: Path) -> None:
    """Per split of ``order``, the frames of ``done`` ({demo: TensorDict [T]}) concatenated in
    that order as one memmap TensorDict ``out/<split>``; written to a temporary directory and
    renamed over ``out``."""
    import os
    import shutil

    from synih.files import temp_name

    tmp = temp_name(out, suffix="")
    try:
        for split, split_names in order.items():
            torch.cat([done[n] for n in split_names]).memmap_(tmp / split)
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
