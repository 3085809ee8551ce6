"""Guidance + step distillation of an NVS teacher into a few-step student, on a tiny real dataset
the test collects once (3 Lift demos at 32 px): the student's loss goes down on a fixed batch, the
teacher's pairs are cached, the trained student is what the pipeline's ``student`` sampler runs
(right shapes, same images as its training rollout), and it survives a save/load round trip."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import TINY_NVS
from tensordict import TensorDict

from synih import keys
from synih.data.buffer import load_buffer
from synih.modules.checkpoint import load_extra_state
from synih.modules.nvs import NVSConfig, NVSModel, NVSModule, load_nvs, nvs_batch
from synih.training.nvs_distill import (
    DistillConfig,
    StudentDistiller,
    distill_nvs,
    sampler_rollout,
    student_from_teacher,
)
from synih.transforms import synthesis_kwargs

TINY = {**TINY_NVS, "num_inference_steps": 2}
FAST = dict(teacher_steps=3, teacher_guidance=3.0, num_pairs=8, teacher_batch_size=8, batch_size=4, lr=1e-3,
            warmup_steps=0, amp="none", log_every=1, val_frames=4)


@pytest.fixture(scope="module")
def buffer(tmp_path_factory):
    from synih.data.collect import collect_demos

    path = tmp_path_factory.mktemp("distill_data") / "lift" / "demos.hdf5"
    collect_demos("Lift", path, num_demos=3, image_size=32, workers=0, seed=0, horizon=60, val_ratio=0.34,
                  progress=False)
    return load_buffer(path)


def _teacher(seed=0) -> NVSModel:
    torch.manual_seed(seed)
    return NVSModel(NVSConfig(**TINY)).eval()


def test_student_config_samples_few_steps_without_guidance():
    teacher = NVSModel(NVSConfig(**{**TINY, "timestep_spacing": "leading", "guidance_scale": 3.0, "eta": 1.0}))
    student = student_from_teacher(teacher, 2)
    c = student.config
    assert (c.num_inference_steps, c.guidance_scale, c.eta, c.timestep_spacing) == (2, 1.0, 0.0, "trailing")
    assert c.name == "test_student" and c.unet_channels == teacher.config.unet_channels
    for k, v in teacher.state_dict().items():
        assert torch.equal(student.state_dict()[k], v), k
    with pytest.raises(ValueError, match="student_steps"):
        DistillConfig(student_steps=8)


def test_student_loss_goes_down_on_a_fixed_batch(buffer, tmp_path):
    distiller = StudentDistiller(_teacher(), DistillConfig(**{**FAST, "use_ema": False, "student_steps": 2}), tmp_path)
    frames = buffer.frames("train")[torch.arange(0, 40, 5)].apply(lambda x: x.as_subclass(torch.Tensor))
    noise = torch.randn(8, 3, 16, 16, generator=torch.Generator().manual_seed(1))
    target = distiller.teacher_targets(frames, noise)
    assert target.shape == (8, 3, 16, 16)

    def loss():
        with torch.no_grad():
            return distiller.loss(frames, noise, target).item()

    before = loss()
    for _ in range(5):
        distiller.train_step(frames, noise, target)
    assert distiller.step == 5 and loss() < 0.7 * before


def test_distilled_student_is_what_the_student_sampler_runs_and_round_trips(buffer, tmp_path):
    teacher_dir = tmp_path / "teacher"
    from synih.modules.nvs import save_nvs

    save_nvs(teacher_dir, _teacher())
    logs = []
    cfg = DistillConfig(**{**FAST, "num_steps": 3})
    out = distill_nvs(buffer, teacher_dir, cfg, tmp_path / "run", logger=lambda v, s: logs.append((s, v)))
    assert [s for s, v in logs if "distill/loss" in v] == [1, 2, 3]
    assert (tmp_path / "run" / "pairs.safetensors").is_file()

    # round trip: same config, same tensors, the run's facts in extra_state
    student = load_nvs(out)
    assert student.config.name == "test_student" and student.config.num_inference_steps == 1
    again = load_nvs(out)
    for k, v in student.state_dict().items():
        assert torch.equal(again.state_dict()[k], v), k
    extra = load_extra_state(out)
    assert extra["step"] == 3 and extra["distill"]["teacher_steps"] == 3
    assert math.isfinite(extra["student_psnr"]) and math.isfinite(extra["teacher_psnr"])

    # the pipeline's sampler for nvs.sampler.name=student: student defaults, one UNet call per frame
    kw = synthesis_kwargs({"name": "student", "num_steps": 50, "guidance_scale": 3.0, "amp": "none"})
    module = NVSModule(student, **kw)
    frames = buffer.frames("valid")[:3].apply(lambda x: x.as_subclass(torch.Tensor))
    av, _, T, fovy = nvs_batch(frames)
    td = TensorDict({keys.AV_IMAGE: av, keys.T_AV_IH: T, keys.fovy_key(keys.AGENTVIEW): fovy}, [3])
    img = module(td)[keys.IH_IMAGE]
    assert img.dtype == torch.uint8 and img.shape == (3, 3, 32, 32)

    # the trained rollout (from a given x_T) and the deployed sampler give the same images
    x_T = torch.randn(3, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        z = sampler_rollout(student, student.encode_condition(av, T, fovy), x_T.clone(), 1)
    deployed = student.sample(av, T, fovy, generator=torch.Generator().manual_seed(0))
    assert torch.equal(student.to_uint8(z, (32, 32)), deployed)

    # pairs are reused: a second distiller on the same run_dir loads them instead of sampling
    again = StudentDistiller(_teacher(seed=1), cfg, tmp_path / "run")
    cached = again.pairs(buffer)
    assert cached["target"].shape == (8, 3, 16, 16)
    fresh = StudentDistiller(_teacher(seed=1), cfg, tmp_path / "other").pairs(buffer)
    assert not torch.equal(cached["target"], fresh["target"])  # another teacher's pairs would differ
