"""On-policy rounds for the synthesizer (DAgger): the policy's own trials on synthesized views, the
real in-hand view rendered along them, and the synthesizer trained further on those frames.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from pathlib import Path

from synih.stages.common import train_logged
from synih.stages.evaluation import eval_env_config
from synih.stages.inputs import nvs_buffer
from synih.stages.policy import stage_policy
from synih.stages.settings import SynthSettings
from synih.stages.synthesizer import SAMPLER_SPEED_KEYS, nvs_configs, nvs_spec, stage_nvs, synthesizer_dir


def onpolicy_settings(s: SynthSettings) -> dict:
    """``nvs.onpolicy`` as plain values: rounds, trials (per round), seed_start, num_steps, share."""
    node = s.node("onpolicy") or {}
    share = node.get("share")
    return {"rounds": int(node.get("rounds") or 0), "trials": int(node.get("trials") or 0),
            "seed_start": int(node.get("seed_start") or 0), "num_steps": int(node.get("num_steps") or 0),
            "share": None if share is None else float(share)}


def onpolicy_rounds(s: SynthSettings) -> int:
    """``nvs.onpolicy.rounds``: how many times the synthesizer was trained further on the frames
    of the policy's own trials (0: on the demonstrations alone)."""
    return onpolicy_settings(s)["rounds"]


def at_round(s: SynthSettings, rounds: int) -> SynthSettings:
    """``s`` with ``nvs.onpolicy.rounds=rounds`` (the synthesizer of an earlier round), in its
    values and in the config its runs record."""
    def at(nvs: dict) -> dict:
        nvs = copy.deepcopy(nvs)
        nvs["onpolicy"] = {**(nvs.get("onpolicy") or {}), "rounds": int(rounds)}
        return nvs

    log = s.artifacts.log
    if isinstance(log.config.get("nvs"), dict):
        log = dataclasses.replace(log, config={**log.config, "nvs": at(log.config["nvs"])})
    return dataclasses.replace(s, values=at(s.values), artifacts=dataclasses.replace(s.artifacts, log=log))


def onpolicy_seeds(s: SynthSettings) -> list[int]:
    """The trial seeds of round ``nvs.onpolicy.rounds``: ``trials`` fresh seeds per round from
    ``seed_start`` (far from the evaluation's small seeds, below the demonstrations' 10_000_000)."""
    o = onpolicy_settings(s)
    start = o["seed_start"] + (o["rounds"] - 1) * o["trials"]
    return list(range(start, start + o["trials"]))


def stage_onpolicy(s: SynthSettings) -> Path:
    """Collect (or reuse) the frames of round ``nvs.onpolicy.rounds``: the view config's policy
    acting on the in-hand view synthesized by the previous round's synthesizer, on
    :func:`onpolicy_seeds`, with the real in-hand camera rendered along the way
    (:func:`synih.onpolicy.collect_onpolicy_frames`). The env's model seed is the first trial
    seed, not the evaluation's, so no evaluation scene is trained on. Returns the entry's directory."""
    from synih.artifacts import Artifact
    from synih.onpolicy import collect_onpolicy_frames
    from synih.rollout import TRIAL_VERSION
    from synih.stages.threads import sweep_position
    from synih.transforms import SynthesisFactory

    previous = at_round(s, onpolicy_rounds(s) - 1)
    nvs_dir = synthesizer_dir(previous)
    policy_dir = stage_policy(s.onpolicy.policy)
    seeds = onpolicy_seeds(s)
    trials = s.onpolicy.trials
    env_config = dataclasses.replace(eval_env_config(trials), seed=seeds[0])
    sampler = {k: v for k, v in s.sampler.items() if k not in SAMPLER_SPEED_KEYS}
    spec = {"task": s.demos.task.name, "synthesizer": nvs_dir.parent.name, "policy": policy_dir.parent.name,
            "seeds": seeds, "max_steps": trials.max_steps, "sampler": sampler, "env": env_config.record(),
            "trial_version": TRIAL_VERSION}
    art = Artifact(s.artifacts.root, "nvs_onpolicy", spec)
    if art.done:
        print(f"[nvs] reusing the on-policy frames {art.dir}")
        return art.dir
    factory = SynthesisFactory(str(nvs_dir), s.sampler, s.artifacts.device,
                               out_hw=s.demos.image_hw)

    def build(d: Path):
        t0 = time.time()
        record = collect_onpolicy_frames(policy_dir, env_config, seeds, d, max_steps=trials.max_steps,
                                         in_hand_transform_factory=factory, workers=trials.workers,
                                         progress=f"{sweep_position()}on-policy {s.demos.task.name} round {onpolicy_rounds(s)}")
        psnr = [t["psnr"] for t in record["trials"] if t["psnr"] is not None]
        print(f"[nvs] on-policy round {onpolicy_rounds(s)}: {len(record['trials'])} trials "
              f"(success {record['success_rate']:.2f}), {record['frames']} frames, synthesized view "
              f"{sum(psnr) / max(len(psnr), 1):.2f} dB along them, in {time.time() - t0:.0f} s -> {d}")

    art.build(build)
    return art.dir


def stage_nvs_onpolicy(s: SynthSettings) -> Path:
    """Train (or reuse) the synthesizer of round ``nvs.onpolicy.rounds`` (DAgger on the
    synthesizer): the previous round's synthesizer trained ``nvs.onpolicy.num_steps`` more steps
    on the demonstrations pooled with the frames of every round so far (:func:`stage_onpolicy`),
    uniformly or with ``nvs.onpolicy.share`` of each batch from the latter.
    Validation stays on the held-out demonstrations. Returns its model directory."""
    from synih.artifacts import Artifact
    from synih.data.buffer import WithExtraFrames
    from synih.onpolicy import load_onpolicy_frames
    from synih.training.nvs_trainer import train_nvs

    rounds = onpolicy_rounds(s)
    base = stage_nvs(at_round(s, rounds - 1))
    collected = [stage_onpolicy(at_round(s, r)) for r in range(1, rounds + 1)]
    buffer, fp = nvs_buffer(s)
    spec = {**nvs_spec(s, fp), "base": base.parent.name, "onpolicy_frames": [d.name for d in collected]}
    art = Artifact(s.artifacts.root, "nvs", spec)
    if art.done:
        print(f"[nvs] reusing {art.dir}")
        return art.dir / "nvs"
    _, trainer_cfg = nvs_configs(s)
    trainer_cfg = dataclasses.replace(trainer_cfg, num_steps=onpolicy_settings(s)["num_steps"])
    frames = WithExtraFrames(buffer, [load_onpolicy_frames(d) for d in collected], share=onpolicy_settings(s)["share"])
    train_logged(s.artifacts.log, art, f"nvs-{s.demos.task.name}-{s.name}-onpolicy{rounds}", trainer_cfg.num_steps, "nvs",
                 lambda d, logger: train_nvs(frames, None, trainer_cfg, d, logger=logger, base_dir=base),
                 f"[nvs] round {rounds}: trained {base} further on {sum(f.batch_size[0] for f in frames.extra)} "
                 f"on-policy frames and the demonstrations")
    return art.dir / "nvs"
