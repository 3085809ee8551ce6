"""What the synthesizer reads: the agent view at ``nvs.model.av_source_size``, reprojected into the
in-hand camera by a sensor's depth or by the depth learned from RGB (``nvs.model.depth``), built
once beside the demonstrations; the learned depth model's stage and its check against the
simulator's depth.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import torch

from synih.stages.collect import demos_buffer, ensure_demos
from synih.stages.common import dataclass_from, train_logged
from synih.stages.settings import SynthSettings


def av_source_size(s: SynthSettings) -> int:
    """``nvs.model.av_source_size``: the size of the agent view the synthesizer reads (0: the policy's)."""
    return int(s.model.get("av_source_size") or 0)


def av_warp(s: SynthSettings) -> bool:
    """``nvs.model.av_warp``: the synthesizer reads the agent view reprojected into the in-hand camera."""
    return bool(s.model.get("av_warp"))


DEPTH_SOURCES = ("sensor", "learned")


def depth_source(s: SynthSettings) -> str:
    """``nvs.model.depth``: where the reprojecting synthesizer's agent-view depth comes from,
    ``sensor`` (the simulator's or an RGB-D camera's) or ``learned`` (predicted from the RGB by
    the depth model of :func:`stage_depth`)."""
    return str(s.model.get("depth") or "sensor")


def learned_depth(s: SynthSettings) -> bool:
    return av_warp(s) and depth_source(s) == "learned"


def nvs_model_settings(s: SynthSettings) -> dict:
    """``nvs.model`` as NVSConfig fields: without ``depth``, which says who feeds the model, not what it is."""
    model = s.model
    model.pop("depth", None)
    return model


def nvs_env_settings(s: SynthSettings) -> dict:
    """The ``EnvConfig`` fields the synthesizer's extra inputs need: the finer agent view
    (``nvs_image_size``) and, to reproject it by a sensor's depth, that depth (``nvs_depth``)."""
    out = {}
    if av_source_size(s):
        out["nvs_image_size"] = av_source_size(s)
    if av_warp(s) and not learned_depth(s):
        out["nvs_depth"] = True
    return out


def beside_demos(s: SynthSettings, name: str, what: str, build, replays: bool = True) -> Path:
    """``data.root/<task>/<name>``, made from the task's demonstrations by ``build(src, path)``
    (which returns the line to print) once, and again when they change: ``<name>.source.json``
    records which it was made from; jobs sharing ``data.root`` take turns (a lock). A build that
    ``replays`` the demonstrations' states is refused for a recording."""
    from synih.artifacts import file_lock
    from synih.data.buffer import fingerprint
    from synih.files import write_json

    if replays and not s.demos.task.simulated:
        raise ValueError(f"{what}: task={s.demos.task.name} is a recording, not a simulated task; its demonstrations "
                         "cannot be replayed")
    src = ensure_demos(s.demos)
    path = src.with_name(name)
    record = path.with_name(path.name + ".source.json")
    with file_lock(path.with_name(path.name + ".lock"), f"{what} of {src}"):
        want = fingerprint(src)
        if path.exists() and record.exists() and json.loads(record.read_text()) == want:
            return path
        line = build(src, path)
        write_json(record, want)
        print(line)
    return path


def reprojected_views(s: SynthSettings, buffer) -> Path:
    """The agent views of ``buffer``'s demonstrations reprojected into the in-hand camera at the
    synthesizer's size: replayed from their states from the agent view at ``nvs.model.av_source_size``
    (else the demonstrations' own; :func:`synih.data.rerender.render_warps`), or for a recording
    from its recorded agent view and depth (:func:`synih.data.rerender.reproject_recorded`):
    ``demos.warp<size>[.from<source>px]`` beside ``demos.hdf5`` (:func:`beside_demos`)."""
    from synih.data.rerender import render_warps, reproject_recorded
    from synih.stages.synthesizer import nvs_configs

    size, source = nvs_configs(s)[0].image_size, av_source_size(s)
    recorded = not s.demos.task.simulated
    if learned_depth(s):
        return predicted_views(s, size)

    def build(src, path):
        order = {split: buffer.demo_names(split) for split in buffer.splits}
        if recorded:
            done = reproject_recorded(src, path, order, size)
        else:
            done = render_warps(src, path, order, size, source or None, workers=max(1, s.demos.workers))
        return f"[nvs] reprojected {done['frames']} agent views into the in-hand camera in {done['seconds']:.0f} s -> {path}"

    return beside_demos(s, f"demos.warp{size}" + (f".from{source}px" if source else ""),
                         "nvs.model.av_warp: the reprojection", build, replays=not recorded)


def predicted_views(s: SynthSettings, size: int) -> Path:
    """:func:`reprojected_views` by the learned depth (``nvs.model.depth=learned``): the agent views
    of :func:`depth_buffer` reprojected by :func:`stage_depth`'s model, no depth read anywhere:
    ``demos.warp<size>[.from<source>px].depth-<model hash>`` beside ``demos.hdf5``."""
    from synih.modules.depth import load_depth
    from synih.training.depth_trainer import write_predicted_warps

    depth_dir, source = stage_depth(s), av_source_size(s)

    def build(src, path):
        done = write_predicted_warps(depth_buffer(s), load_depth(depth_dir), path, size)
        return (f"[nvs] reprojected {done['frames']} agent views into the in-hand camera by the learned depth in "
                f"{done['seconds']:.0f} s -> {path}")

    name = f"demos.warp{size}" + (f".from{source}px" if source else "") + f".depth-{depth_dir.parent.name}"
    return beside_demos(s, name, "nvs.model.depth=learned: the reprojection", build, replays=False)


def depth_buffer(s: SynthSettings):
    """The frames the depth model learns from: the demonstrations with their agent view at
    ``nvs.model.av_source_size`` (re-rendered from their states, RGB only; a recording's as
    recorded), the wrist camera's images and both cameras' poses."""
    size = av_source_size(s)
    if not size:
        return demos_buffer(s.demos)[0]
    from synih.data.buffer import load_buffer

    return load_buffer(rendered_demos(s, size))


def depth_configs(s: SynthSettings):
    """(DepthConfig, DepthTrainerConfig) from ``depth`` (``preset``, ``model`` overrides, ``train``)."""
    from synih.modules.depth import DepthConfig
    from synih.training.depth_trainer import DepthTrainerConfig

    size = av_source_size(s) or s.demos.image_hw[0]
    overrides = {k: v for k, v in s.depth.model.items() if v is not None}
    model = DepthConfig.preset(s.depth.preset, **{**overrides, "image_size": size})
    train = dataclass_from(DepthTrainerConfig, s.depth.train, "depth.train", device=s.artifacts.device,
                           seed=int(s.depth.seed))
    return model, train


def stage_depth(s: SynthSettings) -> Path:
    """Train (or reuse) the agent view's depth model (``nvs.model.depth=learned``) on the
    demonstrations' RGB pairs and poses alone (:mod:`synih.training.depth_trainer`); returns its
    model directory. Its held-out check against the simulator is :func:`depth_check`."""
    from synih.artifacts import Artifact
    from synih.training.depth_trainer import train_depth

    buffer = depth_buffer(s)
    model, train = depth_configs(s)
    spec = {"task": s.demos.task.name, "data": demos_buffer(s.demos)[1], "model": model.to_dict(),
            "train": {k: v for k, v in dataclasses.asdict(train).items() if k != "device"}}
    art = Artifact(s.artifacts.root, "depth", spec)
    if art.done:
        if art.dir not in _REUSED_DEPTH:  # several stages ask for it: said once
            _REUSED_DEPTH.add(art.dir)
            print(f"[depth] reusing {art.dir}")
        return art.dir / "depth"
    train_logged(s.artifacts.log, art, f"depth-{s.demos.task.name}", train.num_steps, "depth",
                 lambda d, logger: train_depth(buffer, model, train, d, logger=logger),
                 f"[depth] trained the agent view's depth on {s.demos.task.name}")
    return art.dir / "depth"


_REUSED_DEPTH: set = set()


def depth_check(s: SynthSettings, frames: int = 64) -> dict | None:
    """The learned depth against the simulator's on ``frames`` held-out frames (AbsRel, delta <
    1.25 on the pixels the wrist camera sees; :func:`synih.training.depth_trainer.depth_errors`),
    with the model's training seconds and its ms per frame; cached beside the model. None for a
    recording without a recorded depth to check against."""
    from synih.files import write_json
    from synih.modules.checkpoint import load_extra_state
    from synih.modules.depth import load_depth
    from synih.training.depth_trainer import depth_errors, reference_depth

    depth_dir = stage_depth(s)
    path = depth_dir.parent / f"depth_check{frames}.json"
    if path.is_file():
        return json.loads(path.read_text())
    buffer = depth_buffer(s)
    held = buffer.spaced_frames("valid" if "valid" in buffer.splits else "train", frames)
    ref = reference_depth(s.demos.path, held, simulated=s.demos.task.simulated)
    if ref is None:
        return None
    from synih import keys

    net = load_depth(depth_dir)
    plain = lambda k: held.get(k).as_subclass(torch.Tensor)  # noqa: E731
    av = plain(keys.AV_IMAGE)
    record = depth_errors(net, av, ref, plain(keys.T_AV_IH), plain(keys.fovy_key(keys.AGENTVIEW)).reshape(-1),
                          plain(keys.fovy_key(keys.EYE_IN_HAND)).reshape(-1))
    t0 = time.perf_counter()
    with torch.no_grad():
        for i in range(min(16, av.shape[0])):
            net(av[i : i + 1])
    record["ms_per_frame"] = 1000.0 * (time.perf_counter() - t0) / min(16, av.shape[0])
    extra = load_extra_state(depth_dir) or {}
    record["train_seconds"] = extra.get("train_seconds")
    record["artifact"] = depth_dir.parent.name
    write_json(path, record)
    return record


def rendered_demos(s: SynthSettings, size: int) -> Path:
    """The task's demonstrations re-rendered from their states at ``size`` px, ``demos.<size>px.hdf5``
    beside ``demos.hdf5`` (:func:`beside_demos`)."""
    from synih.data.rerender import rerender

    def build(src, path):
        done = rerender(src, path, image_size=size, workers=max(1, s.demos.workers))  # atomic (DemoWriter)
        return f"[nvs] rendered {done['demos']} demonstrations at {size} px in {done['seconds']:.0f} s -> {path}"

    return beside_demos(s, f"demos.{size}px.hdf5", f"nvs.model.av_source_size={size}: the rendering", build)


def nvs_buffer(s: SynthSettings):
    """The synthesizer's frames and the demonstrations' fingerprint: the task's buffer, its agent
    views taken from the demonstrations re-rendered at ``nvs.model.av_source_size`` where set
    (:class:`synih.data.buffer.FinerAgentView`), or reprojected into the in-hand camera with
    ``nvs.model.av_warp`` (:class:`synih.data.buffer.ReprojectedAgentView`); the in-hand target
    stays the policy's."""
    buffer, fp = demos_buffer(s.demos)
    if av_warp(s):
        from synih.data.buffer import ReprojectedAgentView

        return ReprojectedAgentView(buffer, reprojected_views(s, buffer)), fp
    size = av_source_size(s)
    if not size:
        return buffer, fp
    from synih.data.buffer import FinerAgentView, load_buffer

    return FinerAgentView(buffer, load_buffer(rendered_demos(s, size))), fp
