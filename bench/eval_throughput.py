"""Evaluation throughput: env steps/s of a real evaluation with 1 and 2 workers, against the env-only limit.

    python bench/eval_throughput.py --policy-av data/artifacts/policy/<av>/policy \\
        --policy data/artifacts/policy/<dual>/policy --nvs data/artifacts/nvs/<hash>/nvs [--task Lift] \\
        [--trials 8] [--max-steps 120] [--workers 1 2]

For each view config - ``av`` (the AV-only policy) and ``av_synih`` (the dual-view policy acting
on the synthesizer's in-hand view, the agent view rendered alone) - the same ``--trials`` seeds
(one repeat each) are evaluated by :func:`synih.rollout.evaluate_policy` with each ``--workers``
(2: the trial queue); env steps are counted by the envs themselves. The env-only limit is the
same cameras with random actions and no policy: a serial env and a ``ParallelEnv`` of the largest
worker count (render + physics). Prints per config: steps/s, the ratio to 1 worker (goal at 2
workers: >= 1.8x), the fraction of the env-only limit (goal: >= 80%), whether the per-trial
results match across worker counts, and the load average before and after (other processes
share the cores: read every ratio with it).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib.util
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from synih import keys  # noqa: E402
from synih.envs import EnvConfig, RobosuiteEnv  # noqa: E402


class CountingEnv(RobosuiteEnv):
    """A RobosuiteEnv that appends the length of each finished episode to ``<count_dir>/<pid>``
    (at the next reset and at close), so steps are counted in whichever process runs the env."""

    def __init__(self, config, count_dir: str):
        super().__init__(config)
        self.count_path = Path(count_dir) / str(os.getpid())
        self.steps = 0

    def _flush(self) -> None:
        if self.steps:
            with open(self.count_path, "a") as f:
                f.write(f"{self.steps}\n")
            self.steps = 0

    def _reset(self, tensordict=None, **kwargs):
        self._flush()
        return super()._reset(tensordict, **kwargs)

    def _step(self, tensordict):
        self.steps += 1
        return super()._step(tensordict)

    def close(self, *args, **kwargs):
        self._flush()
        return super().close(*args, **kwargs)


def counting_env(config, count_dir: str):
    return CountingEnv(config, count_dir)


def counted_steps(count_dir: str) -> int:
    return sum(int(line) for p in Path(count_dir).iterdir() for line in p.read_text().split())


def run_eval(policy, env_cfg, seeds, max_steps: int, workers: int, factory) -> dict:
    from synih.rollout import evaluate_policy

    with tempfile.TemporaryDirectory() as count_dir:
        t0 = time.perf_counter()
        out = evaluate_policy(policy, env_cfg, seeds, max_steps=max_steps, workers=workers, progress=None,
                              in_hand_transform_factory=factory, env_fn=functools.partial(counting_env, count_dir=count_dir))
        seconds = time.perf_counter() - t0
        steps = counted_steps(count_dir)
    return {"workers": workers, "seconds": seconds, "env_steps": steps, "steps_per_s": steps / seconds,
            "success": out.success.filled(-1).tolist(), "errors": len(out.errors)}


def env_limit(env_cfg, steps: int, workers: int) -> dict:
    """Random-action env steps/s: serial and a ParallelEnv of ``workers`` (bench/env_fps.py)."""
    spec = importlib.util.spec_from_file_location("env_fps", Path(__file__).with_name("env_fps.py"))
    env_fps = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(env_fps)
    cfg = dataclasses.replace(env_cfg, horizon=10**6)
    f1, s1 = env_fps._serial(cfg, steps)
    out = {"serial_steps_per_s": f1 / s1}
    if workers > 1:
        fn, sn = env_fps._parallel(cfg, steps, workers)
        out[f"parallel{workers}_steps_per_s"] = fn / sn
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy-av", required=True, help="AV-only policy directory (load_policy)")
    p.add_argument("--policy", required=True, help="dual-view policy directory (load_policy)")
    p.add_argument("--nvs", required=True, help="NVS model directory (save_nvs)")
    p.add_argument("--task", default="Lift", help="robosuite env name")
    p.add_argument("--trials", type=int, default=8)
    p.add_argument("--max-steps", type=int, default=120)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--limit-steps", type=int, default=100, help="env steps per env of the env-only limit")
    p.add_argument("--out", default="eval_throughput.json")
    args = p.parse_args(argv)

    from synih.files import write_json
    from synih.modules.nvs import NVSModule, load_nvs
    from synih.modules.policy import load_policy
    from synih.transforms import synthesis_env_inputs, synthesis_transform

    torch.set_num_threads(1)
    load_before = os.getloadavg()
    seeds = list(range(args.trials))
    model, dual = load_nvs(args.nvs), load_policy(args.policy)
    hw = tuple(dual.config.image_size)
    configs = {
        "av": (load_policy(args.policy_av), (keys.AGENTVIEW,), None),
        "av_synih": (dual, (keys.AGENTVIEW,), lambda: synthesis_transform(NVSModule(model, out_hw=hw))[0]),
    }
    reads = synthesis_env_inputs(model.config)
    result = {"task": args.task, "trials": args.trials, "max_steps": args.max_steps, "load_before": load_before,
              "configs": {}}
    for name, (policy, cams, factory) in configs.items():
        size = policy.config.image_size[0]
        env_cfg = EnvConfig(args.task, image_size=size, render_cameras=cams, horizon=args.max_steps, seed=0,
                            **(reads if factory is not None else {}))  # what the synthesizer reads besides the policy
        runs = [run_eval(policy, env_cfg, seeds, args.max_steps, w, factory) for w in args.workers]
        limit = env_limit(env_cfg, args.limit_steps, max(args.workers))
        base = runs[0]["steps_per_s"]
        top = limit.get(f"parallel{max(args.workers)}_steps_per_s", limit["serial_steps_per_s"])
        for r in runs:
            r["ratio_vs_first"] = r["steps_per_s"] / base
            r["fraction_of_env_limit"] = r["steps_per_s"] / (top if r["workers"] > 1 else limit["serial_steps_per_s"])
        same = all(r["success"] == runs[0]["success"] for r in runs)
        result["configs"][name] = {"runs": runs, "env_limit": limit, "same_trials": same}
        print(f"[eval_throughput] {name}: " + ", ".join(f"{r['workers']} workers {r['steps_per_s']:.1f} steps/s"
                                                        for r in runs), flush=True)
    result["load_after"] = os.getloadavg()
    print(f"\n{args.task}, {args.trials} trials x {args.max_steps} steps max, load average "
          f"{load_before[0]:.2f} before / {result['load_after'][0]:.2f} after\n")
    print("| views | workers | env steps | s | steps/s | vs 1 worker | of env-only limit | same trials |")
    print("|---|---|---|---|---|---|---|---|")
    for name, c in result["configs"].items():
        for r in c["runs"]:
            print(f"| {name} | {r['workers']} | {r['env_steps']} | {r['seconds']:.1f} | {r['steps_per_s']:.1f} | "
                  f"{r['ratio_vs_first']:.2f}x | {100 * r['fraction_of_env_limit']:.0f}% | {c['same_trials']} |")
        lim = c["env_limit"]
        print(f"| {name} env only | - | - | - | " + " / ".join(f"{v:.1f}" for v in lim.values()) + " | - | - | - |")
    out = write_json(args.out, result)
    print(f"\nwrote {out}")
    return result


if __name__ == "__main__":
    main()
