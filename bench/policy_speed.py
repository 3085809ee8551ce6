"""Policy speed on this machine: training samples/s and inference ms per query, per backbone and size.

    .venv/bin/python bench/policy_speed.py                 # the default table (a few minutes, 1 thread)
    .venv/bin/python bench/policy_speed.py --quick         # CPU-profile rows only

Rows: a CPU-profile size (64 px, ResNet width 16, UNet 64/128/256) and the paper width (84 px,
ResNet-18 width 64, UNet 256/512/1024), both backbones; then one training step at 84 px
(crop 76), batch 64, two views, obs horizon 2, for full and reduced ResNet width. Images are
random (speed does not depend on content). Inference is batch 1 with the config's number of
sampling steps (fmp 10 Euler, dp 16 DDIM).
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict

from synih import keys
from synih.modules.policy import PolicyConfig, VisuomotorPolicy
from synih.training.policy_trainer import PolicyTrainer, TrainerConfig


def make_batch(cfg: PolicyConfig, batch: int) -> TensorDict:
    t, (h, w) = cfg.obs_horizon, cfg.image_size
    data = {k: torch.randint(0, 256, (batch, t, 3, h, w), dtype=torch.uint8) for k in cfg.image_keys}
    for k, d in ((keys.EEF_POS, 3), (keys.EEF_QUAT, 4), (keys.GRIPPER_QPOS, 2)):
        data[k] = torch.randn(batch, t, d)
    data[keys.ACTION] = torch.rand(batch, cfg.pred_horizon, cfg.action_dim) * 2 - 1
    return TensorDict(data, batch_size=[batch])


def measure(cfg: PolicyConfig, batch: int, steps: int, queries: int, amp: str, tmp: str) -> dict[str, float]:
    """Mean seconds per train step (after one warm-up step) and ms per batch-1 query."""
    data = make_batch(cfg, batch)
    policy = VisuomotorPolicy(cfg).fit_normalizers(data)
    trainer = PolicyTrainer(policy, TrainerConfig(num_steps=10**6, warmup_steps=0, amp=amp), tmp)
    trainer.train_step(data)
    t0 = time.perf_counter()
    for _ in range(steps):
        trainer.train_step(data)
    step_s = (time.perf_counter() - t0) / steps
    policy.eval()
    obs = make_batch(cfg, 1).exclude(keys.ACTION)
    gen = torch.Generator().manual_seed(0)
    policy.predict_action(obs, generator=gen)
    t0 = time.perf_counter()
    for _ in range(queries):
        policy.predict_action(obs, generator=gen)
    query_ms = (time.perf_counter() - t0) / queries * 1e3
    params = sum(p.numel() for p in policy.parameters()) / 1e6
    return {"params_M": params, "step_s": step_s, "samples_per_s": batch / step_s, "query_ms": query_ms}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=3, help="timed train steps per row")
    ap.add_argument("--queries", type=int, default=5, help="timed inference queries per row")
    ap.add_argument("--pred-horizon", type=int, default=16)
    ap.add_argument("--amp", default="none", choices=("auto", "bf16", "none"), help="autocast in training")
    ap.add_argument("--quick", action="store_true", help="only the CPU-profile rows")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    cpu = dict(image_size=(64, 64), width=16, stem_pool=False, down_dims=(64, 128, 256), feature_dim=64)
    paper = dict(image_size=(84, 84), width=64, down_dims=(256, 512, 1024), feature_dim=256)
    rows = [("cpu", cpu, b, 32) for b in ("fmp", "dp")]
    if not args.quick:
        rows += [("paper-width", paper, b, 8) for b in ("fmp", "dp")]
        rows += [("84px b64 w64", paper, "fmp", 64), ("84px b64 w16", dict(paper, width=16, down_dims=(64, 128, 256), feature_dim=64), "fmp", 64)]
    print(f"threads={args.threads} pred_horizon={args.pred_horizon} two views, obs_horizon 2, amp={args.amp}")
    print(f"{'size':14s} {'backbone':8s} {'px':>4s} {'width':>5s} {'unet':>14s} {'batch':>5s} {'params M':>8s} {'s/step':>7s} {'samples/s':>9s} {'ms/query':>8s}")
    import tempfile

    for name, size, backbone, batch in rows:
        cfg = PolicyConfig(objective=backbone, pred_horizon=args.pred_horizon, num_inference_steps=10 if backbone == "fmp" else 16, **size)
        with tempfile.TemporaryDirectory() as tmp:
            r = measure(cfg, batch, args.steps, args.queries, args.amp, tmp)
        dims = "/".join(map(str, cfg.down_dims))
        print(
            f"{name:14s} {backbone:8s} {cfg.image_size[0]:4d} {cfg.width:5d} {dims:>14s} {batch:5d} {r['params_M']:8.2f} "
            f"{r['step_s']:7.2f} {r['samples_per_s']:9.1f} {r['query_ms']:8.1f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
