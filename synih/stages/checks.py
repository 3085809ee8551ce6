"""The whole config checked before any work starts: every setting the run will use, one line naming
the key of the first mistake; what passes is built into each stage's settings
(:mod:`synih.stages.settings`).
"""

from __future__ import annotations

from omegaconf import DictConfig, OmegaConf

from synih.stages.common import STAGES, resolve_device
from synih.stages.inputs import DEPTH_SOURCES, av_source_size, av_warp, depth_configs, depth_source
from synih.stages.policy import policy_configs
from synih.stages.prior import pretrain_tasks, prior_demos
from synih.stages.settings import Settings, SynthSettings, settings_from
from synih.stages.synthesizer import nvs_configs

IN_HAND_SOURCES = ("none", "render", "nvs")


SAMPLER_NAMES = ("ddim", "dpm", "student")
AV_ONLY_SOURCES = ("run", "results")


def setting(cfg: DictConfig, key: str, kind=int, low=None, high=None, none_ok: bool = False):
    """``cfg.<key>`` as ``kind`` within [low, high], or a one-line ValueError naming the key."""

    value = OmegaConf.select(cfg, key)
    if value is None and none_ok:
        return None
    want = f"{'an integer' if kind is int else 'a number'}" + (f" >= {low}" if low is not None else "") + (
        f" and <= {high}" if high is not None else "") + (" (or null)" if none_ok else "")
    try:
        if isinstance(value, bool) or value is None or (kind is int and float(value) != int(float(value))):
            raise ValueError
        number = kind(value)
    except (TypeError, ValueError):
        raise ValueError(f"config {key}={value!r}: expected {want}") from None
    if (low is not None and number < low) or (high is not None and number > high):
        raise ValueError(f"config {key}={value!r}: expected {want}")
    return number


def check_config(cfg: DictConfig) -> Settings:
    """Build and validate every setting the run will use before any work starts, so a mistake
    surfaces in seconds with one line naming its key, not when its stage starts hours later;
    returns the stages' settings (:func:`synih.stages.settings.settings_from`)."""
    if cfg.stage not in STAGES:
        raise ValueError(f"stage={cfg.stage!r}: expected one of {', '.join(STAGES)}")
    setting(cfg, "threads", int, 1, none_ok=True)
    setting(cfg, "seed", int, 0)
    setting(cfg, "nvs.seed", int, 0, none_ok=True)
    resolve_device(str(cfg.device))
    if not isinstance(cfg.data.get("root"), str) or not cfg.data.root.strip():
        raise ValueError(f"config data.root={cfg.data.get('root')!r}: expected a directory path")
    for key, low in (("collect.num_demos", 1), ("collect.workers", 0), ("collect.seed", 0), ("eval.num_seeds", 1),
                     ("eval.seed_start", 0), ("eval.repeats", 1), ("eval.max_steps", 1), ("eval.workers", 1),
                     ("eval.retries", 0), ("eval.videos", 0), ("eval.nvs_frames", 1), ("env.image_size", 8)):
        setting(cfg, key, int, low)
    setting(cfg, "collect.val_ratio", float, 0.0, 0.9)
    setting(cfg, "collect.commit_every_s", float, 0.0)
    setting(cfg, "eval.pose_noise.rot_deg", float, 0.0, 180.0)
    setting(cfg, "eval.pose_noise.trans_mm", float, 0.0, 1000.0)
    setting(cfg, "eval.depth_noise.sigma_mm", float, 0.0, 1000.0)
    setting(cfg, "eval.depth_noise.holes", float, 0.0, 0.99)
    setting(cfg, "eval.nvs_hide_gripper", float, 0.01, 1.0, none_ok=True)
    setting(cfg, "eval.nvs_hide_gripper_decoys", int, 0, none_ok=True)
    if cfg.policy.train.get("synth_ih_prob") is not None:
        setting(cfg, "policy.train.synth_ih_prob", float, 0.0, 1.0)
    check_av_only(cfg)
    if cfg.stage == "curve" and cfg.task.get("env_name") is None:
        raise ValueError(f"stage=curve: task={cfg.task.name} has no simulator to evaluate checkpoints on")
    if cfg.views.get("in_hand_source") not in IN_HAND_SOURCES:
        raise ValueError(f"config views.in_hand_source={cfg.views.get('in_hand_source')!r}: expected one of {IN_HAND_SOURCES}")
    settings = settings_from(cfg)
    policy_configs(settings.policy)
    synth = settings.synth
    if cfg.views.in_hand_source == "nvs" or cfg.stage in ("nvs", "distill"):
        setting(cfg, "nvs.train.hide_gripper_prob", float, 0.0, 1.0, none_ok=True)
        setting(cfg, "nvs.train.hide_gripper_size", float, 0.01, 1.0, none_ok=True)
        setting(cfg, "nvs.train.hide_gripper_decoys", int, 0, none_ok=True)
        nvs_configs(synth)
        has_base = bool(pretrain_tasks(synth) or cfg.nvs.get("base") or cfg.nvs.get("checkpoint"))
        if cfg.nvs.train.get("finetune") == "lora" and not has_base and not cfg.nvs.get("frozen"):
            raise ValueError("config nvs.train.finetune=lora adapts a base synthesizer; give nvs.pretrain.tasks, "
                             "nvs.base or nvs.checkpoint (or finetune=full to train from scratch)")
        setting(cfg, "nvs.pretrain.num_steps", int, 1, none_ok=True)
        if pretrain_tasks(synth):
            if cfg.nvs.get("base") or cfg.nvs.get("checkpoint"):
                raise ValueError("config nvs.pretrain.tasks and nvs.base/nvs.checkpoint both name the base synthesizer; "
                                 "give one")
            for task in pretrain_tasks(synth):
                prior_demos(synth, task)
        check_onpolicy(cfg, synth)
        check_av_warp(cfg, synth)
        sampler = cfg.nvs.get("sampler") or {}
        if sampler.get("name", "ddim") not in SAMPLER_NAMES:
            raise ValueError(f"config nvs.sampler.name={sampler.get('name')!r}: expected one of {SAMPLER_NAMES}")
        setting(cfg, "nvs.sampler.num_steps", int, 1, none_ok=True)
        setting(cfg, "nvs.sampler.guidance_scale", float, 0.0, none_ok=True)
    return settings


def check_av_only(cfg: DictConfig) -> None:
    """``eval.av_only``: run, or results with a results.dir to read them from (view configs without
    the two-stage protocol ignore it, so one sweep over view configs can set it)."""
    value = cfg.eval.get("av_only", "run")
    if value not in AV_ONLY_SOURCES:
        raise ValueError(f"config eval.av_only={value!r}: expected one of {AV_ONLY_SOURCES}")
    if value == "results" and not cfg.results.get("dir"):
        raise ValueError("config eval.av_only=results reads the AV run's committed results: set results.dir")


def check_av_warp(cfg: DictConfig, synth: SynthSettings) -> None:
    """``nvs.model.av_warp`` needs the agent view's depth (rendered for a simulated task, recorded
    with a recording, where the recorded size is the one there is, or learned from the RGB with
    ``nvs.model.depth=learned``) and an agent view to hide the
    gripper in or to crop, neither of which the reprojected view is."""
    source = depth_source(synth)
    if source not in DEPTH_SOURCES:
        raise ValueError(f"config nvs.model.depth={source!r}: expected one of {DEPTH_SOURCES}")
    if not av_warp(synth):
        if source == "learned":
            raise ValueError("config nvs.model.depth=learned: the depth feeds the reprojection, so it needs "
                             "nvs.model.av_warp=true")
        return
    why = None
    if source == "learned":
        depth_configs(synth)
    if cfg.task.get("env_name") is None and av_source_size(synth):
        why = (f"task={cfg.task.name} is a recording, reprojected from its recorded agent view as it is: "
               "nvs.model.av_source_size=0 (without a recorded depth, learn it from the RGB: nvs.model.depth=learned)")
    elif float(cfg.nvs.train.get("hide_gripper_prob") or 0.0) > 0:
        why = "nvs.train.hide_gripper_prob > 0 hides the gripper in the agent view, which this synthesizer never reads"
    if why:
        raise ValueError(f"config nvs.model.av_warp=true: {why}")


def check_onpolicy(cfg: DictConfig, synth: SynthSettings) -> None:
    """``nvs.onpolicy``: numbers in range, and rounds only where the policy acts on a synthesized
    view of a simulated task whose synthesizer is trained on the policy's own image size."""
    if not setting(cfg, "nvs.onpolicy.rounds", int, 0, none_ok=True):
        return
    setting(cfg, "nvs.onpolicy.trials", int, 1)
    setting(cfg, "nvs.onpolicy.num_steps", int, 1)
    setting(cfg, "nvs.onpolicy.seed_start", int, 0, 9_000_000)  # below the demonstrations' seeds
    setting(cfg, "nvs.onpolicy.share", float, 0.01, 0.99, none_ok=True)
    why = None
    if cfg.views.in_hand_source != "nvs":
        why = f"views={cfg.views.name} does not act on a synthesized in-hand view (use views=av_synih)"
    elif cfg.task.get("env_name") is None:
        why = f"task={cfg.task.name} is a recording; on-policy frames need a simulator to render the real in-hand view"
    elif cfg.nvs.get("frozen"):
        why = "nvs.frozen=true uses a synthesizer as it is; on-policy rounds train it further"
    elif av_source_size(synth) or av_warp(synth):
        why = "nvs.model.av_source_size > 0 or av_warp: the on-policy frames hold the policy's agent view only"
    elif float(cfg.policy.train.get("synth_ih_prob") or 0.0) > 0:
        why = "policy.train.synth_ih_prob > 0 trains the policy on the synthesizer the rounds train on the policy's trials"
    if why:
        raise ValueError(f"config nvs.onpolicy.rounds={cfg.nvs.onpolicy.rounds}: {why}")
