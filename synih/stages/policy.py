"""The policy stage: the artifact key of a policy and its training, with a record of the precision
and processor it trained in.
"""

from __future__ import annotations

import copy
import json
import platform
from pathlib import Path

import torch
from omegaconf import DictConfig

from synih.stages.collect import demos_buffer, ensure_demos
from synih.stages.common import dataclass_from, train_logged
from synih.stages.inputs import nvs_buffer
from synih.stages.settings import PolicySettings, settings_from
from synih.stages.synthesizer import synthesizer_dir


def av_only_cameras(s: PolicySettings) -> tuple[str, ...]:
    """The view config's policy cameras without the in-hand one: the policy of the two-stage
    protocol's first stage (it acts before any in-hand image exists)."""
    from synih import keys

    cameras = tuple(c for c in s.views.policy_cameras if c != keys.EYE_IN_HAND)
    if not cameras:
        raise ValueError(f"views={s.views.name}: the two-stage protocol needs a camera besides the in-hand one")
    return cameras


def synth_ih_prob(s: PolicySettings, cameras: tuple[str, ...]) -> float:
    """``policy.train.synth_ih_prob`` where the policy reads the in-hand camera (else 0)."""
    from synih import keys

    return s.synth_ih_prob if keys.EYE_IN_HAND in cameras else 0.0


CHECKPOINT_KEYS = ("checkpoint_every", "keep_checkpoints")  # when a run writes checkpoints and how many it keeps


def policy_spec(s: PolicySettings | DictConfig, cameras: tuple[str, ...], data_fp: dict,
                synth: dict | None = None) -> dict:
    """What a policy artifact's hash covers. ``synth``: the synthesizer whose in-hand views it
    trained on (synth_ih_prob > 0); the setting at its default 0 leaves the hash as it was. A
    composed config stands for its settings (:func:`synih.stages.settings.settings_from`)."""
    if isinstance(s, DictConfig):
        s = settings_from(s).policy
    policy = copy.deepcopy(s.values)
    for key in ("synth_ih_prob", *CHECKPOINT_KEYS):  # the synthesizer is in ``synth``; checkpoints do not change the model
        policy["train"].pop(key, None)
    task, hw = s.demos.task, s.demos.image_hw
    spec = {"task": task.name, "data": data_fp, "cameras": list(cameras),
            "backbone": copy.deepcopy(s.backbone), "policy": policy, "pred_horizon": task.pred_horizon,
            "image_size": list(hw) if task.recorded_hw else hw[0], "seed": s.seed}
    if synth:
        spec["synth_ih"] = synth
    return spec


def policy_configs(s: PolicySettings, cameras: tuple[str, ...] | None = None):
    """(PolicyConfig, TrainerConfig) from ``policy``, ``backbone``, ``task`` and the cameras
    (default: the view config's ``policy_cameras``), each validated."""
    from synih.modules.policy import PolicyConfig
    from synih.training.policy_trainer import TrainerConfig

    model = {k: v for k, v in s.values.items() if k not in ("train", "batch_size")}
    backbone = {k: v for k, v in s.backbone.items() if k != "name"}
    policy_cfg = dataclass_from(PolicyConfig, {**model, **backbone}, "policy/backbone", objective=s.backbone["name"],
                                image_size=s.demos.image_hw, pred_horizon=int(s.demos.task.pred_horizon),
                                cameras=tuple(cameras or s.views.policy_cameras))
    train = {k: v for k, v in s.values["train"].items() if k != "synth_ih_prob"}
    trainer_cfg = dataclass_from(TrainerConfig, train, "policy.train", device=s.artifacts.device)
    return policy_cfg, trainer_cfg


def policy_id(s: PolicySettings, cameras: tuple[str, ...]) -> str:
    """The artifact hash of the policy :func:`stage_policy` trains on ``cameras``, without training
    it: what names its evaluations (:func:`synih.eval_cache.eval_spec`). Cameras without the
    in-hand one only: those policies never train on synthesized views."""
    from synih import keys
    from synih.artifacts import Artifact
    from synih.data.buffer import fingerprint

    if keys.EYE_IN_HAND in cameras:
        raise ValueError(f"policy_id: cameras {cameras} read the in-hand view; train it with stage_policy")
    return Artifact(s.artifacts.root, "policy", policy_spec(s, tuple(cameras), fingerprint(ensure_demos(s.demos)))).hash


def stage_policy(s: PolicySettings, cameras: tuple[str, ...] | None = None) -> Path:
    """Train (or reuse) the policy reading ``cameras`` (default: the view config's
    ``policy_cameras``), so view configs with the same cameras (the real or the synthesized
    in-hand view) share one policy. Returns the EMA policy directory."""
    from synih.artifacts import Artifact
    from synih.distributed import from_rank0, rank
    from synih.training.policy_run import train_policy

    cameras = tuple(cameras or s.views.policy_cameras)
    reads = "+".join(cameras)
    buffer, fp = demos_buffer(s.demos)
    prob, synth, synth_frames = synth_ih_prob(s, cameras), None, None
    if prob > 0:  # trained on the synthesizer's in-hand views too (an arm beyond the paper)
        from synih.artifacts import config_hash

        nvs_dir = synthesizer_dir(s.synth)
        sampler = s.synth.sampler
        synth = {"prob": prob, "nvs": nvs_dir.parent.name, "sampler": sampler}
    art = Artifact(s.artifacts.root, "policy", policy_spec(s, cameras, fp, synth))
    if from_rank0(art.done):  # one decision for all the processes training together
        print(f"[policy] reusing {art.dir} ({reads})")
        return _record_task(s, art.dir / "policy")
    policy_cfg, trainer_cfg = policy_configs(s, cameras)
    if synth is not None:
        from synih.training.cotrain import synthesized_in_hand
        from synih.transforms import synthesis_kwargs

        kw = {k: v for k, v in synthesis_kwargs(sampler).items() if k != "compile"}
        key = f"{synth['nvs']}-{config_hash({**sampler, 'noise': 'per_frame', 'calls': 'per_frame'})}"  # NVSModule's per-frame synthesis
        synth_frames = synthesized_in_hand(nvs_buffer(s.synth)[0], nvs_dir, kw, key, device=s.artifacts.device)
        print(f"[policy] {synth_frames.shape[0]} synthesized in-hand training frames from {nvs_dir}")

    label = reads + (f"-synth{prob:g}" if synth else "")

    def train(d: Path, logger):
        from synih.files import write_json

        if rank() == 0:
            write_json(d / TRAINED_ON, trained_on(trainer_cfg.amp, trainer_cfg.device))
        train_policy(buffer, policy_cfg, trainer_cfg, d, logger=logger, batch_size=int(s.values["batch_size"]),
                     seed=int(s.seed), synth_in_hand=synth_frames, synth_prob=prob)

    task, backbone = s.demos.task.name, s.backbone["name"]
    train_logged(s.artifacts.log, art, f"policy-{task}-{label}-{backbone}", trainer_cfg.num_steps, "policy",
                 train, f"[policy] trained {label} {backbone} on {task}")
    return _record_task(s, art.dir / "policy")


TRAINED_ON = "trained_on.json"  # beside a policy artifact's model: the precision and processor it trained in


def trained_on(amp: str, device: str) -> dict:
    """What a model trains in, as results report it: the autocast precision ``amp`` resolves to on
    ``device`` (a CPU without AMX trains in fp32, one with AMX in bf16: their policies differ) and the
    processor's name."""
    from synih.modules.nvs import autocast_dtype

    dev = torch.device(device)
    dtype = autocast_dtype(str(amp), dev)
    if dev.type == "cuda":
        name = torch.cuda.get_device_name(dev)
    else:
        name = next((line.split(":", 1)[1].strip() for line in _cpuinfo().splitlines() if line.startswith("model name")),
                    platform.processor() or platform.machine())
        name += " (AMX)" if " amx_bf16" in _cpuinfo() else ""
    return {"precision": "bf16" if dtype == torch.bfloat16 else "fp32", "device": dev.type, "processor": name}


def _cpuinfo() -> str:
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""


def policy_trained_on(policy_dir: Path) -> dict | None:
    """The training record of a policy artifact (:func:`trained_on`), None for one trained before it was kept."""
    path = Path(policy_dir).parent / TRAINED_ON
    return json.loads(path.read_text()) if path.is_file() else None


def _record_task(s: PolicySettings, policy_dir: Path) -> Path:
    """Write ``task.json`` (task name, robosuite env, robot) beside the policy's weights, so that
    deployment knows where the policy acts without reading the training configs."""
    from synih.distributed import rank
    from synih.files import write_json

    record = {"task": s.demos.task.name, "env_name": s.demos.task.env_name, "robot": s.demos.task.robot}
    path = policy_dir / "task.json"
    if rank() == 0 and (not path.exists() or json.loads(path.read_text()) != record):
        write_json(path, record)
    return policy_dir
