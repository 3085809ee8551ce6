"""Training speed on this CPU: one policy and one NVS training step, today's settings against what torch offers.

    .venv/bin/python bench/train_speed.py [--steps 8] [--repeats 3] [--threads 1] [--compile] [--nvs-sizes 32,64]

The real trainers (``PolicyTrainer``, ``NVSTrainer``) with the settings ``python train.py``
composes (CPU profile, Lift: the dual-view policy and the small synthesizer) take ``--steps``
timed steps after two warm-up steps, on random inputs of the right shapes (speed does not depend
on content). Variants, each on a freshly built trainer, interleaved over ``--repeats``
rounds so that load drift hits all of them alike:

- ``today``: the settings the pipeline uses (the profile's autocast: amp "auto" for both;
  fused AdamW);
- ``fp32``: autocast off;
- ``channels_last``: the model's 4-D weights (and so its conv activations) in NHWC;
- ``foreach adamw``: ``torch.optim.AdamW(foreach=True)`` instead of the fused kernel the
  trainers use (the fused one measured 0.82x on the NVS step, 0.97x on the policy step);
- ``compile`` (with ``--compile``): ``torch.compile`` of the policy / the NVS UNet; its one-time
  compile seconds are reported apart.

Prints the median ms per step, the ratio to ``today`` (< 1 is faster) and peak RSS. With
``--nvs-sizes``, the NVS step is timed with today's settings at each model resolution
(``nvs.model.image_size``) instead, as ratios to the first: what sets the step counts of synthesizers
compared at equal training time.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling bench scripts

import torch  # noqa: E402
from policy_speed import make_batch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from synih import keys  # noqa: E402

VARIANTS = ("today", "fp32", "channels_last", "foreach adamw")


def profile_config(overrides=("task=lift", "views=av_gtih")):
    """The config ``python train.py`` runs with (default profile: cpu)."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(Path(__file__).resolve().parents[1] / "conf"), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def policy_trainer(variant: str, tmp: str):
    """The CPU profile's dual-view policy and its trainer (``train.py`` settings)."""
    import dataclasses

    from synih.modules.policy import VisuomotorPolicy
    from synih.stages.policy import policy_configs
    from synih.stages.settings import settings_from
    from synih.training.policy_trainer import PolicyTrainer

    cfg = profile_config()
    policy_cfg, trainer_cfg = policy_configs(settings_from(cfg).policy)
    torch.manual_seed(0)
    batch = make_batch(policy_cfg, int(cfg.policy.batch_size))
    policy = VisuomotorPolicy(policy_cfg).fit_normalizers(batch)
    trainer_cfg = dataclasses.replace(trainer_cfg, num_steps=10**6, amp="none" if variant == "fp32" else trainer_cfg.amp)
    return PolicyTrainer(policy, trainer_cfg, tmp), policy, batch


def nvs_trainer(variant: str, tmp: str, image_size: int | None = None):
    """The CPU profile's synthesizer (at model resolution ``image_size``, default the config's)
    and its trainer, one batch of random frames."""
    import dataclasses

    from synih.modules.nvs import NVSModel
    from synih.stages.settings import settings_from
    from synih.stages.synthesizer import nvs_configs
    from synih.training.nvs_trainer import NVSTrainer

    size_override = () if image_size is None else (f"nvs.model.image_size={image_size}",)
    cfg = profile_config(("task=lift", "views=av_gtih", *size_override))
    nvs_cfg, trainer_cfg = nvs_configs(settings_from(cfg).synth)
    torch.manual_seed(0)
    model = NVSModel(nvs_cfg)
    b, size = trainer_cfg.batch_size, int(cfg.env.image_size)
    # the condition image at the size the model reads: the reprojection at its resolution, the
    # finer agent-view render, or the policy's agent view
    av = nvs_cfg.image_size if nvs_cfg.av_warp else (nvs_cfg.av_source_size or size)
    T = torch.eye(4).expand(b, 4, 4).clone()
    T[:, :3, 3] = torch.randn(b, 3) * 0.1
    frames = TensorDict({keys.AV_IMAGE: torch.randint(0, 256, (b, 3, av, av), dtype=torch.uint8),
                         keys.IH_IMAGE: torch.randint(0, 256, (b, 3, size, size), dtype=torch.uint8),
                         keys.T_AV_IH: T, keys.fovy_key(keys.AGENTVIEW): torch.full((b, 1), 0.8)}, batch_size=[b])
    trainer_cfg = dataclasses.replace(trainer_cfg, num_steps=10**6, time_budget_s=None,
                                      amp="none" if variant == "fp32" else trainer_cfg.amp)
    return NVSTrainer(model, trainer_cfg, tmp), model, [frames]


def apply(variant: str, trainer, model, compile_s: list) -> None:
    """Change a freshly built trainer into ``variant`` (what a setting for it would do)."""
    from diffusers.optimization import get_scheduler

    if variant == "channels_last":
        model.to(memory_format=torch.channels_last)
    elif variant == "foreach adamw":
        opt = trainer.optimizer
        trainer.optimizer = torch.optim.AdamW(opt.param_groups, foreach=True)
        trainer.scheduler = get_scheduler("constant", trainer.optimizer)
    elif variant == "compile":
        t0 = time.perf_counter()
        # static shapes (training batches are all one size); dynamic ones fail on the sampler's
        # torch.randn of a symbolic shape in torch 2.13
        if hasattr(trainer, "policy"):
            trainer.model = torch.compile(trainer.model, dynamic=False)
        else:
            model.unet = torch.compile(model.unet, dynamic=False)
        compile_s.append(time.perf_counter() - t0)  # lazy: the real cost lands in the warm-up steps


def time_variant(kind: str, variant: str, steps: int, compile_s: list, image_size: int | None = None) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        if kind == "policy":
            trainer, model, batch = policy_trainer(variant, tmp)
        else:
            trainer, model, batch = nvs_trainer(variant, tmp, image_size)
        apply(variant, trainer, model, compile_s)
        t0 = time.perf_counter()
        for _ in range(2):
            trainer.train_step(batch)
        if variant == "compile":
            compile_s.append(time.perf_counter() - t0)
        times = []
        for _ in range(steps):
            t0 = time.perf_counter()
            trainer.train_step(batch)
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--compile", action="store_true")
    ap.add_argument("--nvs-sizes", default=None, help="comma-separated NVS model resolutions to time (e.g. 32,64)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    import os

    variants = VARIANTS + (("compile",) if a.compile else ())
    load0 = os.getloadavg()[0]
    print(f"torch {torch.__version__}, {a.threads} thread(s), load average {load0:.2f}")
    if a.nvs_sizes:
        sizes = [int(x) for x in a.nvs_sizes.split(",")]
        med = {n: [] for n in sizes}
        for _ in range(a.repeats):
            for n in sizes:
                med[n].append(time_variant("nvs", "today", a.steps, [], n))
        ms = {n: 1e3 * statistics.median(m) for n, m in med.items()}
        print(f"{'NVS px':>6s} {'ms/step':>8s} {'vs ' + str(sizes[0]) + ' px':>9s}")
        for n in sizes:
            print(f"{n:6d} {ms[n]:8.1f} {ms[n] / ms[sizes[0]]:9.2f}", flush=True)
        print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB; load average {os.getloadavg()[0]:.2f} after")
        return
    print(f"{'model':7s} {'variant':14s} {'ms/step':>8s} {'vs today':>8s}")
    for kind in ("policy", "nvs"):
        med, compile_s = {v: [] for v in variants}, []
        for _ in range(a.repeats):
            for v in variants:
                med[v].append(time_variant(kind, v, a.steps, compile_s))
        ms = {v: 1e3 * statistics.median(m) for v, m in med.items()}
        for v in variants:
            print(f"{kind:7s} {v:14s} {ms[v]:8.1f} {ms[v] / ms['today']:8.2f}", flush=True)
        if compile_s:
            print(f"{kind:7s} compile: {sum(compile_s) / a.repeats:.0f} s per build (first steps included)")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS {rss:.0f} MiB; load average {os.getloadavg()[0]:.2f} after")


if __name__ == "__main__":
    main()
