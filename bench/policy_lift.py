"""Lift closed-loop benchmark of the Flow Matching Policy on this CPU: collect, train, evaluate.

    .venv/bin/python bench/policy_lift.py                          # av_gtih then av, CPU defaults
    .venv/bin/python bench/policy_lift.py --views av_gtih --steps 3000 --eval-seeds 20
    .venv/bin/python bench/policy_lift.py --measure                # seconds per train step only

Demonstrations: ``--num-demos`` scripted Lift demos at ``--image-size`` px in
``<data>/demos.hdf5`` (collected if missing; demo seeds are >= 10_000_000). Training:
``train_policy`` into ``<out>/<views>/``; an existing finished run is reused (delete it to
retrain). Evaluation: seeds 0..N-1 (never demo seeds), ``--max-steps`` env steps per trial.
Prints one row per views: success, train time, steps, settings.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

from synih import keys  # noqa: E402
from synih.data import load_buffer  # noqa: E402
from synih.modules.policy import PolicyConfig  # noqa: E402
from synih.training.policy_run import fit_normalizers_from_stats, train_policy  # noqa: E402
from synih.training.policy_trainer import PolicyTrainer, TrainerConfig  # noqa: E402

CAMERAS = {"av": (keys.AGENTVIEW,), "av_gtih": keys.CAMERAS}  # the policy cameras of conf/views/


def parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="data/lift_bench", help="directory of demos.hdf5")
    ap.add_argument("--out", default="runs/policy_lift")
    ap.add_argument("--views", default="av_gtih,av")
    ap.add_argument("--num-demos", type=int, default=50)
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--ema-decay", type=float, default=0.999)
    ap.add_argument("--amp", default="none", choices=("auto", "bf16", "none"))
    ap.add_argument("--width", type=int, default=16)
    ap.add_argument("--feature-dim", type=int, default=128)
    ap.add_argument("--down-dims", default="64,128,256")
    ap.add_argument("--pred-horizon", type=int, default=16)
    ap.add_argument("--obs-horizon", type=int, default=2)
    ap.add_argument("--n-action-steps", type=int, default=8)
    ap.add_argument("--inference-steps", type=int, default=10)
    ap.add_argument("--eval-seeds", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--max-steps", type=int, default=200)
    ap.add_argument("--measure", action="store_true", help="only time train steps of the given sizes")
    ap.add_argument("--no-eval", action="store_true")
    return ap.parse_args()


def policy_config(a: argparse.Namespace, views: str) -> PolicyConfig:
    return PolicyConfig(
        objective="fmp", cameras=CAMERAS[views], image_size=(a.image_size, a.image_size), action_dim=7,
        obs_horizon=a.obs_horizon, pred_horizon=a.pred_horizon, n_action_steps=a.n_action_steps, width=a.width,
        stem_pool=False, pool="spatial_softmax", feature_dim=a.feature_dim,
        down_dims=tuple(int(d) for d in a.down_dims.split(",")), num_inference_steps=a.inference_steps,
    )  # fmt: skip


def trainer_config(a: argparse.Namespace) -> TrainerConfig:
    return TrainerConfig(
        num_steps=a.steps, lr=a.lr, weight_decay=1e-6, warmup_steps=a.warmup, ema_max_decay=a.ema_decay,
        checkpoint_every=max(a.steps // 4, 1), val_every=max(a.steps // 4, 1), log_every=max(a.steps // 20, 1),
        amp=a.amp,
    )  # fmt: skip


def ensure_demos(a: argparse.Namespace) -> Path:
    path = Path(a.data) / "demos.hdf5"
    from synih.data.collect import collect_demos

    s = collect_demos("Lift", path, a.num_demos, image_size=a.image_size, workers=2, progress=False)
    if s.demos:
        print(f"collected {s.demos} demos ({s.failures} failures) in {s.seconds:.0f} s -> {path}")
    return path


def measure(a: argparse.Namespace, buffer, views: str, tmp: Path, steps: int = 5) -> float:
    """Seconds per train step on real buffer batches (after 2 warm-up steps)."""
    import tempfile

    cfg = policy_config(a, views)
    from synih.modules.policy import VisuomotorPolicy

    policy = fit_normalizers_from_stats(VisuomotorPolicy(cfg), buffer)
    windows = buffer.policy_windows("train", batch_size=a.batch, obs_horizon=cfg.obs_horizon, pred_horizon=cfg.pred_horizon,
                                    action_horizon=cfg.n_action_steps, obs_keys=(*cfg.image_keys, *keys.PROPRIO_KEYS))
    with tempfile.TemporaryDirectory(dir=tmp) as d:
        trainer = PolicyTrainer(policy, TrainerConfig(num_steps=10**6, warmup_steps=0, amp=a.amp), d)
        for _ in range(2):
            trainer.train_step(windows.sample())
        t0 = time.perf_counter()
        for _ in range(steps):
            trainer.train_step(windows.sample())
        return (time.perf_counter() - t0) / steps


def main() -> None:
    a = parse_args()
    torch.set_num_threads(a.threads)
    buffer = load_buffer(ensure_demos(a))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    views_list = a.views.split(",")
    settings = (f"{a.image_size}px w{a.width} unet{a.down_dims} H{a.pred_horizon} obs{a.obs_horizon} "
                f"act{a.n_action_steps} b{a.batch} lr{a.lr:g} ema{a.ema_decay:g} amp={a.amp} "
                f"demos={len(buffer.episodes('train'))} threads={a.threads}")  # fmt: skip
    if a.measure:
        for v in views_list:
            s = measure(a, buffer, v, out)
            print(f"{v:8s} {s:6.3f} s/step  {a.batch / s:6.1f} samples/s  {settings}")
        return
    rows = []
    for v in views_list:
        run = out / v
        t0 = time.perf_counter()
        log = lambda sc, step, v=v: print(f"[{v}] step {step} " + " ".join(f"{k}={x:.4g}" for k, x in sc.items()), flush=True)
        policy_dir = train_policy(buffer, policy_config(a, v), trainer_config(a), run, logger=log, batch_size=a.batch)
        train_s = time.perf_counter() - t0
        row = {"views": v, "train_s": train_s, "steps": a.steps}
        if not a.no_eval:
            from synih.envs import EnvConfig
            from synih.rollout import evaluate_policy

            cams = keys.CAMERAS if v != "av" else (keys.AGENTVIEW,)
            env_cfg = EnvConfig("Lift", image_size=a.image_size, render_cameras=cams, seed=0)
            t1 = time.perf_counter()
            ok = evaluate_policy(policy_dir, env_cfg, list(range(a.eval_seeds)), a.repeats, a.max_steps).success
            row.update(success=ok.tolist(), rate=float(ok.mean()), eval_s=time.perf_counter() - t1)
            print(f"[{v}] success {int(ok.sum())}/{ok.size} per seed {ok[:, 0].tolist()}", flush=True)
        rows.append(row)
        (run / "bench.json").write_text(json.dumps({**row, "settings": settings}))
    print("\n| views | success | train s | steps | eval s | settings |\n|---|---|---|---|---|---|")
    for r in rows:
        succ = f"{sum(map(sum, r['success']))}/{a.eval_seeds * a.repeats} ({r['rate']:.0%})" if "success" in r else "-"
        print(f"| {r['views']} | {succ} | {r['train_s']:.0f} | {r['steps']} | {r.get('eval_s', 0):.0f} | {settings} |")


if __name__ == "__main__":
    main()
