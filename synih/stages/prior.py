"""The multi-task prior of the synthesizer: trained from scratch on the pooled demonstrations of
``nvs.pretrain.tasks``, then adapted to each task by the synthesizer stage.
"""

from __future__ import annotations

from pathlib import Path

from synih.stages.common import dataclass_from, train_logged
from synih.stages.inputs import av_source_size, av_warp
from synih.stages.settings import SynthSettings
from synih.stages.synthesizer import LORA_KEYS, drop_unused_hiding, model_record, nvs_configs


def pretrain_tasks(s: SynthSettings) -> list[str]:
    """``nvs.pretrain.tasks``: the tasks the multi-task prior is trained on ([] when none)."""
    return [str(t) for t in ((s.node("pretrain") or {}).get("tasks") or [])]


def prior_demos(s: SynthSettings, task: str) -> Path:
    """``data.root/<task>/demos.hdf5`` of a prior task; these are not collected here, since the
    prior's tasks have their own settings (``conf/task/<task>.yaml``)."""
    path = Path(s.demos.task.data_root) / task / "demos.hdf5"
    if not path.is_file():
        raise FileNotFoundError(f"nvs.pretrain.tasks: no demonstrations of {task} at {path}; collect them first: "
                                f"python train.py stage=collect task={task} data.root={s.demos.task.data_root}")
    return path


def prior_configs(s: SynthSettings):
    """(NVSConfig, NVSTrainerConfig, trainer settings) of the prior: ``nvs=``'s model and training,
    from scratch (``finetune=full``) on every demonstration, for ``nvs.pretrain.num_steps``."""
    nvs_cfg, trainer_cfg = nvs_configs(s)
    steps = (s.node("pretrain") or {}).get("num_steps") or trainer_cfg.num_steps
    train = {k: v for k, v in s.train.items() if k not in (*LORA_KEYS, "num_demos")}
    train.update(finetune="full", num_steps=int(steps))
    trainer_cfg = dataclass_from(type(trainer_cfg), train, "nvs.train", device=trainer_cfg.device, seed=trainer_cfg.seed)
    return nvs_cfg, trainer_cfg, drop_unused_hiding(train)


def stage_nvs_prior(s: SynthSettings) -> Path:
    """Train (or reuse) the multi-task prior: ``nvs=``'s synthesizer trained from scratch on the
    pooled demonstrations of ``nvs.pretrain.tasks`` (each ``data.root/<task>/demos.hdf5``).
    ZeroNVS's recipe at this scale - a prior of many scenes, then each task adapts it
    (``stage_nvs`` with ``nvs.train.finetune=lora|full``). Leave the target task out of the list
    to test it as the paper's prior is used: on a scene it never saw. Returns its model directory."""
    from synih.artifacts import Artifact
    from synih.data.buffer import MultiTaskFrames, fingerprint, load_buffer
    from synih.training.nvs_trainer import train_nvs

    tasks = pretrain_tasks(s)
    if av_source_size(s) or av_warp(s):
        raise ValueError("nvs.pretrain.tasks with nvs.model.av_source_size or av_warp: the prior trains on each task's "
                         "demos.hdf5 at env.image_size; leave av_source_size at 0 and av_warp false for a prior")
    paths = {task: prior_demos(s, task) for task in tasks}
    nvs_cfg, trainer_cfg, train = prior_configs(s)
    spec = {"tasks": tasks, "data": {task: fingerprint(p) for task, p in paths.items()},
            "model": model_record(s), "train": train,
            "image_size": s.demos.env.image_size, "seed": s.seed}
    art = Artifact(s.artifacts.root, "nvs_prior", spec)
    if art.done:
        print(f"[nvs] reusing the prior {art.dir}")
        return art.dir / "nvs"
    frames = MultiTaskFrames({task: load_buffer(p) for task, p in paths.items()})
    train_logged(s.artifacts.log, art, f"nvs-prior-{'+'.join(tasks)}-{s.name}", trainer_cfg.num_steps, "nvs",
                 lambda d, logger: train_nvs(frames, nvs_cfg, trainer_cfg, d, logger=logger),
                 f"[nvs] trained the {s.name} prior on {', '.join(tasks)}")
    return art.dir / "nvs"
