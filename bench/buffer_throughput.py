"""Samples per second from the demo buffer (batch 64): policy windows and NVS frames.

    python bench/buffer_throughput.py [--dataset data/lift/demos.hdf5] [--batch 64] [--iters 50]

Without an existing ``--dataset`` it first collects ``--num-demos`` Lift demos at
``--image-size`` px into a temporary folder (and reports the collection time per demo).
Prints a table: consumer, batch, ms per batch, samples/s, and the training step each batch must
feed (``--step-ms``, default: ResNet-18 fwd+bwd at batch 64 / 84 px on 2 CPU cores, 534 ms,
measured on this 2-core CPU) so the margin is visible.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from synih.data.buffer import load_buffer  # noqa: E402


def _time(fn, iters: int) -> float:
    fn()  # warm-up (page cache, lazy init)
    t0 = time.perf_counter()
    for _ in range(iters):
        fn()
    return (time.perf_counter() - t0) / iters


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", type=Path, default=Path("data/lift/demos.hdf5"))
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--iters", type=int, default=50)
    p.add_argument("--obs-horizon", type=int, default=2)
    p.add_argument("--pred-horizon", type=int, default=16)
    p.add_argument("--num-demos", type=int, default=4, help="demos to collect when --dataset does not exist")
    p.add_argument("--image-size", type=int, default=84)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--step-ms", type=float, default=534.0, help="training step time a batch has to feed")
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    tmp = None
    dataset = args.dataset
    if not dataset.exists():
        from synih.data.collect import collect_demos

        tmp = tempfile.TemporaryDirectory()
        dataset = Path(tmp.name) / "lift" / "demos.hdf5"
        s = collect_demos("Lift", dataset, args.num_demos, image_size=args.image_size, workers=args.workers,
                          val_ratio=0.0)
        print(f"collected {s.demos} Lift demos at {args.image_size} px with {args.workers} workers: "
              f"{s.seconds_per_demo:.1f} s/demo ({s.failures} failures)")

    t0 = time.perf_counter()
    buf = load_buffer(dataset, rebuild=True)
    build_s = time.perf_counter() - t0
    frames = buf.frames("train")
    print(f"buffer: {frames.batch_size[0]} frames, {len(buf.episodes('train'))} train demos, "
          f"built in {build_s:.2f} s at {buf.path}")

    gen = torch.Generator().manual_seed(0)
    pw = buf.policy_windows("train", batch_size=args.batch, obs_horizon=args.obs_horizon,
                            pred_horizon=args.pred_horizon, action_horizon=min(8, args.pred_horizon - args.obs_horizon + 1),
                            generator=gen)
    nvs = buf.nvs_frames("train", batch_size=args.batch, generator=gen)
    rows = [
        (f"policy windows (obs {args.obs_horizon}, act {args.pred_horizon})", _time(pw.sample, args.iters)),
        ("NVS frames (AV, IH, T_AV_IH, K, fovy)", _time(nvs.sample, args.iters)),
    ]
    h, w = frames.get(("pixels", "agentview")).shape[-2:]
    print(f"\n| consumer ({h}x{w} px) | batch | ms / batch | samples / s | batches per {args.step_ms:.0f} ms step |")
    print("|---|---|---|---|---|")
    for name, sec in rows:
        print(f"| {name} | {args.batch} | {sec * 1e3:.2f} | {args.batch / sec:,.0f} | {args.step_ms / (sec * 1e3):.0f} |")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
