"""Each stage's typed settings, built once from the composed config by :func:`settings_from`.

The stages read these frozen dataclasses, never the config. One per concern (the task and its
simulator, the demonstrations, the artifact store and run logger, the view config, the policy,
the synthesizer with its depth model, the evaluation's trials); a stage's settings hold those of
the stages it builds on (an evaluation trains its policy and synthesizer). Where an artifact key
hashes a config subtree (the policy's, the synthesizer's), the settings keep that subtree as the
plain dict it was, so keys stay byte for byte those of the config.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from synih.stages.common import plain_values as plain
from synih.stages.common import resolve_device


@dataclass(frozen=True)
class Task:
    """What to solve and where its demonstrations live."""

    name: str
    env_name: str | None  # the robosuite env; None for a task recorded on a real robot (no simulator)
    robot: str | None
    horizon: Any  # the collection's episode limit (steps)
    pred_horizon: Any  # the action chunk length the policy predicts
    recorded_hw: Any  # ``task.image_hw``: a recording's image size (None: the env's square renders)
    data_root: str  # demonstrations live in ``<data_root>/<name>/demos.hdf5``

    @property
    def simulated(self) -> bool:
        return self.env_name is not None


@dataclass(frozen=True)
class Env:
    """How the simulator renders."""

    image_size: Any  # square renders (px): the policy's images unless the task is a recording
    control_freq: Any  # control steps per simulated second
    cheap_render: bool  # no MSAA, shadows, reflections or skybox (~3x faster on a CPU)


@dataclass(frozen=True)
class DemoSettings:
    """The collection stage: the task's successful expert demonstrations."""

    task: Task
    env: Env
    num_demos: int  # the file holds exactly this many (collected, or extended to it)
    workers: int  # collection processes (0: in this one)
    seed: int
    val_ratio: float  # share of demonstrations held out
    commit_every_s: float  # how often the demonstrations so far are committed

    @property
    def path(self) -> Path:
        """``data.root/<task>/demos.hdf5`` (the layout the README documents)."""
        return Path(self.task.data_root) / self.task.name / "demos.hdf5"

    @property
    def image_hw(self) -> tuple[int, int]:
        """(H, W) of the policy's images: the env's square renders, or a recording's size."""
        size = int(self.env.image_size)
        return tuple(int(v) for v in (self.task.recorded_hw or (size, size)))


@dataclass(frozen=True)
class Logging:
    """The run logger each training and evaluation records to."""

    backend: str  # ``logger.name``: wandb | csv | none
    project: str
    group: str | None
    mode: str
    tags: tuple[str, ...]  # the task, view config, backbone and synthesizer names
    config: dict  # the composed config as the run records it


@dataclass(frozen=True)
class Artifacts:
    """Where trained models are cached (by the hash of what defines them) and what trains them."""

    root: str
    device: str  # resolved: cpu, cuda or cuda:N
    log: Logging


@dataclass(frozen=True)
class Views:
    """The view config: which cameras the policy reads and who provides the in-hand image."""

    name: str
    label: str  # how tables and charts name it
    in_hand_source: str  # none | render | nvs (synthesized)
    policy_cameras: tuple[str, ...]
    render_cameras: tuple[str, ...]  # what the env renders at evaluation


@dataclass(frozen=True)
class Trials:
    """The evaluation's trials (the same seeds for every view config) and the env they run in."""

    task: Task
    env: Env
    render_cameras: tuple[str, ...]
    num_seeds: int
    seed_start: int  # also the env's model seed (object sizes) of every trial
    repeats: int  # per seed, differing only in the policy's sampling noise
    max_steps: int  # episode limit
    workers: int
    retries: int  # re-runs of a batch whose worker died


@dataclass(frozen=True)
class DepthSettings:
    """The agent view's depth model learned from RGB (``nvs.model.depth=learned``)."""

    preset: str
    model: dict  # DepthConfig overrides (None: the preset's)
    train: dict | None  # DepthTrainerConfig fields
    seed: Any  # the synthesizer's seed: the depth model is part of it


@dataclass(frozen=True)
class SynthSettings:
    """The synthesizer stage (prior, training, distillation, on-policy rounds, held-out metrics).
    ``values`` is ``nvs`` as plain values: its artifact key hashes it."""

    demos: DemoSettings
    artifacts: Artifacts
    values: dict
    depth: DepthSettings
    nvs_frames: int  # held-out frames of its PSNR / SSIM
    hide_gripper: float | None  # also score them with the agent view's gripper covered (None: skip)
    hide_gripper_decoys: int | None
    profile: str | None
    onpolicy: OnPolicySettings | None = None  # the policy and trials of on-policy rounds

    def node(self, key: str) -> Any:
        """``nvs.<key>`` as fresh plain values (None when absent)."""
        return copy.deepcopy(self.values.get(key))

    @property
    def name(self) -> str:
        return self.values["name"]

    @property
    def model(self) -> dict:
        return self.node("model") or {}

    @property
    def sampler(self) -> dict:
        return self.node("sampler") or {}

    @property
    def train(self) -> dict:
        return self.node("train") or {}

    @property
    def seed(self) -> int:
        """The synthesizer's training seed, apart from the policies': one serves every policy seed."""
        return int(self.values.get("seed") or 0)

    @property
    def frozen(self) -> bool:
        return bool(self.values.get("frozen"))

    @property
    def base(self) -> str | None:
        """``nvs.checkpoint`` or ``nvs.base``: the synthesizer adapted (or used as it is)."""
        return self.values.get("checkpoint") or self.values.get("base")


@dataclass(frozen=True)
class OnPolicySettings:
    """What the synthesizer's on-policy rounds run: the view config's policy on fresh trials."""

    policy: PolicySettings
    trials: Trials


@dataclass(frozen=True)
class PolicySettings:
    """The policy stage. ``values`` and ``backbone`` are ``policy`` and ``backbone`` as plain
    values: its artifact key hashes them."""

    demos: DemoSettings
    artifacts: Artifacts
    views: Views
    values: dict
    backbone: dict
    seed: Any  # the policies' training seed
    synth: SynthSettings | None = None  # the synthesizer whose in-hand views it may train on

    @property
    def synth_ih_prob(self) -> float:
        return float(self.values["train"].get("synth_ih_prob") or 0.0)


@dataclass(frozen=True)
class EvalSettings:
    """The evaluation (and learning-curve) stage: the trials, the models they run, the noise of a
    real camera's calibration and depth, and where results go."""

    policy: PolicySettings
    synth: SynthSettings
    trials: Trials
    videos: int  # the first trials recorded
    pose_noise: dict  # ``eval.pose_noise``: hand-eye calibration error
    depth_noise: dict  # ``eval.depth_noise``: a real RGB-D camera's depth error
    av_only: str  # ``eval.av_only``: the two-stage protocol's AV-only trials run here, or read from results.dir
    results_dir: str | None  # also publish results.json here
    results_arm: str | None  # a variant beyond the paper's setup, kept apart
    profile: str | None

    @property
    def views(self) -> Views:
        return self.policy.views


@dataclass(frozen=True)
class Settings:
    """Every stage's settings of one run."""

    stage: str
    seed: int
    threads: int | None
    device: str  # as configured (auto, cpu, cuda, cuda:N)
    demos: DemoSettings
    policy: PolicySettings
    synth: SynthSettings
    eval: EvalSettings


def settings_from(cfg: DictConfig) -> Settings:
    """Every stage's settings from the composed config, unchecked: the pipeline builds them through
    :func:`synih.stages.checks.check_config`, which checks every key first."""
    profile = OmegaConf.select(cfg, "profile_name", throw_on_resolution_failure=False)
    try:
        record = plain(cfg)
    except OmegaConfBaseException:  # outside Hydra (a notebook, a test) ${hydra:...} resolves to nothing
        record = OmegaConf.to_container(cfg, resolve=False)
    task = Task(name=cfg.task.name, env_name=cfg.task.get("env_name"), robot=cfg.task.get("robot"),
                horizon=cfg.task.get("horizon"), pred_horizon=cfg.task.get("pred_horizon"),
                recorded_hw=plain(cfg.task.get("image_hw")), data_root=cfg.data.root)
    env = Env(image_size=cfg.env.image_size, control_freq=cfg.env.get("control_freq"),
              cheap_render=bool(cfg.env.get("cheap_render")))
    c = cfg.collect
    demos = DemoSettings(task=task, env=env, num_demos=int(c.num_demos), workers=int(c.workers), seed=int(c.seed),
                         val_ratio=float(c.val_ratio), commit_every_s=float(c.commit_every_s))
    lg = cfg.logger
    log = Logging(backend=lg.name, project=lg.get("project", "synih"), group=lg.get("group"),
                  mode=lg.get("mode", "offline"), tags=(cfg.task.name, cfg.views.name, cfg.backbone.name, cfg.nvs.name),
                  config=record)
    artifacts = Artifacts(root=cfg.artifacts.root, device=resolve_device(str(cfg.device)), log=log)
    v = cfg.views
    views = Views(name=v.name, label=v.get("label", v.name), in_hand_source=v.get("in_hand_source"),
                  policy_cameras=tuple(v.get("policy_cameras") or ()), render_cameras=tuple(v.get("render_cameras") or ()))
    e = cfg.eval
    trials = Trials(task=task, env=env, render_cameras=views.render_cameras, num_seeds=int(e.num_seeds),
                    seed_start=int(e.seed_start), repeats=int(e.repeats), max_steps=int(e.max_steps),
                    workers=int(e.workers), retries=int(e.retries))
    node = cfg.get("depth") or {}
    depth = DepthSettings(preset=str(node.get("preset", "small")), model=plain(node.get("model")) or {},
                          train=plain(node.get("train")), seed=cfg.nvs.get("seed", cfg.seed))
    policy = PolicySettings(demos=demos, artifacts=artifacts, views=views, values=plain(cfg.policy),
                            backbone=plain(cfg.backbone), seed=cfg.seed)
    synth = SynthSettings(demos=demos, artifacts=artifacts, values=plain(cfg.nvs), depth=depth,
                          nvs_frames=int(e.nvs_frames), hide_gripper=e.get("nvs_hide_gripper"),
                          hide_gripper_decoys=e.get("nvs_hide_gripper_decoys"), profile=profile,
                          onpolicy=OnPolicySettings(policy=policy, trials=trials))
    policy = dataclasses.replace(policy, synth=synth)
    evaluation = EvalSettings(policy=policy, synth=synth, trials=trials, videos=int(e.videos),
                              pose_noise=plain(e.get("pose_noise")) or {}, depth_noise=plain(e.get("depth_noise")) or {},
                              av_only=str(e.get("av_only") or "run"),
                              results_dir=cfg.results.get("dir"), results_arm=cfg.results.get("arm"), profile=profile)
    return Settings(stage=cfg.stage, seed=cfg.seed, threads=cfg.get("threads"), device=str(cfg.device), demos=demos,
                    policy=policy, synth=synth, eval=evaluation)
