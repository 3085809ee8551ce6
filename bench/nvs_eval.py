"""Evaluate a trained NVS model: quality vs baselines on held-out demos, and the latency split.

    python bench/nvs_eval.py --model RUN/nvs --data data/lift/demos.hdf5 [--steps 10] [--guidance 1]
        [--max-frames 128] [--threads 2] [--out nvs_eval.json]

Prints the quality table (PSNR/SSIM, whole frame and varying-pixel mask, against the agent view
resized and the mean training in-hand image; LPIPS if available offline) and the latency table
(ms per frame for encode / denoise / decode at 50/20/10/4 DDIM steps, with and without guidance),
and writes the result of ``synih.nvs_eval.evaluate_nvs`` as JSON.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", required=True, help="NVS checkpoint directory (save_nvs / train_nvs output)")
    p.add_argument("--data", required=True, help="demos.hdf5 (its buffer is built next to it if missing)")
    p.add_argument("--split", default="valid")
    p.add_argument("--steps", type=int, default=None, help="sampling steps (default: the model config's)")
    p.add_argument("--guidance", type=float, default=None, help="guidance scale (default: the model config's)")
    p.add_argument("--sampler", default="ddim", choices=("ddim", "dpm"))
    p.add_argument("--max-frames", type=int, default=None, help="evenly spaced subset of the split")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--amp", default="auto", choices=("auto", "bf16", "none"))
    p.add_argument("--latency-steps", default="50,20,10,4", help="comma list; empty: skip latency")
    p.add_argument("--latency-guidance", type=float, default=3.0)
    p.add_argument("--latency-batch", type=int, default=1)
    p.add_argument("--latency-repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=None, help="JSON path (default: <model>/eval_<split>.json)")
    args = p.parse_args(argv)

    import torch

    from synih.data.buffer import load_buffer
    from synih.files import write_json
    from synih.modules.nvs import load_nvs
    from synih.nvs_eval import evaluate_nvs, format_tables

    torch.set_num_threads(args.threads)
    model = load_nvs(args.model).to(args.device)
    buffer = load_buffer(args.data)
    steps = tuple(int(s) for s in args.latency_steps.split(",") if s.strip())
    result = evaluate_nvs(model, buffer, args.split, args.steps, args.guidance, sampler=args.sampler,
                          max_frames=args.max_frames, batch_size=args.batch_size, amp=args.amp,
                          latency_steps=steps, latency_guidance=args.latency_guidance,
                          latency_batch=args.latency_batch, latency_repeats=args.latency_repeats)
    result.update(model=str(args.model), data=str(args.data))
    print(format_tables(result))
    out = write_json(args.out or os.path.join(args.model, f"eval_{args.split}.json"), result)
    print(f"\nwrote {out}")
    return result


if __name__ == "__main__":
    main()
