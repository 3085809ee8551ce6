"""The synthesizer stage: its artifact key, training (from scratch, from a base, or continued from a
shorter run of the same settings), the distilled student, and its held-out metrics.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

from omegaconf import DictConfig

from synih.stages.common import dataclass_from, run_dir, train_logged
from synih.stages.inputs import (
    av_warp,
    depth_check,
    depth_source,
    learned_depth,
    nvs_buffer,
    nvs_model_settings,
    stage_depth,
)
from synih.stages.settings import SynthSettings, settings_from

# Sampler settings that never change the trained model (left out of its hash, so adding them kept old hashes).
SAMPLER_SPEED_KEYS = ("guidance_steps", "amp", "attention", "compile")


LORA_KEYS = ("finetune", "lora_rank", "lora_alpha", "lora_dropout")


def drop_unused_hiding(train: dict) -> dict:
    """``train`` without the gripper-hiding settings when nothing is hidden (they shape nothing
    then, and artifact keys stay those of runs from before the setting existed)."""
    if not train.get("hide_gripper_prob"):
        train.pop("hide_gripper_prob", None)
        train.pop("hide_gripper_size", None)
        train.pop("hide_gripper_decoys", None)
    return train


def model_spec(model: dict | None) -> dict:
    """``nvs.model`` as it shapes the synthesizer: ``av_crop: 0`` (the full agent view alone) and
    ``av_source_size: 0`` (the policy's agent view) and ``av_warp: false`` are left out, and so is
    ``depth: sensor`` (and any depth without ``av_warp``), so those models keep the artifact keys
    they had before the settings existed."""
    model = dict(model or {})
    for key in ("av_crop", "av_source_size", "av_warp"):
        if not model.get(key):
            model.pop(key, None)
    if model.get("depth", "sensor") == "sensor" or not model.get("av_warp"):
        model.pop("depth", None)
    return model


def model_record(s: SynthSettings) -> dict:
    """``nvs=``'s preset and model settings as they shape the synthesizer (:func:`model_spec`);
    a reprojecting synthesizer's record names its depth source (``depth``: sensor | learned)."""
    record = {"preset": s.values["preset"], **model_spec(s.node("model"))}
    if av_warp(s):
        record["depth"] = depth_source(s)
    return record


def nvs_spec(s: SynthSettings | DictConfig, data_fp: dict) -> dict:
    """What defines the trained synthesizer. ``nvs.distill`` and the sampler's speed flags are left
    out, and ``sampler.name=student`` hashes as ``ddim``: the student reuses its teacher's entry.
    A composed config stands for its settings (:func:`synih.stages.settings.settings_from`)."""
    from synih.stages.onpolicy import onpolicy_rounds
    from synih.stages.prior import pretrain_tasks

    if isinstance(s, DictConfig):
        s = settings_from(s).synth
    nvs = copy.deepcopy(s.values)
    nvs.pop("distill", None)
    if not pretrain_tasks(s):  # the settings at their defaults leave the hash as it was
        nvs.pop("pretrain", None)
    if not onpolicy_rounds(s):
        nvs.pop("onpolicy", None)
    elif isinstance(nvs.get("onpolicy"), dict) and nvs["onpolicy"].get("share") is None:
        nvs["onpolicy"].pop("share", None)  # uniform pooling: the key rounds had before the setting existed
    train = nvs.get("train") if isinstance(nvs.get("train"), dict) else {}
    if train.get("num_demos") is None:
        train.pop("num_demos", None)
    drop_unused_hiding(train)
    if isinstance(nvs.get("model"), dict):
        nvs["model"] = model_spec(nvs["model"])
    if train.get("finetune", "full") == "full":  # the LoRA settings do not shape a fully trained model
        for key in LORA_KEYS:
            train.pop(key, None)
    if isinstance(nvs.get("sampler"), dict):
        sampler = {k: v for k, v in nvs["sampler"].items() if k not in SAMPLER_SPEED_KEYS}
        if sampler.get("name") == "student":
            sampler["name"] = "ddim"
        nvs["sampler"] = sampler
    nvs.pop("seed", None)
    return {"task": s.demos.task.name, "data": data_fp, "nvs": nvs, "image_size": s.demos.env.image_size, "seed": s.seed}


def stage_distill(s: SynthSettings) -> Path:
    """Distil (or reuse) the few-step student of ``nvs=``'s trained model (``nvs.distill``); returns
    its model directory. The teacher comes from ``stage_nvs`` (trained or reused)."""
    from synih.artifacts import Artifact
    from synih.training.nvs_distill import DistillConfig, distill_nvs

    teacher_dir = stage_nvs(s)
    buffer, fp = nvs_buffer(s)
    distill_cfg = dataclass_from(DistillConfig, s.node("distill"), "nvs.distill",
                                 device=s.artifacts.device, seed=s.seed)
    spec = {"teacher": str(teacher_dir), "data": fp, "distill": s.node("distill")}
    art = Artifact(s.artifacts.root, "nvs_student", spec)
    if art.done:
        print(f"[distill] reusing {art.dir}")
        return art.dir / "nvs"

    train_logged(s.artifacts.log, art, f"distill-{s.demos.task.name}-{s.name}", distill_cfg.num_steps, "nvs",
                 lambda d, logger: distill_nvs(buffer, teacher_dir, distill_cfg, d, logger=logger),
                 f"[distill] {distill_cfg.student_steps}-step student of {teacher_dir}")
    return art.dir / "nvs"


def synthesizer_dir(s: SynthSettings) -> Path:
    """The model the sampler config names: the distilled student for ``nvs.sampler.name=student``,
    else the trained synthesizer."""
    if s.sampler.get("name") == "student":
        return stage_distill(s)
    return stage_nvs(s)


def nvs_configs(s: SynthSettings):
    """(NVSConfig, NVSTrainerConfig) from ``nvs`` (each validated)."""
    from synih.modules.nvs import NVSConfig
    from synih.training.nvs_trainer import NVSTrainerConfig

    nvs_cfg = NVSConfig.preset(s.values["preset"], **nvs_model_settings(s))
    trainer_cfg = dataclass_from(NVSTrainerConfig, s.train, "nvs.train", device=s.artifacts.device,
                                 seed=s.seed)
    return nvs_cfg, trainer_cfg


def stage_nvs(s: SynthSettings) -> Path:
    """Train (or reuse) the synthesizer of ``nvs=``; returns its model directory."""
    from synih.artifacts import Artifact
    from synih.stages.onpolicy import onpolicy_rounds, stage_nvs_onpolicy
    from synih.stages.prior import pretrain_tasks, stage_nvs_prior
    from synih.training.nvs_trainer import train_nvs

    if s.frozen:  # the base synthesizer as it is (pretrained vs fine-tuned)
        return frozen_nvs(s)
    if onpolicy_rounds(s):
        return stage_nvs_onpolicy(s)
    buffer, fp = nvs_buffer(s)
    base = s.base
    spec = nvs_spec(s, fp)
    if learned_depth(s):
        spec["depth_model"] = stage_depth(s).parent.name  # its views are drawn by that model's depth
    if pretrain_tasks(s):
        base = stage_nvs_prior(s)
        spec["prior"] = base.parent.name  # the prior's own hash: its tasks' data and settings
    art = Artifact(s.artifacts.root, "nvs", spec)
    if art.done:
        print(f"[nvs] reusing {art.dir}")
        return art.dir / "nvs"
    nvs_cfg, trainer_cfg = nvs_configs(s)

    def train(d: Path, logger):
        if trainer_cfg.lr_schedule in _CONSTANT_LR and trainer_cfg.time_budget_s is None:
            continue_shorter_run(art, d)
        return train_nvs(buffer, nvs_cfg if base is None else None, trainer_cfg, d, logger=logger, base_dir=base)

    train_logged(s.artifacts.log, art, f"nvs-{s.demos.task.name}-{s.name}", trainer_cfg.num_steps, "nvs", train,
                 f"[nvs] trained {s.name} on {s.demos.task.name}")
    return art.dir / "nvs"


# LR schedules whose value at a step does not depend on the run's length (after warm-up).
_CONSTANT_LR = ("constant", "constant_with_warmup")


def continue_shorter_run(art, run_dir: Path) -> Path | None:
    """Seed ``run_dir`` (the new synthesizer ``art``, not begun) with the last checkpoint of the
    longest built synthesizer whose spec is ``art``'s but for fewer ``nvs.train.num_steps``, so
    training resumes there instead of at step 0; the source is recorded in
    ``run_dir/continued_from.json``. Only for step-bounded runs on a constant LR schedule: there a
    run of N steps is the first N steps of a longer one (the checkpoint keeps the sampler's and the
    global RNG states, so the continued run ends with the longer run's weights bit for bit), so
    raising ``nvs.train.num_steps`` costs only the added steps. Returns the copied
    checkpoint, or None where there is none to continue."""
    import shutil

    from synih.artifacts import find
    from synih.files import write_json
    from synih.modules.checkpoint import step_checkpoints, step_dir

    if step_checkpoints(run_dir / "checkpoints"):
        return None  # this run's own checkpoints come first (a resumed build)
    target = json.loads(json.dumps(art.spec, sort_keys=True, default=str))
    steps = target["nvs"]["train"]["num_steps"]
    try:  # the built synthesizers of the same task, data, image size and seed
        candidates = find(art.dir.parents[1], art.kind, **{k: v for k, v in target.items() if k != "nvs"})
    except FileNotFoundError:
        return None
    best = None
    for d in candidates:
        nvs = json.loads((d / "spec.json").read_text())["nvs"]
        n = nvs.get("train", {}).get("num_steps")
        if not isinstance(n, int) or n >= steps or (best is not None and n <= best[0]):
            continue
        if {**nvs, "train": {**nvs["train"], "num_steps": steps}} != target["nvs"]:
            continue
        last = step_checkpoints(d / "checkpoints")
        if last and last[-1] == step_dir(d / "checkpoints", n):  # the run's end (a step-bounded run ends at num_steps)
            best = (n, last[-1])
    if best is None:
        return None
    n, source = best
    # its best model so far too (nvs/, lora/: kept if the added steps validate no better), the
    # checkpoint last: a copy killed before it leaves nothing this function skips next time
    for src, dest in [*((source.parent.parent / d, run_dir / d) for d in ("nvs", "lora")),
                      (source, run_dir / "checkpoints" / source.name)]:
        if src.is_dir():
            partial = dest.with_name(dest.name + ".partial")  # renamed once whole: a killed copy is not used
            shutil.rmtree(partial, ignore_errors=True)
            shutil.copytree(src, partial)
            shutil.rmtree(dest, ignore_errors=True)
            partial.rename(dest)
    write_json(run_dir / "continued_from.json", {"artifact": source.parent.parent.name, "step": n})
    print(f"[nvs] continuing the {n}-step synthesizer {source.parent.parent} from its step {n}", flush=True)
    return run_dir / "checkpoints" / source.name


def frozen_nvs(s: SynthSettings) -> Path:
    """``nvs.base`` (or ``nvs.checkpoint``) used as it is, with no training on this task: a
    ``save_nvs`` directory is returned unchanged, a ZeroNVS ``.ckpt`` is converted once into an
    artifact that ``load_nvs`` reads. The "pretrained" arm of the pretrained-vs-fine-tuned ablation."""
    from synih.artifacts import Artifact
    from synih.modules.nvs import NVSConfig, save_nvs
    from synih.stages.prior import pretrain_tasks, stage_nvs_prior
    from synih.training.nvs_trainer import load_base_model

    if pretrain_tasks(s):
        return stage_nvs_prior(s)
    base = s.base
    if not base:
        raise ValueError("nvs.frozen=true needs nvs.base=DIR, nvs.checkpoint=PATH or nvs.pretrain.tasks (the synthesizer "
                         "to use as it is)")
    path = Path(base)
    if path.is_dir():
        print(f"[nvs] using {path} as it is (nvs.frozen)")
        return path
    if not path.is_file():
        raise FileNotFoundError(f"nvs.base={path}: no such NVS directory or ZeroNVS .ckpt file")
    nvs = {k: v for k, v in copy.deepcopy(s.values).items() if k != "onpolicy"}  # a frozen base is never trained further
    if isinstance(nvs.get("model"), dict) and nvs["model"].get("depth", "sensor") == "sensor":
        nvs["model"].pop("depth", None)  # the default leaves the key it had before the setting existed
    art = Artifact(s.artifacts.root, "nvs", {"frozen": str(path.resolve()), "nvs": nvs})
    nvs_cfg = NVSConfig.preset(s.values["preset"], **nvs_model_settings(s))
    art.build(lambda d: save_nvs(d / "nvs", load_base_model(path, nvs_cfg)))
    return art.dir / "nvs"


def nvs_offline_metrics(s: SynthSettings, nvs_dir: Path, buffer=None) -> dict:
    """Held-out PSNR / SSIM of the synthesizer in ``nvs_dir`` (``synthesizer_dir(s)``: the
    student when the sampler names it) on the whole frame and the pixels that vary across the
    dataset, and of its two baselines (agent view resized, mean training in-hand image); with
    ``eval.nvs_hide_gripper`` also ``gripper_hidden``: the same scores when the agent view's
    gripper is covered, so only the pose says where it is."""
    from synih.modules.nvs import load_nvs
    from synih.nvs_eval import evaluate_nvs
    from synih.transforms import synthesis_kwargs

    buffer = buffer if buffer is not None else nvs_buffer(s)[0]
    kw = synthesis_kwargs(s.sampler)
    m = evaluate_nvs(load_nvs(nvs_dir), buffer, split="valid", num_steps=kw["num_steps"], guidance_scale=kw["guidance_scale"],
                     sampler=kw["sampler"], guidance_steps=kw["guidance_steps"], max_frames=s.nvs_frames,
                     latency_steps=(), lpips=False,
                     hide_gripper=None if av_warp(s) else s.hide_gripper,  # it reads no agent view
                     hide_gripper_decoys=int(s.hide_gripper_decoys or 0))
    nvs, hidden = m["metrics"].pop("nvs"), m["metrics"].pop("nvs_gripper_hidden", None)
    scores = ("psnr", "ssim", "psnr_mask", "ssim_mask")
    depth = {"depth": depth_check(s)} if learned_depth(s) else {}  # the learned depth against the simulator's
    return {**{k: nvs[k] for k in scores}, **({"gripper_hidden": {k: hidden[k] for k in scores}} if hidden else {}),
            "baselines": m["metrics"], "frames": m["frames"], "num_steps": m["num_steps"], **depth}


def nvs_adaptation(s: SynthSettings) -> str:
    """How the run's synthesizer came to be: "scratch", "prior as is", "prior + lora|full" or
    "base + lora|full" (``nvs.base`` / ``nvs.checkpoint``)."""
    from synih.stages.prior import pretrain_tasks
    finetune = s.train.get("finetune", "full")
    if pretrain_tasks(s):
        return "prior as is" if s.frozen else f"prior + {finetune}"
    if s.base:
        return "base as is" if s.frozen else f"base + {finetune}"
    return "scratch"


def report_nvs(s: SynthSettings, nvs_dir: Path) -> Path:
    """``stage=nvs``'s record: the synthesizer's held-out metrics (``nvs_offline_metrics``) with
    what made it (task, prior tasks, adaptation, target demonstrations, steps), in
    ``nvs_metrics.json`` of the run directory; ``python -m synih.report`` tables and plots a
    folder of them (quality against the number of target demonstrations, per adaptation)."""
    from synih.files import write_json
    from synih.stages.onpolicy import onpolicy_rounds, onpolicy_settings
    from synih.stages.prior import pretrain_tasks

    buffer = nvs_buffer(s)[0]
    metrics = nvs_offline_metrics(s, nvs_dir, buffer)
    available = 0 if s.frozen else len(buffer.episodes("train"))  # a frozen base saw none
    record = {"kind": "nvs_metrics", "task": s.demos.task.name, "nvs": s.name, "profile": s.profile,
              "prior_tasks": pretrain_tasks(s), "adaptation": nvs_adaptation(s),
              "num_demos": s.train.get("num_demos"), "train_demos": int(s.train.get("num_demos") or available),
              "train_steps": int(s.train["num_steps"]) + onpolicy_rounds(s) * onpolicy_settings(s)["num_steps"],
              "onpolicy_rounds": onpolicy_rounds(s), "model": str(nvs_dir), **metrics}
    path = run_dir() / "nvs_metrics.json"
    write_json(path, record)
    base = metrics["baselines"]["mean_train_ih"]
    print(f"[nvs] held out ({metrics['frames']} frames): {metrics['psnr']:.2f} dB / SSIM {metrics['ssim']:.3f}, "
          f"varying pixels {metrics['psnr_mask']:.2f} dB (mean image {base['psnr']:.2f} / {base['psnr_mask']:.2f} dB) "
          f"-> {path}")
    return path
