"""Evaluate an NVS model on held-out demonstrations: synthesis quality against two baselines, and latency.

Quality (torchmetrics, images in [0, 1]): per-frame PSNR and SSIM of the synthesized in-hand view
against the real one, averaged over frames, on the whole frame and on the mask of pixels that
vary across the training split's in-hand images (most of that view - table, gripper - never
changes, so whole-frame numbers flatter every method). LPIPS only where torchmetrics can build it
without a download. Baselines: the agent-view image resized to the in-hand resolution, and the
mean in-hand image of the training split. With ``hide_gripper`` the model is also scored on the
same frames with the gripper covered in the agent view (``nvs_gripper_hidden``): how much of its
quality comes from seeing the arm rather than from the pose.

Latency: milliseconds per synthesized frame, split into image encoding (``encode_condition``:
image encoder, c_concat, pose), the denoising loop (UNet calls + scheduler steps) and decoding
(``decode_latent``), for each number of DDIM steps with and without classifier-free guidance.
"""

from __future__ import annotations

import importlib.util
import time
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torchmetrics.functional.image import peak_signal_noise_ratio, structural_similarity_index_measure

from synih import keys
from synih.data.buffer import DemoBuffer
from synih.images import hide_gripper as hide_gripper_in
from synih.modules.nvs import NVSModel, NVSModule, autocast_dtype, nvs_batch

LATENCY_STEPS = (50, 20, 10, 4)
METHODS = ("nvs", "av_resized", "mean_train_ih")


# ------------------------------------------------------------------------------------- metrics
def varying_pixel_mask(ih_images: torch.Tensor, threshold: float = 0.05, chunk: int = 512) -> torch.Tensor:
    """bool [H, W]: pixels whose std over frames (max over channels, images in [0, 1]) > ``threshold``.

    ``ih_images`` uint8 [N, 3, H, W] (a memmap is read in chunks).
    """
    n = ih_images.shape[0]
    s1 = s2 = 0.0
    for i in range(0, n, chunk):
        x = ih_images[i : i + chunk].as_subclass(torch.Tensor).double() / 255.0
        s1 = s1 + x.sum(0)
        s2 = s2 + (x * x).sum(0)
    var = (s2 / n - (s1 / n) ** 2).clamp_min(0.0)
    return var.sqrt().amax(0) > threshold


def mean_image(images: torch.Tensor, chunk: int = 512) -> torch.Tensor:
    """uint8 [3, H, W]: the rounded mean of uint8 [N, 3, H, W] images."""
    total = 0.0
    for i in range(0, images.shape[0], chunk):
        total = total + images[i : i + chunk].as_subclass(torch.Tensor).double().sum(0)
    return (total / images.shape[0]).round().clamp(0, 255).to(torch.uint8)


def image_metrics(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-frame [B] psnr, ssim (whole frame) and psnr_mask, ssim_mask (over ``mask`` [H, W]) of uint8 images."""
    p, t = pred.float() / 255.0, target.float() / 255.0
    psnr = peak_signal_noise_ratio(p, t, data_range=1.0, reduction="none", dim=(1, 2, 3))
    ssim, ssim_map = structural_similarity_index_measure(p, t, data_range=1.0, reduction="none", return_full_image=True)
    m = mask.to(p.device, torch.float32)[None, None]  # [1, 1, H, W]
    denom = m.sum() * p.shape[1]
    mse_mask = ((p - t) ** 2 * m).sum(dim=(1, 2, 3)) / denom
    psnr_mask = 10.0 * torch.log10(1.0 / mse_mask.clamp_min(1e-10))
    ssim_mask = (ssim_map * m).sum(dim=(1, 2, 3)) / denom
    return {"psnr": psnr, "ssim": ssim, "psnr_mask": psnr_mask, "ssim_mask": ssim_mask}


def lpips_metric(device: torch.device):
    """(torchmetrics LPIPS module, None) if its weights are available locally, else (None, reason)."""
    if importlib.util.find_spec("torchvision") is None:
        return None, "LPIPS skipped: torchmetrics' LPIPS needs torchvision's pretrained backbone (torchvision not installed)"
    try:
        from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity

        return LearnedPerceptualImagePatchSimilarity(net_type="alex", normalize=True).to(device).eval(), None
    except Exception as e:  # missing weights without network raise several types
        return None, f"LPIPS skipped: could not build it without a download ({type(e).__name__}: {e})"


# ------------------------------------------------------------------------------------- latency
def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@contextmanager
def stage_timer(model: NVSModel, seconds: dict[str, float]):
    """Accumulate wall time of ``encode_condition`` and ``decode_latent`` into ``seconds``
    ("encode", "decode") while ``model.sample`` runs unchanged (instance-level wrappers)."""
    device = next(model.parameters()).device

    def timed(fn, bucket):
        def wrapper(*args, **kwargs):
            _sync(device)
            t = time.perf_counter()
            out = fn(*args, **kwargs)
            _sync(device)
            seconds[bucket] += time.perf_counter() - t
            return out

        return wrapper

    model.encode_condition = timed(model.encode_condition, "encode")
    model.decode_latent = timed(model.decode_latent, "decode")
    try:
        yield seconds
    finally:
        del model.encode_condition, model.decode_latent  # back to the class methods


def timed_sample(model: NVSModel, av, T, fovy, **sample_kwargs) -> tuple[torch.Tensor, dict[str, float]]:
    """``model.sample(...)`` plus its wall time split {"encode", "denoise", "decode", "total"} in seconds;
    "denoise" is everything between encoding and decoding (UNet calls, scheduler steps, noise)."""
    seconds = {"encode": 0.0, "decode": 0.0}
    device = next(model.parameters()).device
    with stage_timer(model, seconds):
        _sync(device)
        t = time.perf_counter()
        out = model.sample(av, T, fovy, **sample_kwargs)
        _sync(device)
        total = time.perf_counter() - t
    return out, {**seconds, "denoise": total - seconds["encode"] - seconds["decode"], "total": total}


def measure_latency(model: NVSModel, frames: TensorDict, steps=LATENCY_STEPS, guidance_scale: float = 3.0,
                    batch: int = 1, repeats: int = 3, amp_dtype: torch.dtype | None = None,
                    sampler: str = "ddim") -> list[dict]:
    """ms per frame {steps, guidance, batch, encode_ms, denoise_ms, decode_ms, total_ms} per setting;
    the median over ``repeats`` timed runs after one warm-up run, on the first ``batch`` frames."""
    if frames.batch_size[0] < batch:
        raise ValueError(f"measure_latency: {frames.batch_size[0]} frames < batch {batch}")
    device = next(model.parameters()).device
    av, _, T, fovy = (x.to(device) for x in nvs_batch(frames[:batch]))
    rows = []
    for n in steps:
        for g in (1.0, guidance_scale):
            kw = dict(num_steps=n, guidance_scale=g, sampler=sampler, generator=torch.Generator(device).manual_seed(0))
            runs = []
            with torch.autocast(device.type, dtype=amp_dtype or torch.bfloat16, enabled=amp_dtype is not None):
                for _ in range(repeats + 1):
                    runs.append(timed_sample(model, av, T, fovy, **kw)[1])
            runs = sorted(runs[1:], key=lambda r: r["total"])
            med = runs[len(runs) // 2]
            rows.append({"steps": n, "guidance": g != 1.0, "guidance_scale": g, "batch": batch,
                         **{f"{k}_ms": 1000.0 * v / batch for k, v in med.items()}})
    return rows


# ---------------------------------------------------------------------------------- evaluation
@torch.no_grad()
def evaluate_nvs(
    model_or_module: NVSModel | NVSModule,
    buffer: DemoBuffer,
    split: str = "valid",
    num_steps: int | None = None,
    guidance_scale: float | None = None,
    *,
    sampler: str = "ddim",
    eta: float | None = None,
    guidance_steps: int | float | None = None,
    max_frames: int | None = None,
    batch_size: int = 32,
    seed: int = 0,
    amp: str = "auto",
    mask_threshold: float = 0.05,
    hide_gripper: float | None = None,
    hide_gripper_decoys: int = 1,
    lpips: bool = True,
    latency_steps=LATENCY_STEPS,
    latency_guidance: float = 3.0,
    latency_batch: int = 1,
    latency_repeats: int = 3,
) -> dict:
    """Synthesis quality on ``split`` vs the two baselines, and the latency table; a JSON-able dict.

    Steps / guidance default to the module's settings (NVSModule) or the model config's.
    ``max_frames``: an evenly spaced subset of the split. ``latency_steps=()`` skips latency.
    ``hide_gripper``: also score ``nvs_gripper_hidden``, synthesis from agent views whose gripper
    is covered by a square of this fraction of the height, with ``hide_gripper_decoys`` more
    (:func:`synih.images.hide_gripper`; the same squares on every call).
    Returns {"split", "frames", "num_steps", "guidance_scale", "sampler", "mask_fraction",
    "mask_threshold", "metrics": {method: {psnr, ssim, psnr_mask, ssim_mask[, lpips]}},
    "lpips_note", "latency": [rows of measure_latency], "device", "threads", "amp"}.
    """
    if isinstance(model_or_module, NVSModule):
        model = model_or_module.model
        defaults = model_or_module.sample_kwargs
        num_steps = defaults["num_steps"] if num_steps is None else num_steps
        guidance_scale = defaults["guidance_scale"] if guidance_scale is None else guidance_scale
    elif isinstance(model_or_module, NVSModel):
        model = model_or_module
    else:
        raise TypeError(f"evaluate_nvs: expected an NVSModel or NVSModule, got {type(model_or_module).__name__}")
    num_steps = model.config.num_inference_steps if num_steps is None else int(num_steps)
    guidance_scale = model.config.guidance_scale if guidance_scale is None else float(guidance_scale)
    if hide_gripper is not None and not 0 < hide_gripper <= 1:
        raise ValueError(f"evaluate_nvs: hide_gripper={hide_gripper}: expected a fraction of the height in (0, 1] or None")
    if split not in buffer.splits or "train" not in buffer.splits:
        raise ValueError(f"evaluate_nvs: buffer {buffer.path} needs 'train' and {split!r} splits (has {buffer.splits})")
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    amp_dtype = autocast_dtype(amp, device)

    train_ih = buffer.frames("train").get(keys.IH_IMAGE)
    mask = varying_pixel_mask(train_ih, mask_threshold)
    mean_ih = mean_image(train_ih)
    frames = buffer.spaced_frames(split, max_frames)
    lpips_fn, lpips_note = lpips_metric(device) if lpips else (None, "LPIPS not requested")

    methods = METHODS + (("nvs_gripper_hidden",) if hide_gripper is not None else ())
    sample_kw = dict(num_steps=num_steps, guidance_scale=guidance_scale, sampler=sampler, eta=eta,
                     guidance_steps=guidance_steps)
    gen = torch.Generator(device).manual_seed(seed)
    hidden_gen = torch.Generator(device).manual_seed(seed)  # the same noise as the plain pass, frame by frame
    squares_gen = torch.Generator(device).manual_seed(seed)
    per = {m: {} for m in methods}
    for i in range(0, frames.batch_size[0], batch_size):
        av, ih, T, fovy = (x.to(device) for x in nvs_batch(frames[i : i + batch_size]))
        av_resized = F.interpolate(av.float(), size=tuple(ih.shape[-2:]), mode="bilinear", antialias=True,
                                   align_corners=False).round().clamp(0, 255).to(torch.uint8)
        preds = {"av_resized": av_resized, "mean_train_ih": mean_ih.to(device).expand_as(ih)}
        with torch.autocast(device.type, dtype=amp_dtype or torch.bfloat16, enabled=amp_dtype is not None):
            preds["nvs"] = model.sample(av, T, fovy, generator=gen, out_hw=tuple(ih.shape[-2:]), **sample_kw)
            if hide_gripper is not None:
                hidden = hide_gripper_in(av, T, fovy, hide_gripper, decoys=hide_gripper_decoys, generator=squares_gen)
                preds["nvs_gripper_hidden"] = model.sample(hidden, T, fovy, generator=hidden_gen,
                                                           out_hw=tuple(ih.shape[-2:]), **sample_kw)
        for m, pred in preds.items():
            scores = image_metrics(pred, ih, mask)
            if lpips_fn is not None:
                scores["lpips"] = torch.stack([lpips_fn(pred[j : j + 1].float() / 255, ih[j : j + 1].float() / 255)
                                               for j in range(ih.shape[0])])
            for k, v in scores.items():
                per[m].setdefault(k, []).append(v.float().cpu())
    metrics = {m: {k: torch.cat(v).mean().item() for k, v in per[m].items()} for m in methods}

    latency = []
    if latency_steps:
        latency = measure_latency(model, frames, latency_steps, latency_guidance, latency_batch, latency_repeats,
                                  amp_dtype, sampler)
    model.train(was_training)
    return {
        "split": split, "frames": int(frames.batch_size[0]), "num_steps": num_steps, "guidance_scale": guidance_scale,
        "sampler": sampler, "mask_fraction": mask.float().mean().item(), "mask_threshold": mask_threshold,
        "metrics": metrics, "lpips_note": lpips_note, "latency": latency, "device": str(device),
        "threads": torch.get_num_threads(), "amp": str(amp_dtype).replace("torch.", "") if amp_dtype else "none",
    }


def format_tables(result: dict) -> str:
    """The quality and latency tables of an ``evaluate_nvs`` result as Markdown."""
    lines = [f"Synthesis quality on {result['frames']} {result['split']} frames ({result['num_steps']} "
             f"{result['sampler'].upper()} steps, guidance {result['guidance_scale']}; mask = "
             f"{100 * result['mask_fraction']:.1f}% of pixels vary in training):", "",
             "| method | PSNR dB | SSIM | PSNR mask dB | SSIM mask |" + (" LPIPS |" if "lpips" in result["metrics"]["nvs"] else ""),
             "|---|---|---|---|---|" + ("---|" if "lpips" in result["metrics"]["nvs"] else "")]
    names = {"nvs": "NVS model", "av_resized": "agent view resized", "mean_train_ih": "mean training in-hand image",
             "nvs_gripper_hidden": "NVS model, gripper hidden in the agent view"}
    for m, s in result["metrics"].items():
        row = f"| {names.get(m, m)} | {s['psnr']:.2f} | {s['ssim']:.3f} | {s['psnr_mask']:.2f} | {s['ssim_mask']:.3f} |"
        lines.append(row + (f" {s['lpips']:.3f} |" if "lpips" in s else ""))
    lines.append(f"\n{result['lpips_note'] or ''}".rstrip())
    if result["latency"]:
        b = result["latency"][0]["batch"]
        lines += ["", f"Latency, ms per frame (batch {b}, {result['device']}, {result['threads']} threads, "
                      f"autocast {result['amp']}):", "",
                  "| DDIM steps | guidance | encode | denoise | decode | total |", "|---|---|---|---|---|---|"]
        for r in result["latency"]:
            g = f"yes ({r['guidance_scale']:g})" if r["guidance"] else "no"
            lines.append(f"| {r['steps']} | {g} | {r['encode_ms']:.1f} | {r['denoise_ms']:.1f} | "
                         f"{r['decode_ms']:.1f} | {r['total_ms']:.1f} |")
    return "\n".join(lines)


