"""Fast-synthesis settings on a tiny NVS model: every benchmarked sampler setting's output, the
guidance interval's two limits (exactly full CFG / exactly the conditional-only sampler), the
NVSModule speed flags, and bench/nvs_speed.py end to end. No test asserts a time."""

from __future__ import annotations

import json
import math

import bench_scripts
import pytest
import torch
from conftest import TINY_NVS
from tensordict import TensorDict

from synih import keys
from synih.modules.nvs import NVSConfig, NVSModel, NVSModule, save_nvs

TINY = {**TINY_NVS, "num_inference_steps": 2}


def _bench():
    return bench_scripts.load("nvs_speed")


def _model(seed=0, **overrides) -> NVSModel:
    torch.manual_seed(seed)
    return NVSModel(NVSConfig(**{**TINY, **overrides})).eval()


def _inputs(b=2, hw=(24, 20), seed=0):
    g = torch.Generator().manual_seed(seed)
    av = torch.randint(0, 256, (b, 3, *hw), generator=g, dtype=torch.uint8)
    T = torch.eye(4).repeat(b, 1, 1)
    T[:, :3, 3] = 0.3 * torch.randn(b, 3, generator=g)
    return av, T, torch.full((b,), math.radians(45.0))


@pytest.fixture(scope="module")
def model():
    return _model()


@pytest.mark.parametrize("setting", _bench().sampler_settings(3.0), ids=lambda s: s["name"])
def test_every_benchmarked_setting_gives_uint8_images_of_the_input_size(model, setting):
    av, T, fovy = _inputs()
    out = model.sample(av, T, fovy, num_steps=setting["steps"], guidance_scale=setting["guidance_scale"],
                       sampler=setting["sampler"], guidance_steps=setting["guidance_steps"],
                       generator=torch.Generator().manual_seed(0))
    assert out.dtype == torch.uint8 and out.shape == av.shape
    guided = setting["guidance_scale"] != 1.0
    assert _bench().unet_calls(model, setting) == setting["steps"] + (model.guided_steps(setting["guidance_steps"],
                                                                                          setting["steps"]) if guided else 0)


@pytest.mark.parametrize("sampler,eta", [("ddim", 1.0), ("ddim", 0.0), ("dpm", None)])
def test_guidance_interval_limits_are_exactly_full_cfg_and_conditional_only(model, sampler, eta):
    av, T, fovy = _inputs()

    def run(g, k):
        return model.sample(av, T, fovy, num_steps=4, guidance_scale=g, sampler=sampler, eta=eta, guidance_steps=k,
                            generator=torch.Generator().manual_seed(5))

    full, cond_only = run(3.0, None), run(1.0, None)
    assert not torch.equal(full, cond_only)  # guidance changes the output, so the checks below can fail
    assert torch.equal(run(3.0, 4), full) and torch.equal(run(3.0, 1.0), full) and torch.equal(run(3.0, 99), full)
    assert torch.equal(run(3.0, 0), cond_only) and torch.equal(run(3.0, 0.0), cond_only)
    partial = run(3.0, 2)
    assert not torch.equal(partial, full) and not torch.equal(partial, cond_only)


def test_guided_steps_counts_and_rejects_bad_values():
    assert [NVSModel.guided_steps(k, 10) for k in (None, 0, 3, 12, 0.2, 0.25, 1.0)] == [10, 0, 3, 10, 2, 3, 10]
    for bad in (-1, 1.5, -0.1, True, "2"):
        with pytest.raises((ValueError, TypeError), match="guidance_steps"):
            NVSModel.guided_steps(bad, 10)
    with pytest.raises((ValueError, TypeError), match="guidance_steps"):
        NVSModule(_model(), guidance_steps=-2)


def _td(av, T, fovy):
    return TensorDict({keys.AV_IMAGE: av, keys.T_AV_IH: T, keys.fovy_key(keys.AGENTVIEW): fovy[:, None]}, [av.shape[0]])


def test_module_defaults_to_sdpa_and_eager_attention_agrees():
    av, T, fovy = _inputs()
    m = _model()
    from diffusers.models.attention_processor import AttnProcessor, AttnProcessor2_0

    assert {type(p) for p in m.unet.attn_processors.values()} == {AttnProcessor2_0}  # diffusers' default: SDPA
    sdpa = NVSModule(m, num_steps=2, guidance_scale=2.0)(_td(av, T, fovy))[keys.IH_IMAGE]
    eager_module = NVSModule(m, num_steps=2, guidance_scale=2.0, attention="eager")
    assert {type(p) for p in m.unet.attn_processors.values()} == {AttnProcessor}
    eager = eager_module(_td(av, T, fovy))[keys.IH_IMAGE]
    assert (sdpa.int() - eager.int()).abs().max() <= 1
    with pytest.raises(ValueError, match="attention"):
        NVSModule(m, attention="flash")
    with pytest.raises(ValueError, match="amp"):
        NVSModule(m, amp="int8")


def test_module_amp_auto_records_its_check_and_keeps_fp32_when_the_check_fails():
    av, T, fovy = _inputs()
    module = NVSModule(_model(), num_steps=2, amp="auto")
    out = module(_td(av, T, fovy))[keys.IH_IMAGE]
    assert out.shape == (2, 3, 24, 20) and module.amp_check is not None
    if module.amp_check["candidate"] is None:  # no fast low precision on this device: fp32
        assert module.amp_dtype is None
    else:
        assert (module.amp_dtype is not None) == (module.amp_check["psnr_vs_fp32"] >= 35.0)
    strict = NVSModule(_model(), num_steps=2, amp="auto", amp_tolerance_db=math.inf)
    strict(_td(av, T, fovy))
    assert strict.amp_dtype is None  # nothing matches fp32 "within infinity dB" unless identical
    fixed = NVSModule(_model(), num_steps=2, amp="bf16", guidance_scale=2.0, guidance_steps=1)
    assert fixed.amp_dtype == torch.bfloat16 and fixed(_td(av, T, fovy))[keys.IH_IMAGE].dtype == torch.uint8


def test_bench_runs_and_writes_its_json_with_the_baseline_first(tmp_path, capsys):
    save_nvs(tmp_path / "nvs", _model())
    out = tmp_path / "speed.json"
    result = _bench().main(["--model", str(tmp_path / "nvs"), "--settings", "ddim1,dpm4,ddim10_cfg_first20%",
                            "--batch-sizes", "1,2", "--repeats", "1", "--out", str(out)])
    saved = json.loads(out.read_text())
    names = [r["name"] for r in saved["rows"]]
    assert names[0] == "ddim50_cfg" and set(names) == {"ddim50_cfg", "ddim1", "dpm4", "ddim10_cfg_first20%"}
    assert saved["rows"][0]["speedup"] == {"1": 1.0, "2": 1.0}
    calls = {r["name"]: r["unet_calls"] for r in saved["rows"]}
    assert calls == {"ddim50_cfg": 100, "ddim1": 1, "dpm4": 4, "ddim10_cfg_first20%": 12}
    assert all(r["timing"]["2"]["fps"] > 0 for r in saved["rows"]) and saved["memory"]
    assert "| ddim1 |" in capsys.readouterr().out and result["rows"][0]["name"] == "ddim50_cfg"
