"""Closed-loop control rate: render -> (synthesize) -> policy, av_gtih vs av_synih per sampler setting.

    python bench/control_rate.py --policy data/artifacts/policy/<hash>/policy --nvs data/artifacts/nvs/<hash>/nvs \\
        [--student DIR] [--settings ddim50_cfg,dpm4,ddim1,student] [--queries 8] [--task Lift] [--device cpu]

Each variant runs the evaluation env of synih.rollout (``make_eval_env``: TorchRL env, the
SynthesizeInHand transform for av_synih, observation history, MultiAction chunk execution) for
``--queries`` policy queries after one warm-up query, with the NVS model loaded once and kept
resident. Wall time is split into synthesis (the transform's own clock), policy (the actor) and
env (simulation, rendering, the other transforms). Reported: policy queries/s and control Hz
(env steps/s; one query every n_action_steps steps). As in evaluation, the transform synthesizes
once per query, only the obs_horizon frames of the window the query reads (frames already
synthesized reused). JSON (atomic) to ``--out``.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from tensordict.nn import TensorDictModuleBase  # noqa: E402


class TimedActor(TensorDictModuleBase):
    """The policy actor with a wall clock (seconds, calls)."""

    def __init__(self, actor):
        super().__init__()
        self.actor, self.in_keys, self.out_keys = actor, actor.in_keys, actor.out_keys
        self.seconds, self.calls = 0.0, 0

    def forward(self, td):
        t0 = time.perf_counter()
        out = self.actor(td)
        self.seconds += time.perf_counter() - t0
        self.calls += 1
        return out


def clock_sampling(model, clock: dict) -> None:
    """Accumulate the wall time and frames of ``model.sample`` into ``clock`` ("seconds", "frames").

    An instance-level wrapper closing over ``clock``: it counts every call, whichever transform
    instance makes it."""
    inner = type(model).sample.__get__(model)

    def sample(av_image, *args, **kwargs):
        t0 = time.perf_counter()
        out = inner(av_image, *args, **kwargs)
        clock["seconds"] += time.perf_counter() - t0
        clock["frames"] += av_image.shape[0]
        return out

    model.sample = sample


def run_variant(policy, env_cfg, queries: int, factory=None, clock: dict | None = None, seed: int = 0) -> dict:
    """Time ``queries`` policy queries (after one warm-up) on the eval env; returns the split.
    ``clock``: the synthesis clock of ``clock_sampling`` on the factory's model."""
    from synih.envs import make_env
    from synih.modules.policy_module import PolicyActor
    from synih.rollout import make_eval_env

    clock = clock if clock is not None else {"seconds": 0.0, "frames": 0}
    env = make_eval_env(policy, make_env(env_cfg), factory)
    try:
        actor = TimedActor(PolicyActor(policy, seed=seed))
        env.set_seed(seed)
        env.rollout(1, actor, break_when_any_done=False)  # warm-up: first render, first synthesis, allocations
        clock.update(seconds=0.0, frames=0)
        actor.seconds, actor.calls = 0.0, 0
        t0 = time.perf_counter()
        rollout = env.rollout(queries, actor, break_when_any_done=False)
        total = time.perf_counter() - t0
    finally:
        env.close(raise_if_closed=False)
    n = rollout.batch_size[-1]
    steps = n * policy.config.n_action_steps
    synth_s, frames = clock["seconds"], clock["frames"]
    env_s = total - synth_s - actor.seconds
    return {"queries": n, "env_steps": steps, "seconds": total, "env_s": env_s, "policy_s": actor.seconds,
            "synth_s": synth_s, "synth_frames": frames, "queries_per_s": n / total, "control_hz": steps / total,
            "ms_per_synth_frame": 1000.0 * synth_s / max(frames, 1) if frames else 0.0}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", required=True, help="dual-view policy directory (load_policy)")
    p.add_argument("--nvs", required=True, help="NVS model directory (save_nvs)")
    p.add_argument("--student", help="distilled student directory (adds the 'student' setting)")
    p.add_argument("--settings", default="ddim50_cfg,ddim20_cfg,dpm4,ddim1", help="comma list of bench/nvs_speed.py settings")
    p.add_argument("--task", default="Lift", help="robosuite env name")
    p.add_argument("--queries", type=int, default=8)
    p.add_argument("--guidance", type=float, default=3.0)
    p.add_argument("--amp", default="none", choices=("none", "bf16", "fp16", "auto"))
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="control_rate.json")
    args = p.parse_args(argv)

    from synih import keys
    from synih.envs import EnvConfig
    from synih.files import write_json
    from synih.modules.nvs import NVSModule, load_nvs
    from synih.modules.policy import load_policy
    from synih.transforms import synthesis_env_inputs, synthesis_transform

    spec = importlib.util.spec_from_file_location("nvs_speed", Path(__file__).with_name("nvs_speed.py"))
    nvs_speed = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(nvs_speed)

    torch.set_num_threads(args.threads)
    policy = load_policy(args.policy).to(args.device)
    if keys.IH_IMAGE not in policy.config.image_keys:
        p.error(f"--policy {args.policy} does not read the in-hand image ({policy.config.image_keys})")
    size = policy.config.image_size[0]
    models = {"teacher": load_nvs(args.nvs).to(args.device)}
    if args.student:
        models["student"] = load_nvs(args.student).to(args.device)
    known = {s["name"]: s for s in nvs_speed.sampler_settings(args.guidance, student=bool(args.student))}
    names = [s.strip() for s in args.settings.split(",") if s.strip()] + (["student"] if args.student else [])
    unknown = [n for n in names if n not in known]
    if unknown:
        p.error(f"--settings: unknown {unknown}; known: {sorted(known)}")
    horizon = (args.queries + 1) * policy.config.n_action_steps + 1
    base = dict(env_name=args.task, image_size=size, horizon=horizon, seed=0)

    rows = [{"views": "av_gtih", "setting": "-", **run_variant(policy, EnvConfig(**base), args.queries)}]
    print(f"[control_rate] av_gtih: {rows[-1]['control_hz']:.1f} Hz", flush=True)
    for name in dict.fromkeys(names):
        s = known[name]
        module = NVSModule(models[s["model"]], num_steps=s["steps"], guidance_scale=s["guidance_scale"],
                           sampler=s["sampler"], guidance_steps=s["guidance_steps"], amp=args.amp, out_hw=(size, size))
        clock = {"seconds": 0.0, "frames": 0}
        clock_sampling(module.model, clock)
        factory = lambda m=module: synthesis_transform(m, device=args.device)[0]  # noqa: E731  (model stays resident)
        env_cfg = EnvConfig(**base, render_cameras=(keys.AGENTVIEW,), **synthesis_env_inputs(module.model.config))
        rows.append({"views": "av_synih", "setting": name,
                     **run_variant(policy, env_cfg, args.queries, factory, clock)})
        del module.model.sample  # back to the class method
        print(f"[control_rate] av_synih {name}: {rows[-1]['control_hz']:.2f} Hz", flush=True)

    result = {"policy": args.policy, "nvs": args.nvs, "student": args.student, "task": args.task,
              "device": args.device, "threads": torch.get_num_threads(), "amp": args.amp,
              "n_action_steps": policy.config.n_action_steps, "obs_horizon": policy.config.obs_horizon,
              "image_size": size, "load_average": os.getloadavg(), "rows": rows}
    print(f"\nClosed-loop rate, {args.task}, {size} px, {args.device}, {result['threads']} threads, autocast {args.amp}, "
          f"n_action_steps {result['n_action_steps']}, obs_horizon {result['obs_horizon']}, {args.queries} queries, "
          f"load average {result['load_average'][0]:.2f}\n")
    print("| views | sampler | queries/s | control Hz | env ms/step | policy ms/query | synth frames/query | "
          "synth ms/frame |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['views']} | {r['setting']} | {r['queries_per_s']:.2f} | {r['control_hz']:.1f} | "
              f"{1000 * r['env_s'] / r['env_steps']:.1f} | {1000 * r['policy_s'] / r['queries']:.1f} | "
              f"{r['synth_frames'] / r['queries']:.1f} | {r['ms_per_synth_frame']:.1f} |")
    out = write_json(args.out, result)
    print(f"\nwrote {out}")
    return result


if __name__ == "__main__":
    main()
