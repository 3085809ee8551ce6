"""The experiment pipeline behind ``python train.py``: collect -> nvs -> policy -> eval.

``run`` checks the whole config and builds each stage's typed settings from it once
(:mod:`synih.stages.settings`), sets the job's threads (and process group under torchrun), and
runs ``cfg.stage``; each stage lives in its own module of :mod:`synih.stages` (collect, inputs,
synthesizer, prior, policy, evaluation, onpolicy, curves; checks and threads beside them) and
takes only its settings, which it turns into the plain arguments and dataclasses of the lower
layers. ``stage=all`` runs every stage whose artifact is missing and reuses the
others; naming a stage runs it (collection then extends the file to ``collect.num_demos``;
training stages resume or reuse their cached artifact).

Artifacts (``artifacts.root/<kind>/<hash>/``) are keyed by the config entries that define them
plus the demonstration file's fingerprint, so ``views=av_gtih`` and ``views=av_synih`` share one
dual-view policy and a sweep trains each model once.
"""

from __future__ import annotations

import multiprocessing

import torch
from omegaconf import DictConfig

from synih.stages.checks import check_config
from synih.stages.collect import stage_collect
from synih.stages.curves import stage_curve
from synih.stages.evaluation import stage_eval
from synih.stages.policy import stage_policy
from synih.stages.synthesizer import report_nvs, stage_distill, stage_nvs
from synih.stages.threads import default_threads, launcher_slot


def run(cfg: DictConfig) -> None:
    """Check the whole config, build its settings, then run ``cfg.stage`` (see module docstring)."""
    from synih.distributed import export_slurm_tasks, process_group, rank, world_size
    from synih.envs.quiet import quiet_logs  # importing synih.envs chooses the GL backend (synih.envs.render)

    quiet_logs()
    settings = check_config(cfg)
    export_slurm_tasks()  # a Slurm job of several tasks: the variables torchrun would set
    if world_size() > 1 and settings.stage != "policy":
        raise ValueError(f"config stage={settings.stage}: {world_size()} processes (torchrun, or a Slurm job's tasks) train"
                         " together in stage=policy only; run the other stages in one process")
    torch.manual_seed(int(settings.seed))
    if multiprocessing.get_start_method(allow_none=True) not in (None, "spawn", "fork", "forkserver"):
        multiprocessing.set_start_method("spawn", force=True)  # a joblib (loky) worker: our workers are plain spawns
    slot, concurrent = launcher_slot()
    torch.set_num_threads(int(settings.threads or default_threads(concurrent)))
    if settings.device in ("auto", "cuda") and concurrent > 1 and torch.cuda.device_count() > 1:
        torch.cuda.set_device(slot % torch.cuda.device_count())  # concurrent local jobs (or ranks) spread over the GPUs
    stage = settings.stage
    if stage == "collect":
        stage_collect(settings.demos)
    elif stage == "nvs":
        report_nvs(settings.synth, stage_nvs(settings.synth))
    elif stage == "distill":
        stage_distill(settings.synth)
    elif stage == "policy":
        with process_group(settings.policy.artifacts.device) as backend:
            if backend:
                print(f"[policy] rank {rank()} of {world_size()}: data-parallel ({backend})", flush=True)
            stage_policy(settings.policy)
    elif stage == "curve":
        stage_curve(settings.eval)
    elif not settings.demos.task.simulated:  # a real-robot task: train what it needs, deploy instead of eval
        if settings.eval.views.in_hand_source == "nvs":
            stage_nvs(settings.synth)
        stage_policy(settings.policy)
        print(f"[eval] task={settings.demos.task.name} has no simulator: deploy it with python -m synih.deploy (docs/real_robot.md)")
    else:  # eval, all: eval builds (or reuses) everything it needs, collection included
        if stage == "all" and settings.demos.path.exists():
            print(f"[collect] reusing {settings.demos.path}")
        stage_eval(settings.eval)
