"""The GPU check: what a few minutes on one GPU should measure, as one JSON and one table naming the card.

    python bench/gpu_check.py --out gpu_check.json                 # on a GPU: the full check (<= 10 min)
    python bench/gpu_check.py --reduced --device cpu --out x.json  # the same code at CPU sizes (the tests run it)

Sections (each timed, each row a median over ``--repeats`` runs after a warm-up):

1. ``synthesis``: the paper-size synthesizer (ZeroNVS layout: 256 px, latent 32x32x4, CLIP ViT-L/14;
   random weights, speed does not depend on them) at batch 1: 50-step DDIM with CFG (the paper's
   16.5 s/frame setting) in fp32 and bf16, 4-step DDIM with and without CFG and 1-step DDIM in
   bf16, all with SDPA attention, then the few-step rows again with ``torch.compile`` of the UNet.
   ms/frame, peak memory, speed-up over the fp32 baseline.
2. ``control``: the closed loop at paper size (Lift, 84 px, paper-width FMP with obs horizon 2,
   one query per 8 env steps): av_gtih (rendered in-hand view) and av_synih with the 1-step and
   4-step CFG samplers in bf16: policy queries/s, control Hz.
3. ``policy_train``: paper-profile dual-view FMP training steps/s (batch 256, bf16 autocast).
4. ``pipeline``: ``python train.py profile=paper views=av_synih`` on the device with tiny step
   counts (2 demos, 20 policy / NVS steps, 2 trials): the paper profile's code path end to end
   (``--pipeline-dir DIR`` keeps its data and run directory, e.g. to bring results.json back).

``--reduced`` swaps in ``profile=smoke``'s sizes (a 16 px synthesizer, a 32 px policy and env)
and leaves out the ``torch.compile`` rows (compiling takes longer than the rest of a reduced run),
so the test suite runs this same script in a few minutes.
Goals (docs/benchmarks.md): ZeroNVS-size synthesis <= 100 ms/frame, then <= 20 ms, on an H100-class card;
the closed loop with synthesis at >= 10 Hz policy queries.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _bench(name: str):
    """A sibling bench module (bench/ is scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name(f"{name}.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def card_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"CPU: {platform.processor() or platform.machine()}, {os.cpu_count()} cores"


# ----------------------------------------------------------------------------- 1. synthesis
SYNTH_ROWS = [  # (row name, bench/nvs_speed.py setting, autocast, compiled)
    ("ddim50_cfg fp32", "ddim50_cfg", None, False),
    ("ddim50_cfg bf16", "ddim50_cfg", torch.bfloat16, False),
    ("ddim4_cfg bf16", "ddim4_cfg", torch.bfloat16, False),
    ("ddim4 bf16", "ddim4", torch.bfloat16, False),
    ("ddim1 bf16", "ddim1", torch.bfloat16, False),
    ("ddim4_cfg bf16 compile", "ddim4_cfg", torch.bfloat16, True),
    ("ddim1 bf16 compile", "ddim1", torch.bfloat16, True),
]


# profile=smoke's synthesizer (conf/profile/smoke.yaml nvs.model over the small preset)
REDUCED_NVS = dict(image_size=16, unet_channels=(32, 64), unet_attention=(False, True), unet_heads=2,
                   clip_image_size=16, clip_patch_size=8, clip_width=32, clip_layers=1, clip_heads=2,
                   clip_mlp_dim=64, embed_dim=32)


def nvs_model(device: torch.device, reduced: bool):
    """The synthesizer of the check, random weights: ZeroNVS's layout, or profile=smoke's sizes."""
    from synih.modules.nvs import NVSConfig, NVSModel

    torch.manual_seed(0)
    cfg = NVSConfig.preset("small", **REDUCED_NVS) if reduced else NVSConfig.preset("zeronvs")
    return NVSModel(cfg).to(device).eval().requires_grad_(False)


def check_synthesis(device: torch.device, reduced: bool, repeats: int) -> list[dict]:
    from synih.modules.nvs import NVSModule

    nvs_speed = _bench("nvs_speed")
    model = nvs_model(device, reduced)
    cfg = model.config
    NVSModule(model, attention="sdpa")  # the pipeline's attention kernels
    frames = nvs_speed._synthetic_frames(cfg.image_size, 1)
    settings = {s["name"]: s for s in nvs_speed.sampler_settings(3.0)}
    rows, compiled = [], False
    for name, setting, amp, compile_ in SYNTH_ROWS:
        if compile_ and reduced:
            continue
        if compile_ and not compiled:
            NVSModule(model, attention="sdpa", compile=True)  # compiles the UNet in place, once
            compiled = True
        t0 = time.perf_counter()
        timing, method = nvs_speed.time_setting(model, frames, settings[setting], [1], repeats, amp)
        rows.append({"name": name, "unet_calls": nvs_speed.unet_calls(model, settings[setting]),
                     "ms_per_frame": timing["1"]["ms_per_frame"], "peak_mb": timing["1"]["peak_mb"],
                     "memory": method, "wall_s": time.perf_counter() - t0})
        print(f"[gpu_check] synthesis {name}: {rows[-1]['ms_per_frame']:.1f} ms/frame", flush=True)
    base = rows[0]["ms_per_frame"]
    for r in rows:
        r["speedup"] = base / r["ms_per_frame"]
    return rows


# ----------------------------------------------------------------------------- 2. control rate
def _policy_config(reduced: bool, cameras, pred_horizon: int):
    from synih.modules.policy import PolicyConfig

    if reduced:
        return PolicyConfig(cameras=cameras, image_size=(32, 32), width=8, stem_pool=False, down_dims=(32, 64),
                            feature_dim=32, num_keypoints=8, obs_horizon=2, pred_horizon=pred_horizon)
    return PolicyConfig(cameras=cameras, image_size=(84, 84), obs_horizon=2, pred_horizon=pred_horizon)


def _random_policy(cfg, device):
    from synih.modules.policy import VisuomotorPolicy

    policy_speed = _bench("policy_speed")
    torch.manual_seed(0)
    return VisuomotorPolicy(cfg).fit_normalizers(policy_speed.make_batch(cfg, 8)).to(device).eval()


def check_control(device: torch.device, reduced: bool, queries: int) -> list[dict]:
    from synih import keys
    from synih.envs import EnvConfig
    from synih.modules.nvs import NVSModule
    from synih.transforms import SynthesizeInHand

    control_rate, nvs_speed = _bench("control_rate"), _bench("nvs_speed")
    policy = _random_policy(_policy_config(reduced, keys.CAMERAS, 16), device)
    size = policy.config.image_size[0]
    model = nvs_model(device, reduced)
    settings = {s["name"]: s for s in nvs_speed.sampler_settings(3.0)}
    base = dict(env_name="Lift", image_size=size, horizon=(queries + 1) * policy.config.n_action_steps + 1, seed=0)
    rows = [{"views": "av_gtih", "setting": "-",
             **control_rate.run_variant(policy, EnvConfig(**base), queries)}]
    for name in ("ddim1", "ddim4_cfg"):
        s = settings[name]
        module = NVSModule(model, num_steps=s["steps"], guidance_scale=s["guidance_scale"], sampler=s["sampler"],
                           amp="bf16", out_hw=(size, size))
        clock = {"seconds": 0.0, "frames": 0}
        control_rate.clock_sampling(module.model, clock)
        factory = lambda m=module: SynthesizeInHand(m, device=device)  # noqa: E731  (the model stays resident)
        rows.append({"views": "av_synih", "setting": f"{name} bf16",
                     **control_rate.run_variant(policy, EnvConfig(**base, render_cameras=(keys.AGENTVIEW,)), queries,
                                                factory, clock)})
        del module.model.sample  # back to the class method
    for r in rows:
        print(f"[gpu_check] control {r['views']} {r['setting']}: {r['queries_per_s']:.2f} queries/s, "
              f"{r['control_hz']:.1f} Hz", flush=True)
    return rows


# ----------------------------------------------------------------------------- 3. policy training
def check_policy_training(device: torch.device, reduced: bool, steps: int) -> dict:
    from synih import keys
    from synih.training.policy_trainer import PolicyTrainer, TrainerConfig

    policy_speed = _bench("policy_speed")
    cfg = _policy_config(reduced, keys.CAMERAS, 64)
    batch = 8 if reduced else 256
    data = policy_speed.make_batch(cfg, batch).to(device)
    policy = _random_policy(cfg, device).train()
    with tempfile.TemporaryDirectory() as tmp:
        trainer = PolicyTrainer(policy, TrainerConfig(num_steps=10**6, warmup_steps=0, amp="bf16"), tmp)
        trainer.train_step(data)
        times = []
        for _ in range(steps):
            _sync(device)
            t0 = time.perf_counter()
            trainer.train_step(data)
            _sync(device)
            times.append(time.perf_counter() - t0)
    s = statistics.median(times)
    out = {"batch": batch, "params_M": sum(p.numel() for p in policy.parameters()) / 1e6, "s_per_step": s,
           "steps_per_s": 1.0 / s, "samples_per_s": batch / s}
    print(f"[gpu_check] policy training: {out['steps_per_s']:.2f} steps/s at batch {batch}", flush=True)
    return out


# ----------------------------------------------------------------------------- 4. pipeline smoke
def check_pipeline(device: torch.device, reduced: bool, timeout_s: int, keep: str | None = None) -> dict:
    """``train.py`` end to end in a temporary directory, or in ``keep`` (its ``data/`` and ``run/``
    stay there; models already in ``keep/data`` are reused, as train.py reuses its artifacts)."""
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(keep) if keep else Path(tmp)
        # the check's own thread count: more threads than free cores spin instead of working
        args = [sys.executable, "train.py", "views=av_synih", "logger=none", f"device={device}",
                f"threads={torch.get_num_threads()}",
                f"data.root={work}/data", f"hydra.run.dir={work}/run"]
        if reduced:
            args += ["profile=smoke"]
        else:
            args += ["profile=paper", "collect.num_demos=2", "collect.workers=2", "policy.train.num_steps=20",
                     "policy.train.checkpoint_every=10", "policy.train.val_every=10", "nvs.train.num_steps=20",
                     "nvs.train.checkpoint_every=10", "nvs.train.val_every=10", "eval.num_seeds=2", "eval.repeats=1",
                     "eval.max_steps=40", "eval.workers=2", "eval.videos=0", "eval.nvs_frames=16"]
        t0 = time.perf_counter()
        out = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)
        wall = time.perf_counter() - t0
        result_file = work / "run" / "results.json"
        result = json.loads(result_file.read_text()) if result_file.is_file() else None
    ok = out.returncode == 0 and result is not None
    print(f"[gpu_check] pipeline {'ok' if ok else 'FAILED'} in {wall:.0f} s", flush=True)
    return {"ok": ok, "returncode": out.returncode, "wall_s": wall, "command": " ".join(args[1:]),
            "success": None if result is None else result.get("success"),
            "tail": None if ok else (out.stdout[-1500:] + out.stderr[-1500:])}


# ----------------------------------------------------------------------------- report
def format_table(result: dict) -> str:
    lines = [f"GPU check on {result['card']} (torch {result['torch']}, {'reduced' if result['reduced'] else 'full'}"
             f" sizes, {result['wall_s']:.0f} s)", "", "| check | setting | value | speed-up / note |", "|---|---|---|---|"]
    for r in result.get("synthesis", []):
        lines.append(f"| synthesis ms/frame (b1) | {r['name']} ({r['unet_calls']} UNet calls) | {r['ms_per_frame']:.1f}"
                     f" | {r['speedup']:.1f}x, peak {r['peak_mb']:.0f} MiB |")
    for r in result.get("control", []):
        lines.append(f"| closed loop | {r['views']} {r['setting']} | {r['queries_per_s']:.2f} queries/s |"
                     f" {r['control_hz']:.1f} Hz control |")
    if "policy_train" in result:
        p = result["policy_train"]
        lines.append(f"| policy training | batch {p['batch']}, {p['params_M']:.1f} M params, bf16 |"
                     f" {p['steps_per_s']:.2f} steps/s | {p['samples_per_s']:.0f} samples/s |")
    if "pipeline" in result:
        p = result["pipeline"]
        lines.append(f"| pipeline smoke | {'profile=smoke' if result['reduced'] else 'profile=paper'} views=av_synih |"
                     f" {'ok' if p['ok'] else 'FAILED (rc ' + str(p['returncode']) + ')'} | {p['wall_s']:.0f} s |")
    return "\n".join(lines)


SECTIONS = ("synthesis", "control", "policy_train", "pipeline")


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--reduced", action="store_true", help="CPU sizes, the same code (what the tests run)")
    p.add_argument("--sections", default=",".join(SECTIONS), help=f"comma list of {SECTIONS}")
    p.add_argument("--repeats", type=int, default=None, help="timed runs per synthesis row (default 3, reduced 1)")
    p.add_argument("--queries", type=int, default=None, help="policy queries per closed-loop row (default 16, reduced 2)")
    p.add_argument("--steps", type=int, default=None, help="timed policy training steps (default 10, reduced 2)")
    p.add_argument("--pipeline-timeout", type=int, default=300)
    p.add_argument("--pipeline-dir", default=None,
                   help="keep the pipeline run's data/ and run/ (results.json, logs) here; models already in its"
                        " data/ are reused (default: a temporary directory, everything built)")
    p.add_argument("--out", default="gpu_check.json")
    args = p.parse_args(argv)
    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = [s for s in sections if s not in SECTIONS]
    if unknown:
        p.error(f"--sections: unknown {unknown}; expected some of {SECTIONS}")
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda: no CUDA device here (use --reduced --device cpu for the CPU run)")
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    r = args.reduced
    t0 = time.perf_counter()
    result = {"card": card_name(device), "device": str(device), "torch": torch.__version__, "reduced": r,
              "cuda": torch.version.cuda, "load_average": os.getloadavg()}
    if "synthesis" in sections:
        result["synthesis"] = check_synthesis(device, r, args.repeats or (1 if r else 3))
    if "control" in sections:
        result["control"] = check_control(device, r, args.queries or (2 if r else 16))
    if "policy_train" in sections:
        result["policy_train"] = check_policy_training(device, r, args.steps or (2 if r else 10))
    if "pipeline" in sections:
        result["pipeline"] = check_pipeline(device, r, args.pipeline_timeout, args.pipeline_dir)
    result["wall_s"] = time.perf_counter() - t0
    from synih.files import write_json

    print("\n" + format_table(result))
    out = write_json(args.out, result)
    print(f"\nwrote {out}")
    return result


if __name__ == "__main__":
    main()
