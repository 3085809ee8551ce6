"""Synthesis speed vs quality per sampler setting, against 50-step CFG DDIM measured in the same run.

    python bench/nvs_speed.py --model data/artifacts/nvs/<hash>/nvs --data data/lift/demos.hdf5 \\
        [--student DIR] [--frames 32] [--repeats 3] [--batch-sizes 1,4,8,16] [--amp auto] [--compile]
    python bench/nvs_speed.py --preset zeronvs [--checkpoint zeronvs.ckpt] --batch-sizes 1 --settings baseline,ddim1

For each setting (DDIM 50/20/10/4/1 and DPM-Solver++ 20/10/4, each with and without CFG, CFG on
only the first 20% of the steps, and the distilled student when ``--student`` is given): the
median ms per frame over ``--repeats`` timed runs after one warm-up (encode / denoise / decode
split at batch 1), frames per second at each batch size, peak memory (CUDA: max_memory_allocated
above the memory in use before the run; CPU: peak RSS growth over the run, sampled from
/proc/self/statm every 2 ms), PSNR / SSIM on held-out in-hand views (``--data``; synih.nvs_eval's
metrics, whole frame and the varying-pixel mask), and the speed-up over the baseline. Prints a
Markdown table and writes the JSON (atomically) to ``--out``. With ``--preset zeronvs`` and no
checkpoint the weights are random: speed does not depend on them, quality is not reported.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import threading
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

BASELINE = "ddim50_cfg"


def sampler_settings(guidance: float = 3.0, student: bool = False) -> list[dict]:
    """The benchmarked settings, baseline first: {name, sampler, steps, guidance_scale, guidance_steps, model}."""
    rows = []

    def add(name, sampler, steps, g, gsteps=None, model="teacher"):
        rows.append(dict(name=name, sampler=sampler, steps=steps, guidance_scale=g, guidance_steps=gsteps, model=model))

    for sampler, steps in (("ddim", (50, 20, 10, 4, 1)), ("dpm", (20, 10, 4))):
        for n in steps:
            add(f"{sampler}{n}_cfg", sampler, n, guidance)
            if n >= 10:  # the guidance interval: CFG on the first 20% of the steps only
                add(f"{sampler}{n}_cfg_first20%", sampler, n, guidance, 0.2)
            add(f"{sampler}{n}", sampler, n, 1.0)
    if student:
        add("student", "ddim", None, 1.0, model="student")
    return rows


def unet_calls(model, setting: dict) -> int:
    """UNet evaluations per frame of a setting (a guided step is two)."""
    steps = setting["steps"] or model.config.num_inference_steps
    g = setting["guidance_scale"] if setting["guidance_scale"] is not None else model.config.guidance_scale
    guided = model.guided_steps(setting["guidance_steps"], steps) if g != 1.0 else 0
    return steps + guided


class PeakMemory:
    """Peak memory in MiB above the level at entry: CUDA max_memory_allocated, or on CPU the peak
    RSS (/proc/self/statm, sampled every 2 ms by a thread)."""

    def __init__(self, device: torch.device):
        self.device, self.peak_mb, self.method = device, 0.0, ""

    @staticmethod
    def rss_mb() -> float:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

    def __enter__(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            self.start = torch.cuda.memory_allocated(self.device) / 2**20
            torch.cuda.reset_peak_memory_stats(self.device)
            self.method = "cuda max_memory_allocated"
        else:
            self.start, self._max, self._stop = self.rss_mb(), 0.0, threading.Event()
            self.method = "peak RSS growth (/proc/self/statm, 2 ms sampling)"

            def watch():
                while not self._stop.is_set():
                    self._max = max(self._max, self.rss_mb())
                    time.sleep(0.002)

            self._thread = threading.Thread(target=watch, daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            self.peak_mb = torch.cuda.max_memory_allocated(self.device) / 2**20 - self.start
        else:
            self._stop.set()
            self._thread.join()
            self.peak_mb = max(self._max, self.rss_mb()) - self.start
        return False


def _inputs(frames, b: int, device):
    """(av, ih, T, fovy) of the first ``b`` frames, cycling if there are fewer."""
    from synih.modules.nvs import nvs_batch

    idx = torch.arange(b) % frames.batch_size[0]
    return tuple(x.to(device) for x in nvs_batch(frames[idx]))


def _sample_kwargs(setting: dict) -> dict:
    return dict(num_steps=setting["steps"], guidance_scale=setting["guidance_scale"], sampler=setting["sampler"],
                guidance_steps=setting["guidance_steps"])


def time_setting(model, frames, setting: dict, batch_sizes, repeats: int, amp_dtype) -> dict:
    """({"b": {ms_per_frame, fps, peak_mb, encode_ms, denoise_ms, decode_ms}}, memory method): medians
    over ``repeats`` timed runs after one warm-up run, per batch size b."""
    from synih.nvs_eval import timed_sample

    device = next(model.parameters()).device
    out = {}
    for b in batch_sizes:
        av, _, T, fovy = _inputs(frames, b, device)
        runs = []
        with torch.autocast(device.type, dtype=amp_dtype or torch.bfloat16, enabled=amp_dtype is not None):
            timed_sample(model, av, T, fovy, generator=torch.Generator(device).manual_seed(0), **_sample_kwargs(setting))
            with PeakMemory(device) as mem:
                for r in range(repeats):
                    gen = torch.Generator(device).manual_seed(r)
                    runs.append(timed_sample(model, av, T, fovy, generator=gen, **_sample_kwargs(setting))[1])
        med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        out[str(b)] = {"ms_per_frame": 1000.0 * med["total"] / b, "fps": b / med["total"], "peak_mb": mem.peak_mb,
                  **{f"{k}_ms": 1000.0 * med[k] / b for k in ("encode", "denoise", "decode")}}
    return out, mem.method


@torch.no_grad()
def quality(model, frames, mask, setting: dict, amp_dtype, batch: int = 16, seed: int = 0) -> dict:
    """Mean PSNR / SSIM (whole frame and mask) of the setting's samples against the real in-hand views."""
    from synih.nvs_eval import image_metrics

    device = next(model.parameters()).device
    gen = torch.Generator(device).manual_seed(seed)
    scores = {}
    for i in range(0, frames.batch_size[0], batch):
        av, ih, T, fovy = _inputs(frames[i : i + batch], min(batch, frames.batch_size[0] - i), device)
        with torch.autocast(device.type, dtype=amp_dtype or torch.bfloat16, enabled=amp_dtype is not None):
            pred = model.sample(av, T, fovy, generator=gen, out_hw=tuple(ih.shape[-2:]), **_sample_kwargs(setting))
        for k, v in image_metrics(pred, ih, mask).items():
            scores.setdefault(k, []).append(v.float().cpu())
    return {k: torch.cat(v).mean().item() for k, v in scores.items()}


def _load_models(args):
    from synih.modules.nvs import NVSConfig, NVSModel, NVSModule, load_nvs, load_zeronvs

    note = ""
    if args.model:
        teacher = load_nvs(args.model)
    elif args.checkpoint:
        teacher = load_zeronvs(args.checkpoint).model
    else:
        torch.manual_seed(0)
        teacher = NVSModel(NVSConfig.preset(args.preset)).eval()
        note = (f"weights: RANDOM ({args.preset} preset, no checkpoint given) - speed does not depend on the "
                "weights; quality is not measured")
    models = {"teacher": teacher}
    if args.student:
        models["student"] = load_nvs(args.student)
    for name, m in models.items():  # apply the GPU-path flags the way the pipeline does (NVSModule)
        m.to(args.device).requires_grad_(False)
        NVSModule(m, attention=args.attention, compile=args.compile or False)
    return models, note


def _resolve_amp(args, model, frames) -> tuple[torch.dtype | None, dict | None]:
    from synih.modules.nvs import NVSModule

    if args.amp != "auto":
        return NVSModule.AMP_DTYPES[args.amp], None
    from synih import keys

    module = NVSModule(model, num_steps=50, guidance_scale=args.guidance, amp="auto")
    av, _, T, fovy = _inputs(frames, 2, args.device)
    from tensordict import TensorDict

    module(TensorDict({keys.AV_IMAGE: av, keys.T_AV_IH: T, keys.fovy_key(keys.AGENTVIEW): fovy[:, None]}, [2]))
    return module.amp_dtype, module.amp_check


def _synthetic_frames(size: int, n: int):
    """Random frames (speed only, when no --data is given)."""
    import math

    from tensordict import TensorDict

    from synih import keys

    g = torch.Generator().manual_seed(0)
    img = lambda: torch.randint(0, 256, (n, 3, size, size), generator=g, dtype=torch.uint8)  # noqa: E731
    T = torch.eye(4).repeat(n, 1, 1)
    T[:, :3, 3] = 0.1 * torch.randn(n, 3, generator=g)
    return TensorDict({keys.AV_IMAGE: img(), keys.IH_IMAGE: img(), keys.T_AV_IH: T,
                       keys.fovy_key(keys.AGENTVIEW): torch.full((n, 1), math.radians(45.0))}, [n])


def format_table(result: dict) -> str:
    bs = result["batch_sizes"]
    ends = list(dict.fromkeys((bs[0], bs[-1])))  # speed-up at the smallest and largest batch (once if the same)
    head = (f"| setting | UNet calls | ms/frame (b{bs[0]}) | " + " | ".join(f"fps b{b}" for b in bs)
            + f" | peak MiB (b{bs[-1]}) | " + " | ".join(f"speed-up (b{b})" for b in ends)
            + " | PSNR dB | PSNR mask dB | SSIM | ΔPSNR |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in result["rows"]:
        t = r["timing"]
        q = r.get("quality") or {}
        fmt = lambda k, f: f"{q[k]:{f}}" if k in q else "-"  # noqa: E731
        dq = f"{r['psnr_delta']:+.2f}" if r.get("psnr_delta") is not None else "-"
        b1, bl = t[str(bs[0])], t[str(bs[-1])]
        lines.append(f"| {r['name']} | {r['unet_calls']} | {b1['ms_per_frame']:.1f} | "
                     + " | ".join(f"{t[str(b)]['fps']:.3g}" for b in bs)
                     + f" | {bl['peak_mb']:.0f} | " + " | ".join(f"{r['speedup'][str(b)]:.1f}x" for b in ends) + " | "
                     f"{fmt('psnr', '.2f')} | {fmt('psnr_mask', '.2f')} | {fmt('ssim', '.3f')} | {dq} |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--model", help="NVS model directory (save_nvs), e.g. data/artifacts/nvs/<hash>/nvs")
    src.add_argument("--preset", choices=("zeronvs", "small", "small_latent"), help="NVSConfig preset (random weights)")
    p.add_argument("--checkpoint", help="with --preset zeronvs: the ZeroNVS .ckpt to load")
    p.add_argument("--student", help="distilled student directory (synih.training.nvs_distill)")
    p.add_argument("--data", help="demos.hdf5 for held-out quality (and realistic inputs)")
    p.add_argument("--split", default="valid")
    p.add_argument("--frames", type=int, default=32, help="held-out frames for PSNR/SSIM (evenly spaced)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--batch-sizes", default=None, help="comma list (default 1,4,8,16; zeronvs on CPU: 1)")
    p.add_argument("--settings", default=None, help="comma list of setting names (default: all); 'baseline' = ddim50_cfg")
    p.add_argument("--guidance", type=float, default=3.0, help="CFG scale of the guided settings (ZeroNVS: 3.0)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--amp", default="none", choices=("none", "bf16", "fp16", "auto"),
                   help="autocast dtype; auto = NVSModule's check against fp32")
    p.add_argument("--attention", default="sdpa", choices=("sdpa", "eager"))
    p.add_argument("--compile", nargs="?", const=True, default=False, help="torch.compile the UNet [mode]")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="nvs_speed.json")
    args = p.parse_args(argv)
    if args.checkpoint and args.preset != "zeronvs":
        p.error("--checkpoint goes with --preset zeronvs")

    from synih import keys
    from synih.files import write_json
    from synih.nvs_eval import image_metrics, mean_image, varying_pixel_mask

    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    models, note = _load_models(args)
    teacher = models["teacher"]
    default_bs = "1" if (args.preset == "zeronvs" and device.type == "cpu") else "1,4,8,16"
    batch_sizes = [int(b) for b in (args.batch_sizes or default_bs).split(",")]

    mask = frames = None
    if args.data:
        from synih.data.buffer import load_buffer

        buffer = load_buffer(args.data)
        train_ih = buffer.frames("train").get(keys.IH_IMAGE)
        mask, mean_ih = varying_pixel_mask(train_ih), mean_image(train_ih)
        frames = buffer.spaced_frames(args.split, args.frames)
    else:
        frames = _synthetic_frames(teacher.config.image_size, max(batch_sizes))
    measure_quality = args.data is not None and not note
    amp_dtype, amp_check = _resolve_amp(args, teacher, frames)

    settings = sampler_settings(args.guidance, student="student" in models)
    if args.settings:
        want = {s.strip().replace("baseline", BASELINE) for s in args.settings.split(",")} | {BASELINE}
        unknown = want - {s["name"] for s in settings}
        if unknown:
            p.error(f"--settings: unknown {sorted(unknown)}; known: {[s['name'] for s in settings]}")
        settings = [s for s in settings if s["name"] in want]

    rows, mem_method = [], ""
    for s in settings:
        model = models[s["model"]]
        t0 = time.perf_counter()
        timing, mem_method = time_setting(model, frames, s, batch_sizes, args.repeats, amp_dtype)
        row = {**s, "unet_calls": unet_calls(model, s), "timing": timing}
        if measure_quality:
            row["quality"] = quality(model, frames, mask, s, amp_dtype)
        rows.append(row)
        print(f"[nvs_speed] {s['name']}: {timing[str(batch_sizes[0])]['ms_per_frame']:.1f} ms/frame at b{batch_sizes[0]} "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    base = rows[0]
    for r in rows:
        r["speedup"] = {b: base["timing"][b]["ms_per_frame"] / r["timing"][b]["ms_per_frame"] for b in r["timing"]}
        r["psnr_delta"] = (r["quality"]["psnr"] - base["quality"]["psnr"]) if measure_quality else None

    result = {
        "model": args.model or f"preset:{args.preset}", "checkpoint": args.checkpoint, "student": args.student,
        "weights_note": note, "data": args.data, "split": args.split,
        "frames": int(frames.batch_size[0]) if measure_quality else 0, "batch_sizes": batch_sizes,
        "repeats": args.repeats, "baseline": BASELINE, "guidance": args.guidance, "eta": teacher.config.eta,
        "device": str(device), "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or platform.machine(),
        "threads": torch.get_num_threads(), "amp": str(amp_dtype).replace("torch.", "") if amp_dtype else "none",
        "amp_check": amp_check, "attention": args.attention, "compile": args.compile, "memory": mem_method,
        "load_average": os.getloadavg(), "rows": rows,
    }
    if measure_quality:
        ref = image_metrics(mean_ih.to(device).expand(frames.batch_size[0], -1, -1, -1),
                            _inputs(frames, frames.batch_size[0], device)[1], mask)
        result["mean_train_ih"] = {k: v.mean().item() for k, v in ref.items()}
    print(f"\nNVS synthesis speed, {result['model']} on {result['device']} ({result['device_name']}), "
          f"{result['threads']} threads, autocast {result['amp']}, attention {args.attention}, compile {args.compile}, "
          f"load average {result['load_average'][0]:.2f}; median of {args.repeats}; memory: {mem_method}")
    if note:
        print(note)
    if measure_quality:
        print(f"quality: {result['frames']} {args.split} frames of {args.data}; mean training in-hand image "
              f"{result['mean_train_ih']['psnr']:.2f} dB; ΔPSNR vs {BASELINE}")
    print()
    print(format_table(result))
    out = write_json(args.out, result)
    print(f"\nwrote {out}")
    return result


if __name__ == "__main__":
    main()
