"""Synthesis from the reprojected agent view when the depth is a real camera's: noisy, with holes.

    python bench/depth_noise.py --model data/artifacts/nvs/<hash>/nvs --data data/can/demos.hdf5
        [--frames 64] [--sigma-mm 0,5,20,50] [--holes 0,0.1,0.3] [--out depth_noise.json]

The simulator's depth is exact. A stereo or structured-light RGB-D camera's error grows with the
square of the distance, and it has no reading at some pixels (edges, dark or shiny surfaces). This
replays evenly spaced frames of the held-out demonstrations, corrupts the agent view's depth as
such a camera would - z + sigma * (z / 1 m)^2 * N(0, 1), then a fraction of the pixels set to 0
(no reading) - reprojects the agent view into the in-hand camera with it, synthesizes, and scores
the synthesis against the real in-hand image (PSNR/SSIM, whole frame and the pixels that vary
across the training frames, as ``stage=nvs`` reports them). The same frames, noise draws and
sampling seed for every row, so rows differ only in the corruption. For a reference: a RealSense
D4xx is specified at about 2 % of the distance at 2 m (5 mm at 1 m), a ZED 2i under 1 % up to 3 m.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")


def held_out_frames(data, model_config, frames: int):
    """Evenly spaced frames of the validation demos, replayed with the agent view the model reads
    and its depth; plus the real in-hand image of each (the file's). A TensorDict [frames]."""
    import dataclasses

    import numpy as np
    import torch

    from synih import keys
    from synih.data.collect import env_config_from_env_args
    from synih.data.hdf5 import open_dataset
    from synih.envs import make_env
    from synih.transforms import synthesis_env_inputs

    with open_dataset(data) as src:
        env_args, hw = src.env_args, src.image_hw
        eps = {n: src.episode(n) for n in src.mask("valid")}
    pairs = [(n, t) for n, ep in eps.items() for t in range(len(ep))]
    pick = [pairs[i] for i in np.linspace(0, len(pairs) - 1, min(frames, len(pairs))).round().astype(int)]
    config = dataclasses.replace(env_config_from_env_args(env_args, int(hw[0])), render_cameras=(keys.AGENTVIEW,),
                                 **synthesis_env_inputs(model_config))
    env, out, loaded = make_env(config), [], None
    try:
        for name, t in pick:
            ep = eps[name]
            td = env.reset_to_state(ep.states[t], model_file=ep.model_file if loaded != name else None)
            loaded = name
            td.set(keys.IH_IMAGE, torch.from_numpy(np.ascontiguousarray(ep.obs["obs/robot0_eye_in_hand_image"][t]))
                   .permute(2, 0, 1))
            out.append(td)
    finally:
        env.close()
    return torch.stack(out)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", required=True, help="NVS directory of a synthesizer with av_warp (save_nvs / stage=nvs)")
    p.add_argument("--data", required=True, help="the task's demos.hdf5 (its buffer is built next to it if missing)")
    p.add_argument("--frames", type=int, default=64)
    p.add_argument("--sigma-mm", default="0,5,20,50", help="comma list: depth noise at 1 m, mm (grows with z^2)")
    p.add_argument("--holes", default="0,0.1,0.3", help="comma list: fraction of pixels without a reading")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="depth_noise.json")
    args = p.parse_args(argv)

    import torch

    from synih import keys
    from synih.data.buffer import load_buffer
    from synih.files import write_json
    from synih.images import corrupt_depth, reproject
    from synih.modules.nvs import NVSModule, agent_view_key, load_nvs
    from synih.nvs_eval import image_metrics, varying_pixel_mask

    torch.set_num_threads(args.threads)
    model = load_nvs(args.model)
    if not model.config.av_warp:
        p.error(f"--model {args.model} reads the agent view itself (av_warp is false): depth does not enter it")
    frames = held_out_frames(args.data, model.config, args.frames)
    ih = frames.get(keys.IH_IMAGE)
    mask = varying_pixel_mask(load_buffer(args.data).frames("train").get(keys.IH_IMAGE))
    nvs = NVSModule(model, seed=args.seed, out_hw=tuple(ih.shape[-2:]))
    av, depth = frames.get(agent_view_key(model.config)), frames.get(keys.AV_DEPTH)
    pose = frames.get(keys.T_AV_IH)
    fovs = frames.get(keys.fovy_key(keys.AGENTVIEW)), frames.get(keys.fovy_key(keys.EYE_IN_HAND))
    rows = []
    for sigma_mm in (float(v) for v in args.sigma_mm.split(",")):
        for holes in (float(v) for v in args.holes.split(",")):
            noisy = corrupt_depth(depth, sigma_mm / 1000.0, holes, torch.Generator().manual_seed(args.seed))
            warp = reproject(av, noisy, fovs[0], pose, fovs[1], model.config.image_size)
            td = frames.select(keys.T_AV_IH, keys.fovy_key(keys.AGENTVIEW)).clone().set(keys.AV_WARP, warp)
            pred = nvs(td).get(keys.IH_IMAGE)
            scores = {k: v.float().mean().item() for k, v in image_metrics(pred, ih, mask).items()}
            rows.append({"sigma_mm_at_1m": sigma_mm, "holes": holes, **scores,
                         "coverage": (warp.sum(1) > 0).float().mean().item()})
            print(f"[depth_noise] sigma {sigma_mm:g} mm, holes {holes:g}: {scores['psnr']:.2f} dB", flush=True)
    z = depth[depth > 0]
    result = {"model": str(args.model), "data": str(args.data), "frames": int(ih.shape[0]), "seed": args.seed,
              "depth_m": {"median": z.median().item(), "min": z.min().item(), "max": z.max().item()}, "rows": rows}
    print(f"\n{result['frames']} held-out frames; agent-view depth {result['depth_m']['min']:.2f}-"
          f"{result['depth_m']['max']:.2f} m (median {result['depth_m']['median']:.2f})\n")
    print("| noise at 1 m | holes | PSNR | SSIM | varying-px PSNR | reprojection covers |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['sigma_mm_at_1m']:g} mm | {100 * r['holes']:.0f} % | {r['psnr']:.2f} dB | {r['ssim']:.3f} | "
              f"{r['psnr_mask']:.2f} dB | {100 * r['coverage']:.0f} % |")
    out = write_json(args.out, result)
    print(f"\nwrote {out}")
    return result


if __name__ == "__main__":
    main()
