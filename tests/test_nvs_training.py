"""NVS training and evaluation on a tiny real dataset the test collects once (3 Lift demos at 32 px):
a training step lowers the loss, resume continues, a longer run of the same settings continues the
shorter one, the best validation model is kept, LoRA trains only its adapters (+ cc_projection),
evaluate_nvs reports metrics, baselines and latency."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import TINY_NVS
from PIL import Image

from synih import keys
from synih.data.buffer import load_buffer
from synih.modules.checkpoint import load_extra_state
from synih.modules.nvs import NVSConfig, NVSModel, load_nvs, nvs_batch
from synih.nvs_eval import evaluate_nvs, format_tables, timed_sample
from synih.training.nvs_trainer import NVSTrainer, NVSTrainerConfig, train_nvs

SIZE = 32
TINY = {**TINY_NVS, "num_inference_steps": 2}
FAST = dict(batch_size=4, lr=1e-3, warmup_steps=0, amp="none", val_frames=6, val_batch_size=6, val_steps=2,
            grid_rows=2, log_every=1)


@pytest.fixture(scope="module")
def buffer(tmp_path_factory):
    from synih.data.collect import collect_demos

    path = tmp_path_factory.mktemp("nvs_data") / "lift" / "demos.hdf5"
    collect_demos("Lift", path, num_demos=3, image_size=SIZE, workers=0, seed=0, horizon=80, val_ratio=0.34,
                  progress=False)
    buf = load_buffer(path)
    assert buf.splits == ("train", "valid")
    return buf


def _tiny_model(seed=0) -> NVSModel:
    torch.manual_seed(seed)
    return NVSModel(NVSConfig(**TINY))


class Recorder:
    """Logger callback that keeps every (values, step) call."""

    def __init__(self):
        self.calls = []

    def __call__(self, values, step):
        self.calls.append((dict(values), step))

    def series(self, key):
        return [(s, v[key]) for v, s in self.calls if key in v]


def test_one_training_step_lowers_the_loss_on_a_fixed_batch(buffer, tmp_path):
    trainer = NVSTrainer(_tiny_model(), NVSTrainerConfig(**{**FAST, "use_ema": False}), tmp_path)
    batch = buffer.nvs_frames("train", batch_size=8, generator=torch.Generator().manual_seed(0)).sample()
    av, ih, T, fovy = nvs_batch(batch)

    def loss():
        with torch.no_grad():
            return trainer.model.training_loss(av, ih, T, fovy, generator=torch.Generator().manual_seed(3)).item()

    before = loss()
    trainer.step_generator = lambda: torch.Generator().manual_seed(3)  # the same noise as the measurement
    trainer.train_step([batch])
    assert trainer.step == 1
    assert loss() < 0.9 * before


def test_resume_continues_step_count_and_optimizer_state(buffer, tmp_path):
    cfg = NVSTrainerConfig(**{**FAST, "num_steps": 3, "checkpoint_every": 3, "val_every": 0})
    rec = Recorder()
    out = train_nvs(buffer, NVSConfig(**TINY), cfg, tmp_path, logger=rec)
    assert [s for s, _ in rec.series("train/loss")] == [1, 2, 3]
    assert load_extra_state(tmp_path / "checkpoints" / "step_00000003")["step"] == 3
    cfg5 = NVSTrainerConfig(**{**FAST, "num_steps": 5, "checkpoint_every": 1, "val_every": 0})
    resumed = NVSTrainer(_tiny_model(seed=1), cfg5, tmp_path)  # other init: the checkpoint must overwrite it
    assert resumed.step == 3
    assert all(s["step"].item() == 3 for s in resumed.optimizer.state_dict()["state"].values())
    saved = load_nvs(out).state_dict()  # val_every=0: the final EMA model of the 3-step run
    assert resumed.ema is not None and resumed.ema.optimization_step == 3
    rec2 = Recorder()
    train_nvs(buffer, NVSConfig(**TINY), cfg5, tmp_path, logger=rec2)
    assert [s for s, _ in rec2.series("train/loss")] == [4, 5]
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["step_00000004", "step_00000005"]
    assert not all(torch.equal(a, b) for a, b in zip(saved.values(), load_nvs(out).state_dict().values()))
    with pytest.raises(ValueError, match="differs"):
        NVSTrainer(NVSModel(NVSConfig(**{**TINY, "prediction_type": "v_prediction"})), cfg5, tmp_path)


def test_checkpoint_selection_keeps_the_best_validation_model(buffer, tmp_path):
    cfg = NVSTrainerConfig(**{**FAST, "num_steps": 6, "val_every": 1, "checkpoint_every": 6, "lr": 3e-3,
                              "use_ema": False})
    rec = Recorder()
    out = train_nvs(buffer, NVSConfig(**TINY), cfg, tmp_path, logger=rec)
    psnrs = rec.series("val/psnr")
    assert [s for s, _ in psnrs] == [1, 2, 3, 4, 5, 6]
    assert len({round(v, 4) for _, v in psnrs}) > 1, "validation PSNR never changed: selection untested"
    best_step, best = max(psnrs, key=lambda sv: sv[1])
    meta = load_extra_state(out)
    assert meta["step"] == best_step and meta["psnr"] == pytest.approx(best)
    # The kept model reproduces its validation score (same frames, same noise).
    trainer = NVSTrainer(load_nvs(out), NVSTrainerConfig(**{**FAST, "use_ema": False}), tmp_path / "re")
    split = buffer.frames("valid")
    idx = torch.linspace(0, split.batch_size[0] - 1, cfg.val_frames).round().long()
    scores, _, _ = trainer.validate(split[idx].apply(lambda x: x.as_subclass(torch.Tensor)))
    assert scores["val/psnr"] == pytest.approx(best, abs=1e-4)
    # One grid per validation: rows AV | GT-IH | Syn-IH at camera resolution; also sent to the logger.
    grid = np.asarray(Image.open(tmp_path / "grids" / f"step_{best_step:08d}.png"))
    assert grid.shape == (2 * (SIZE + 2) + 2, 3 * SIZE + 4 * 2, 3)
    assert len(rec.series("val/grid")) == 6


def test_lora_finetune_trains_only_adapters_and_cc_projection(buffer, tmp_path):
    base_dir = train_nvs(buffer, NVSConfig(**TINY), NVSTrainerConfig(**{**FAST, "num_steps": 1, "val_every": 0}),
                         tmp_path / "base")
    base = load_nvs(base_dir).state_dict()
    adapted = r"(\.to_q|\.to_k|\.to_v|\.to_out\.0)\.weight$"
    for train_cc in (True, False):
        cfg = NVSTrainerConfig(**{**FAST, "num_steps": 2, "val_every": 2, "finetune": "lora", "lora_rank": 2,
                                  "lora_alpha": 4, "lora_dropout": 0.0, "train_cc_projection": train_cc})
        run = tmp_path / f"lora_cc{train_cc}"
        trainer = NVSTrainer(load_nvs(base_dir), cfg, run)
        names = set(trainer.trainable)
        assert names and all("lora_" in n or (train_cc and n.startswith("cc_projection.")) for n in names)
        assert any(n.startswith("cc_projection.") for n in names) == train_cc
        out = trainer.fit(buffer)
        tuned = load_nvs(out).state_dict()  # LoRA merged into a plain model
        assert tuned.keys() == base.keys()
        changed = {k for k in base if not torch.equal(base[k], tuned[k])}
        import re

        assert changed, "LoRA fine-tuning changed nothing"
        for k in changed:
            assert (k.startswith("unet.") and re.search(adapted, k)) or (train_cc and k.startswith("cc_projection.")), k
        assert any(k.startswith("cc_projection.") for k in changed) == train_cc
        assert (run / "lora" / "lora.safetensors").is_file()
    with pytest.raises(ValueError, match="needs base_dir"):
        train_nvs(buffer, NVSConfig(**TINY), NVSTrainerConfig(finetune="lora"), tmp_path / "x")


def test_evaluate_nvs_reports_metrics_baselines_and_latency(buffer):
    model = _tiny_model().eval()
    res = evaluate_nvs(model, buffer, "valid", num_steps=2, guidance_scale=1.0, max_frames=8, amp="none",
                       latency_steps=(2, 1), latency_repeats=1)
    json.dumps(res)
    assert res["frames"] == 8 and set(res["metrics"]) == {"nvs", "av_resized", "mean_train_ih"}
    for scores in res["metrics"].values():
        assert set(scores) >= {"psnr", "ssim", "psnr_mask", "ssim_mask"}
        assert all(np.isfinite(v) for v in scores.values())
    assert 0.0 < res["mask_fraction"] < 1.0
    assert "LPIPS" in res["lpips_note"] or "lpips" in res["metrics"]["nvs"]
    # The mean-image baseline, computed independently here on the same 8 frames.
    train_ih = buffer.frames("train").get(keys.IH_IMAGE).as_subclass(torch.Tensor).double()
    mean = train_ih.mean(0).round() / 255.0
    split = buffer.frames("valid")
    idx = torch.linspace(0, split.batch_size[0] - 1, 8).round().long()
    gt = split.get(keys.IH_IMAGE)[idx].as_subclass(torch.Tensor).double() / 255.0
    ref = (10 * torch.log10(1.0 / ((gt - mean) ** 2).mean(dim=(1, 2, 3)))).mean().item()
    assert res["metrics"]["mean_train_ih"]["psnr"] == pytest.approx(ref, abs=1e-3)
    # Mask PSNR: the unchanging pixels are excluded, so the mean image does worse there.
    assert res["metrics"]["mean_train_ih"]["psnr_mask"] < res["metrics"]["mean_train_ih"]["psnr"]
    rows = res["latency"]
    assert [(r["steps"], r["guidance"]) for r in rows] == [(2, False), (2, True), (1, False), (1, True)]
    for r in rows:
        assert min(r["encode_ms"], r["denoise_ms"], r["decode_ms"]) > 0
        assert r["encode_ms"] + r["denoise_ms"] + r["decode_ms"] == pytest.approx(r["total_ms"])
    assert "| NVS model |" in format_tables(res) and "| DDIM steps |" in format_tables(res)


def test_evaluate_nvs_passes_the_guidance_interval(buffer):
    """guidance_steps=0 under guidance 3 scores exactly like no guidance; full CFG differs."""
    model = _tiny_model().eval()
    kw = dict(num_steps=2, max_frames=4, amp="none", latency_steps=(), lpips=False)
    plain = evaluate_nvs(model, buffer, "valid", guidance_scale=1.0, **kw)["metrics"]["nvs"]
    none = evaluate_nvs(model, buffer, "valid", guidance_scale=3.0, guidance_steps=0, **kw)["metrics"]["nvs"]
    full = evaluate_nvs(model, buffer, "valid", guidance_scale=3.0, **kw)["metrics"]["nvs"]
    assert none == plain and full != plain


def _pixels(frames, world_points):
    """AV pixels (x, y) [B, 2] of world points [B, 3] through the simulator's own camera matrices."""
    c2w = frames.get(keys.extrinsic_key(keys.AGENTVIEW)).double()
    K = frames.get(keys.intrinsic_key(keys.AGENTVIEW)).double()
    p = torch.cat([world_points.double(), torch.ones_like(world_points[:, :1]).double()], -1)
    p = (K @ (torch.linalg.inv(c2w) @ p[..., None])[:, :3])[..., 0]
    return (p[:, :2] / p[:, 2:]).floor().long()


def test_the_gripper_square_covers_the_simulators_grip_site(buffer):
    """On rendered Lift frames the square sits where the simulator's own camera matrices put the
    grip site (eef_pos in the world); with decoys it is shifted but still covers the point it is
    placed on, more of the frame is covered, and the same generator seed gives the same squares."""
    from synih.images import GRIPPER_IN_IH, hide_gripper

    frames = buffer.frames("train")[:40].apply(lambda x: x.as_subclass(torch.Tensor))
    av, _, T, fovy = nvs_batch(frames)

    def covered(hidden, pixels):
        inside = ((pixels >= 0) & (pixels < SIZE)).all(-1)
        assert inside.sum() >= 20
        return (hidden[inside.nonzero()[:, 0], :, pixels[inside, 1], pixels[inside, 0]] == 127).all()

    hidden = hide_gripper(av, T, fovy, 0.3)
    assert covered(hidden, _pixels(frames, frames.get(keys.EEF_POS)))
    assert (hidden != av).any(dim=(1, 2, 3)).float().mean() > 0.5  # most views change
    assert ((hidden != av).float().mean(dim=(1, 2, 3)) < 0.2).all()  # by a square, not the whole frame

    ih_c2w = frames.get(keys.extrinsic_key(keys.EYE_IN_HAND)).double()
    point = (ih_c2w[:, :3, :3] @ torch.tensor(GRIPPER_IN_IH, dtype=torch.float64) + ih_c2w[:, :3, 3])
    plain = hide_gripper(av, T, fovy, 0.5)
    decoyed = hide_gripper(av, T, fovy, 0.5, decoys=2, generator=torch.Generator().manual_seed(0))
    assert covered(decoyed, _pixels(frames, point))
    assert (decoyed == 127).float().mean() > (plain == 127).float().mean()
    again = hide_gripper(av, T, fovy, 0.5, decoys=2, generator=torch.Generator().manual_seed(0))
    other = hide_gripper(av, T, fovy, 0.5, decoys=2, generator=torch.Generator().manual_seed(1))
    assert torch.equal(again, decoyed) and not torch.equal(other, decoyed)


def test_training_with_hide_gripper_prob_1_hides_the_gripper_in_every_view(buffer, tmp_path):
    from synih.images import hide_gripper

    seen = []

    class Spy(NVSModel):
        def training_loss(self, av_image, *args, **kwargs):
            seen.append(av_image.clone())
            return super().training_loss(av_image, *args, **kwargs)

    batch = buffer.frames("train")[:8].apply(lambda x: x.as_subclass(torch.Tensor))
    av, _, T, fovy = nvs_batch(batch)
    torch.manual_seed(0)
    cfg = {**FAST, "use_ema": False, "hide_gripper_prob": 1.0, "hide_gripper_size": 0.3, "hide_gripper_decoys": 0}
    NVSTrainer(Spy(NVSConfig(**TINY)), NVSTrainerConfig(**cfg), tmp_path / "plain").train_step([batch])
    torch.testing.assert_close(seen[0], hide_gripper(av, T, fovy, 0.3))
    NVSTrainer(Spy(NVSConfig(**TINY)), NVSTrainerConfig(**{**cfg, "hide_gripper_decoys": 2}), tmp_path / "decoys").train_step([batch])
    assert (seen[1] == 127).sum() > (seen[0] == 127).sum()


def test_evaluate_nvs_scores_synthesis_with_the_gripper_hidden(buffer):
    model = _tiny_model().eval()
    kw = dict(num_steps=2, guidance_scale=1.0, max_frames=6, amp="none", latency_steps=(), lpips=False)
    plain = evaluate_nvs(model, buffer, "valid", **kw)["metrics"]
    res = evaluate_nvs(model, buffer, "valid", hide_gripper=0.5, hide_gripper_decoys=2, **kw)["metrics"]
    assert res["nvs"] == plain["nvs"]  # the hidden pass leaves the plain scores alone
    assert set(res["nvs_gripper_hidden"]) == set(res["nvs"]) and res["nvs_gripper_hidden"] != res["nvs"]
    with pytest.raises(ValueError, match="hide_gripper=0"):
        evaluate_nvs(model, buffer, "valid", hide_gripper=0.0, **kw)


def test_timed_sample_equals_sample(buffer):
    model = _tiny_model().eval()
    av, _, T, fovy = nvs_batch(buffer.frames("valid")[:3].apply(lambda x: x.as_subclass(torch.Tensor)))
    kw = dict(num_steps=3, guidance_scale=2.0, out_hw=(SIZE, SIZE))
    ref = model.sample(av, T, fovy, generator=torch.Generator().manual_seed(5), **kw)
    out, seconds = timed_sample(model, av, T, fovy, generator=torch.Generator().manual_seed(5), **kw)
    assert torch.equal(out, ref) and seconds["total"] >= seconds["encode"] + seconds["decode"]
    assert "encode_condition" not in vars(model) and "decode_latent" not in vars(model)  # wrappers removed


def test_config_errors_are_clear(buffer, tmp_path):
    with pytest.raises(ValueError, match="grad_accum"):
        NVSTrainerConfig(grad_accum=0)
    with pytest.raises(ValueError, match="amp"):
        NVSTrainerConfig(amp="fp16")
    with pytest.raises(ValueError, match="hide_gripper_prob=1.5"):
        NVSTrainerConfig(hide_gripper_prob=1.5)
    with pytest.raises(ValueError, match="no 'test' split"):
        train_nvs(buffer, NVSConfig(**TINY), NVSTrainerConfig(**{**FAST, "val_split": "test"}), tmp_path)
    with pytest.raises(FileNotFoundError, match="base_dir"):
        train_nvs(buffer, None, NVSTrainerConfig(**FAST), tmp_path, base_dir=Path(tmp_path) / "absent")


def test_a_longer_synthesizer_continues_the_shorter_run_of_its_settings(buffer, tmp_path):
    """stage=nvs with more nvs.train.num_steps (constant LR schedule) resumes the built shorter run
    of the same settings at its last step - the weights its own directory trained on to that
    length gets; other settings, or a schedule that depends on the run's length, start at step 0."""
    import shutil

    from hydra import compose, initialize_config_dir

    from synih.stages.settings import settings_from
    from synih.stages.synthesizer import nvs_configs, stage_nvs

    def cfg(*overrides):  # the fixture's data root: profile=smoke's 3 demos, demo_2 held out
        with initialize_config_dir(config_dir=str(Path(__file__).resolve().parents[1] / "conf"), version_base="1.3"):
            return settings_from(compose("config", overrides=[
                "profile=smoke", "profile_name=smoke", "logger=none", f"data.root={Path(buffer.path).parents[1]}",
                "nvs.train.checkpoint_every=4", "nvs.train.val_every=4", "nvs.model.av_warp=false",  # trains on `buffer`
                "nvs.model.av_source_size=0", *overrides])).synth

    short = stage_nvs(cfg("nvs.train.num_steps=4")).parent
    longer = stage_nvs(cfg("nvs.train.num_steps=8")).parent
    assert json.loads((longer / "continued_from.json").read_text()) == {"artifact": short.name, "step": 4}
    assert [p.name for p in sorted((longer / "checkpoints").iterdir())] == ["step_00000004", "step_00000008"]

    resumed = tmp_path / "resumed"  # the short run's own directory, trained on to 8 steps
    shutil.copytree(short, resumed)
    train_nvs(buffer, *nvs_configs(cfg("nvs.train.num_steps=8")), resumed)
    got, want = load_nvs(longer / "nvs").state_dict(), load_nvs(resumed / "nvs").state_dict()
    assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in want)

    stage_nvs(cfg("nvs.train.num_steps=4", "++nvs.train.lr_schedule=cosine"))
    for other in ("nvs.train.batch_size=4", "++nvs.train.lr_schedule=cosine"):
        fresh = stage_nvs(cfg("nvs.train.num_steps=8", other)).parent
        assert fresh != longer and not (fresh / "continued_from.json").exists()
