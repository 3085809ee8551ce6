"""NVS model: shapes (small, and paper size on the meta device), ZeroNVS checkpoint conversion on a
tiny file in the exact Lightning layout, LoRA attachment, training signal, guidance, input checks,
the TensorDictModule and our own save/load."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from peft.tuners.tuners_utils import BaseTunerLayer
from tensordict import TensorDict
from torch import nn
from zeronvs_fixture import tiny_config, tiny_zeronvs_state_dict, write_tiny_zeronvs_checkpoint

from synih import keys
from synih.modules.lora import TARGET_MODULES, attach_lora, load_lora, prepare_lora_finetune, save_lora
from synih.modules.nvs import NVSConfig, NVSModel, NVSModule, load_nvs, load_zeronvs, save_nvs
from synih.modules.zeronvs_loader import ema_name, load_zeronvs_into, read_zeronvs_state_dict

torch.set_num_threads(1)


def _batch(b=2, hw=(40, 48), seed=0):
    g = torch.Generator().manual_seed(seed)
    av = torch.randint(0, 256, (b, 3, *hw), generator=g, dtype=torch.uint8)
    ih = torch.randint(0, 256, (b, 3, *hw), generator=g, dtype=torch.uint8)
    T = torch.eye(4).repeat(b, 1, 1)
    T[:, :3, 3] = torch.randn(b, 3, generator=g) * 0.3
    fovy = torch.full((b, 1), math.radians(45.0))
    return av, ih, T, fovy


def _tiny(**overrides) -> NVSModel:
    torch.manual_seed(0)
    return NVSModel(NVSConfig(**{**tiny_config().to_dict(), **overrides}))


# --------------------------------------------------------------------------------------- shapes
@pytest.mark.parametrize("latent", ["vae", "pixel"])
def test_small_forward_shapes(latent):
    model = _tiny(latent=latent).eval()
    av, _, T, fovy = _batch()
    cond = model.encode_condition(av, T, fovy)
    c, s = (4, 16) if latent == "vae" else (3, 32)
    assert cond.token.shape == (2, 1, 32) and cond.concat.shape == (2, c, s, s)
    out = model.denoise(torch.randn(2, c, s, s), torch.tensor([10, 900]), cond)
    assert out.shape == (2, c, s, s)
    img = model.sample(av, T, fovy, num_steps=2, guidance_scale=2.0, generator=torch.Generator().manual_seed(0))
    assert img.dtype == torch.uint8 and img.shape == av.shape
    assert model.sample(av, T, fovy, num_steps=2, sampler="dpm", out_hw=(24, 20)).shape == (2, 3, 24, 20)


def _nan_pose(T, fovy):
    T = T.clone()
    T[1, 0, 3] = float("nan")
    return T, fovy


BAD_POSES = [  # (edit of T_av_ih / fovy, the message)
    (_nan_pose, "T_av_ih: row 1 has NaN/inf entries"),
    (lambda T, f: (T, torch.full_like(f, float("inf"))), "fovy: inf: expected a vertical field of view in radians"),
    (lambda T, f: (T, torch.full_like(f, 45.0)), "fovy: 45.0: expected a vertical field of view in radians, in (0, pi)"
     " (degrees?"),
    (lambda T, f: (T, torch.zeros_like(f)), "fovy: 0.0: expected"),
    (lambda T, f: (T[:, :3], f), "T_av_ih: expected float [2, 4, 4]"),
]


@pytest.mark.parametrize("edit,message", BAD_POSES, ids=["nan_pose", "inf_fovy", "fovy_degrees", "zero_fovy", "shape"])
def test_bad_pose_or_fovy_is_refused_before_synthesis(edit, message):
    """NaN/inf would otherwise pass the pose encoding as finite numbers and give a plausible image."""
    model = _tiny().eval()
    av, _, T, fovy = _batch()
    T, fovy = edit(T, fovy)
    with pytest.raises(ValueError) as e:
        model.encode_condition(av, T, fovy)
    assert str(e.value).startswith(message) and "\n" not in str(e.value)


def test_module_noise_per_frame_does_not_depend_on_the_batch_or_the_calls_before():
    """Each frame's sampling noise is seeded by the frame itself: alone, batched with others, or
    after other calls, a frame gets the same synthesis; another seed or another frame differ."""
    from tensordict import TensorDict

    from synih.modules.nvs import NVSModule

    av, _, T, fovy = _batch(3)

    def run(module, idx):
        td = TensorDict({keys.AV_IMAGE: av[idx], keys.T_AV_IH: T[idx], keys.fovy_key(keys.AGENTVIEW): fovy[idx]},
                        batch_size=[len(idx)])
        return module(td).get(keys.IH_IMAGE)

    module = NVSModule(_tiny(), num_steps=2, guidance_scale=1.0, eta=1.0)
    together = run(module, [0, 1, 2])
    alone = torch.cat([run(module, [i]) for i in (2, 1, 0)][::-1])
    assert torch.equal(together, alone)
    assert not torch.equal(together[0], together[1])
    other_seed = run(NVSModule(_tiny(), num_steps=2, guidance_scale=1.0, eta=1.0, seed=1), [0, 1, 2])
    assert not torch.equal(other_seed, together)
    stream = NVSModule(_tiny(), num_steps=2, guidance_scale=1.0, eta=1.0, per_frame_noise=False)
    first, second = run(stream, [0]), run(stream, [0])
    assert not torch.equal(first, second)  # one noise stream: the call order matters


def test_module_synthesis_under_bf16_is_the_same_in_every_batch():
    """Batched bf16 kernels round differently at each batch size; a frame is sampled alone, so
    eight frames together equal the same frames two at a time and one at a time, bit for bit."""
    from tensordict import TensorDict

    from synih.modules.nvs import NVSModule

    torch.manual_seed(1)
    av, _, T, fovy = _batch(8)
    module = NVSModule(_tiny(), num_steps=2, amp="bf16")
    td = TensorDict({keys.AV_IMAGE: av, keys.T_AV_IH: T, keys.fovy_key(keys.AGENTVIEW): fovy}, batch_size=[8])
    together = module(td.clone()).get(keys.IH_IMAGE)
    pairs = torch.cat([module(td[i : i + 2].clone()).get(keys.IH_IMAGE) for i in range(0, 8, 2)])
    alone = torch.cat([module(td[i : i + 1].clone()).get(keys.IH_IMAGE) for i in range(8)])
    assert torch.equal(together, alone) and torch.equal(pairs, alone)


def test_paper_size_forward_on_meta_device():
    """zeronvs preset: the tensor counts of the released checkpoint and the 256 px / 32x32x4 shapes."""
    with torch.device("meta"):
        model = NVSModel(NVSConfig.preset("zeronvs"))
        count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
        # Element counts listed in tests/data/zeronvs_state_dict.json for the released file.
        assert count(model.unet) == 859_532_484
        assert count(model.vae) == 83_653_863
        assert count(model.image_encoder) == 303_966_208
        assert count(model.cc_projection) == 605_184
        av = torch.empty(2, 3, 180, 320, dtype=torch.uint8)
        cond = model.encode_condition(av, torch.empty(2, 4, 4), torch.empty(2))
        assert cond.token.shape == (2, 1, 768) and cond.concat.shape == (2, 4, 32, 32)
        out = model.predict(torch.empty(2, 4, 32, 32), torch.tensor(500), cond, guidance_scale=3.0)
        assert out.shape == (2, 4, 32, 32)
        assert model.decode_latent(out).shape == (2, 3, 256, 256)


# ------------------------------------------------------------------------------ ZeroNVS loader
def _openai_clip_visual(sd: dict, x: torch.Tensor, heads: int) -> torch.Tensor:
    """OpenAI CLIP VisionTransformer.forward straight from the raw checkpoint tensors."""
    p = "cond_stage_model.model.visual."
    w = sd[p + "conv1.weight"]
    width = w.shape[0]
    x = F.conv2d(x, w, stride=w.shape[-1]).flatten(2).transpose(1, 2)
    x = torch.cat([sd[p + "class_embedding"].expand(x.shape[0], 1, -1), x], 1) + sd[p + "positional_embedding"]
    ln = lambda h, n: F.layer_norm(h, (width,), sd[p + n + ".weight"], sd[p + n + ".bias"])  # noqa: E731
    x = ln(x, "ln_pre")
    i = 0
    while f"{p}transformer.resblocks.{i}.ln_1.weight" in sd:
        b = f"transformer.resblocks.{i}."
        mha = nn.MultiheadAttention(width, heads, batch_first=True)
        mha.load_state_dict({k: sd[p + b + "attn." + k] for k in
                             ("in_proj_weight", "in_proj_bias", "out_proj.weight", "out_proj.bias")})
        h = ln(x, b + "ln_1")
        x = x + mha(h, h, h, need_weights=False)[0]
        h = F.linear(ln(x, b + "ln_2"), sd[p + b + "mlp.c_fc.weight"], sd[p + b + "mlp.c_fc.bias"])
        x = x + F.linear(h * torch.sigmoid(1.702 * h), sd[p + b + "mlp.c_proj.weight"], sd[p + b + "mlp.c_proj.bias"])
        i += 1
    return ln(x[:, 0], "ln_post") @ sd[p + "proj"]


def test_loader_fills_every_part_and_matches_raw_tensors(tmp_path):
    path = tmp_path / "zeronvs.ckpt"
    sd = write_tiny_zeronvs_checkpoint(path)
    module = load_zeronvs(path, tiny_config())
    model = module.model
    assert isinstance(module, NVSModule) and not model.training
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        # UNet conv_in: the EMA copy (dot-free names), not the raw UNet weights.
        x = torch.randn(2, 8, 16, 16, generator=g)
        key = "model.diffusion_model.input_blocks.0.0."
        ref = F.conv2d(x, sd[ema_name(key + "weight")], sd[ema_name(key + "bias")], padding=1)
        torch.testing.assert_close(model.unet.conv_in(x), ref)
        assert not torch.allclose(ref, F.conv2d(x, sd[key + "weight"], sd[key + "bias"], padding=1))
        # A cross-attention key projection deep in the UNet (input_blocks.3 = level 1's attention).
        ctx = torch.randn(2, 1, 32, generator=g)
        raw = sd[ema_name("model.diffusion_model.input_blocks.3.1.transformer_blocks.0.attn2.to_k.weight")]
        torch.testing.assert_close(model.unet.down_blocks[1].attentions[0].transformer_blocks[0].attn2.to_k(ctx),
                                   F.linear(ctx, raw))
        # VAE: encoder conv_in and the 1x1 conv -> linear mid attention q.
        img = torch.randn(2, 3, 32, 32, generator=g)
        e = "first_stage_model.encoder."
        torch.testing.assert_close(model.vae.encoder.conv_in(img),
                                   F.conv2d(img, sd[e + "conv_in.weight"], sd[e + "conv_in.bias"], padding=1))
        # CLIP: the whole projected embedding against OpenAI's forward on the raw tensors.
        pre = model.image_encoder.preprocess(img.clamp(-1, 1))
        torch.testing.assert_close(model.image_encoder.clip(pixel_values=pre).image_embeds,
                                   _openai_clip_visual(sd, pre, heads=4), atol=1e-5, rtol=1e-4)
        # cc_projection.
        v = torch.randn(2, 32 + 19, generator=g)
        torch.testing.assert_close(model.cc_projection(v), F.linear(v, sd["cc_projection.weight"], sd["cc_projection.bias"]))
    # The module runs end to end.
    av, _, T, fovy = _batch(1, (32, 32))
    td = TensorDict({keys.AV_IMAGE: av, keys.T_AV_IH: T, keys.fovy_key(keys.AGENTVIEW): fovy}, batch_size=[1])
    module.sample_kwargs.update(num_steps=2)
    assert module(td).get(keys.IH_IMAGE).shape == (1, 3, 32, 32)


def test_loader_non_ema_and_report():
    sd = tiny_zeronvs_state_dict()
    model = _tiny()
    report = load_zeronvs_into(model, sd, use_ema=False)
    assert report.ok and not report.used_ema
    assert "model_ema.decay" in report.ignored and "cond_stage_model.model.token_embedding.weight" in report.ignored
    torch.testing.assert_close(model.unet.conv_in.weight, sd["model.diffusion_model.input_blocks.0.0.weight"])


class _Payload:
    """Pickles as a call of ``pathlib.Path.touch(marker)``: loading such a file must not run it."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import pathlib

        return pathlib.Path.touch, (pathlib.Path(self.marker),)


class _Callback:  # a Lightning-like object: a class of the training code, with state
    def __init__(self):
        self.best_model_score, self.dirpath = torch.tensor(0.5), "/somewhere"


def test_loader_runs_no_code_from_the_checkpoint(tmp_path):
    marker = tmp_path / "payload_ran"
    sd = tiny_zeronvs_state_dict()
    ckpt = tmp_path / "zeronvs.ckpt"
    torch.save({"state_dict": sd, "callbacks": {"ModelCheckpoint": _Callback()}, "payload": _Payload(marker),
                "hyper_parameters": {"lr": 1e-4}}, ckpt)
    state = read_zeronvs_state_dict(ckpt)
    assert not marker.exists()  # the pickled call was never made
    assert set(state) == set(sd)
    for name in ("model.diffusion_model.input_blocks.0.0.weight", "cc_projection.weight"):
        torch.testing.assert_close(state[name], sd[name])
    # A payload inside the state dict itself does not run either; the file is then not the layout.
    torch.save({"state_dict": {**sd, "evil": _Payload(marker)}}, ckpt)
    read_zeronvs_state_dict(ckpt)
    assert not marker.exists()


def test_loader_refuses_wrong_files(tmp_path):
    text = tmp_path / "notes.ckpt"
    text.write_text("hello")
    with pytest.raises(ValueError, match="not a PyTorch checkpoint"):
        read_zeronvs_state_dict(text)
    other = tmp_path / "other.ckpt"
    torch.save({"state_dict": {"encoder.weight": torch.zeros(2)}}, other)
    with pytest.raises(ValueError, match="not the ZeroNVS layout"):
        read_zeronvs_state_dict(other)
    torch.save({"model": {}}, other)
    with pytest.raises(ValueError, match="no 'state_dict'"):
        read_zeronvs_state_dict(other)
    with pytest.raises(FileNotFoundError):
        read_zeronvs_state_dict(tmp_path / "absent.ckpt")
    # Right layout, wrong contents: a missing tensor, a wrong shape, an unknown name.
    sd = tiny_zeronvs_state_dict()
    del sd["first_stage_model.decoder.conv_out.bias"]
    sd["cc_projection.weight"] = torch.zeros(32, 40)
    sd["cond_stage_model.model.visual.extra_thing"] = torch.zeros(1)
    with pytest.raises(ValueError) as err:
        load_zeronvs_into(_tiny(), sd, source="bad.ckpt")
    msg = str(err.value)
    assert "\n" not in msg and "bad.ckpt" in msg
    assert "vae: 1 missing (e.g. decoder.conv_out.bias)" in msg
    assert "cc_projection: 1 shape mismatch" in msg and "visual.extra_thing" in msg
    with pytest.raises(ValueError, match="pixel-space"):
        load_zeronvs_into(_tiny(latent="pixel"), tiny_zeronvs_state_dict())


# ----------------------------------------------------------------------------------------- LoRA
def _expected_lora_params(cfg: NVSConfig, r: int) -> int:
    """Adapters on q, k, v, out of attn1 (width c) and attn2 (keys/values from the token, width D):
    r * (in + out) per Linear. Transformers: L per attention level going down, L+1 going up, 1 mid."""
    c_ctx, per = cfg.embed_dim, lambda c: r * (8 * c + 2 * c + 2 * (c_ctx + c) + 2 * c)  # noqa: E731
    n = 0
    for c, attn in zip(cfg.unet_channels, cfg.unet_attention):
        if attn:
            n += (2 * cfg.unet_layers_per_block + 1) * per(c)
    return n + per(cfg.unet_channels[-1])


def test_lora_attaches_to_the_four_projections_only():
    model = _tiny()
    base_targets = {n for n, m in model.unet.named_modules()
                    if isinstance(m, nn.Linear) and n.endswith(tuple("." + t for t in TARGET_MODULES))}
    trainable = prepare_lora_finetune(model, rank=4, alpha=8, dropout=0.1, train_cc_projection=True)
    wrapped = {n: m for n, m in model.unet.named_modules() if isinstance(m, BaseTunerLayer)}
    assert set(wrapped) == base_targets and len(wrapped) == 7 * 8  # 2 down + 1 mid + 4 up blocks x 8 projections
    assert {n.split(".")[-1] if not n.endswith("to_out.0") else "to_out.0" for n in wrapped} == set(TARGET_MODULES)
    for m in wrapped.values():
        assert m.r["default"] == 4 and m.scaling["default"] == 2.0
        assert m.lora_A["default"].weight.shape[0] == 4
    n_lora = sum(p.numel() for n, p in model.named_parameters() if p.requires_grad and "lora_" in n)
    assert n_lora == _expected_lora_params(model.config, 4)
    assert sum(p.numel() for p in trainable) == n_lora + 32 * (32 + 19) + 32  # + cc_projection
    assert not any(p.requires_grad for p in model.vae.parameters())
    assert not any(p.requires_grad for p in model.image_encoder.parameters())


def test_lora_zero_init_save_load_roundtrip(tmp_path):
    av, _, T, fovy = _batch()
    base = _tiny().eval()
    x, t = torch.randn(2, 4, 16, 16), torch.tensor([3, 700])
    with torch.no_grad():
        cond = base.encode_condition(av, T, fovy)
        before = base.denoise(x, t, cond)
    state = {k: v.clone() for k, v in base.unet.state_dict().items()}
    attach_lora(base.unet, rank=4, alpha=8, dropout=0.0)
    with torch.no_grad():
        torch.testing.assert_close(base.denoise(x, t, cond), before)  # B = 0 at init: same function
        for n, p in base.unet.named_parameters():
            if "lora_B" in n:
                p.normal_(0, 0.1)
        tuned = base.denoise(x, t, cond)
    assert not torch.allclose(tuned, before)
    save_lora(tmp_path / "lora", base.unet)
    fresh = _tiny().eval()
    fresh.unet.load_state_dict(state)
    settings = load_lora(tmp_path / "lora", fresh.unet)
    assert settings["rank"] == 4 and settings["alpha"] == 8
    with torch.no_grad():
        torch.testing.assert_close(fresh.denoise(x, t, cond), tuned)


# ------------------------------------------------------------------------- training, guidance
@pytest.mark.parametrize("prediction_type,gamma", [("v_prediction", None), ("epsilon", 5.0)])
def test_adam_steps_lower_the_loss_on_a_fixed_batch(prediction_type, gamma):
    zt = prediction_type != "epsilon"
    model = _tiny(latent="pixel", image_size=16, unet_channels=(32, 64), unet_attention=(False, True),
                  prediction_type=prediction_type, snr_gamma=gamma, zero_terminal_snr=zt,
                  timestep_spacing="trailing" if zt else "leading", train_image_encoder=True).train()
    av, ih, T, fovy = _batch(4, (24, 24))
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    losses = []
    for _ in range(6):
        loss = model.training_loss(av, ih, T, fovy, generator=torch.Generator().manual_seed(7))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.7 * losses[0], losses


def test_regression_objective_trains_and_samples_in_one_deterministic_pass():
    """nvs=regression: the L1 loss on the one-pass output falls on a fixed batch; sampling ignores
    noise, steps and guidance, and equals the UNet's output on a zero noisy latent at t = 0."""
    model = _tiny(latent="pixel", image_size=16, unet_channels=(32, 64), unet_attention=(False, True),
                  objective="regression", cond_drop_prob=0.0, zero_terminal_snr=False, prediction_type="epsilon",
                  train_image_encoder=True).train()
    av, ih, T, fovy = _batch(4, (24, 24))
    with torch.no_grad():
        target = model._to_model_images(ih, "ih")
        cond = model.encode_condition(av, T, fovy)
        expected = F.l1_loss(model.denoise(torch.zeros_like(target), torch.zeros(4, dtype=torch.long), cond), target)
    torch.testing.assert_close(model.training_loss(av, ih, T, fovy), expected)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    losses = []
    for _ in range(6):
        loss = model.training_loss(av, ih, T, fovy)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.8 * losses[0], losses
    model.eval()
    a = model.sample(av, T, fovy, generator=torch.Generator().manual_seed(1))
    b = model.sample(av, T, fovy, num_steps=50, guidance_scale=3.0, generator=torch.Generator().manual_seed(2))
    assert a.dtype == torch.uint8 and a.shape == (4, 3, 24, 24) and torch.equal(a, b)


@pytest.mark.parametrize("condition", ["pose_only", "image_only"])
def test_condition_ablations_remove_exactly_one_input(condition):
    """pose_only: the condition does not depend on the agent view (blanked); image_only: not on
    the pose (zeroed); each still depends on the other input."""
    model = _tiny(condition=condition).eval()
    torch.nn.init.normal_(model.cc_projection.weight)  # ZeroNVS's init ignores the pose until trained
    av, _, T, fovy = _batch(2)
    av2, _, T2, _ = _batch(2, seed=1)
    with torch.no_grad():
        base = model.encode_condition(av, T, fovy)
        other_image = model.encode_condition(av2, T, fovy)
        other_pose = model.encode_condition(av, T2, fovy)
    same, differs = (other_image, other_pose) if condition == "pose_only" else (other_pose, other_image)
    torch.testing.assert_close(same.token, base.token)
    torch.testing.assert_close(same.concat, base.concat)
    assert not torch.allclose(differs.token, base.token)


@pytest.mark.parametrize("setting,field,refused", [({"pose_embedding": True}, "pose", "pose_embedding"),
                                                   ({"pose_map": "plucker"}, "rays", "ray map")],
                         ids=["time_embedding", "plucker_map"])
def test_extra_pose_inputs_reach_the_unet_and_guidance_and_dropout_zero_them(setting, field, refused):
    """pose_embedding (the pose in every block's time embedding) and pose_map=plucker (the in-hand
    camera's rays as input channels): the pose changes the UNet output even through a zero-init
    cc_projection; the unconditional branch and the embedding dropout zero it; a condition
    without it is refused."""
    model = _tiny(**setting).eval()
    av, _, T, fovy = _batch(2)
    _, _, T2, _ = _batch(2, seed=1)
    x, t = torch.randn(2, 4, 16, 16), torch.tensor([100, 800])
    with torch.no_grad():
        cond, cond2 = model.encode_condition(av, T, fovy), model.encode_condition(av, T2, fovy)
        torch.testing.assert_close(cond.token, cond2.token)  # cc_projection ignores the pose at init
        assert not torch.allclose(model.denoise(x, t, cond), model.denoise(x, t, cond2))
        assert getattr(cond.unconditional(), field).abs().sum() == 0
        dropped = getattr(model.encode_condition(av, T, fovy, drop_embedding=torch.tensor([True, False])), field)
        assert dropped[0].abs().sum() == 0 and torch.equal(dropped[1], getattr(cond, field)[1])
        with pytest.raises(ValueError, match=refused):
            model.denoise(x, t, type(cond)(cond.token, cond.concat))


def test_plucker_map_is_six_learned_input_channels_absent_for_image_only():
    model = _tiny(pose_map="plucker").eval()
    assert model.unet.config.in_channels == 2 * model.config.latent_shape[0] + 6
    av, ih, T, fovy = _batch(2)
    with torch.no_grad():
        rays = model.encode_condition(av, T, fovy).rays
        assert rays.shape == (2, 6, 16, 16)
        with torch.autocast("cpu", dtype=torch.bfloat16):  # as the trainers run it
            torch.testing.assert_close(model.encode_condition(av, T, fovy).rays.float(), rays, atol=2e-2, rtol=1e-2)
        blind = _tiny(pose_map="plucker", condition="image_only").eval()
        assert blind.encode_condition(av, T, fovy).rays.abs().sum() == 0
    model.training_loss(av, ih, T, fovy, generator=torch.Generator().manual_seed(0)).backward()
    assert model.unet.conv_in.weight.grad[:, -6:].abs().sum() > 0  # the ray channels are learned
    with pytest.raises(ValueError, match="pose_map"):
        NVSConfig(pose_map="rays")


def _facing_batch(b=2, hw=(40, 48), seed=0):
    """_batch with the in-hand camera 0.5-0.8 m in front of the agent view, so the crop lands in frame."""
    av, ih, T, fovy = _batch(b, hw, seed)
    T[:, :3, 3] = T[:, :3, 3] * 0.2 + torch.tensor([0.0, 0.0, 0.6])
    return av, ih, T, fovy


def test_av_crop_is_more_learned_input_channels_dropped_with_c_concat():
    """av_crop: the agent view cropped around the gripper enters the UNet as c_lat more channels,
    changes its output, is learned, is zeroed with c_concat (dropout, the unconditional branch)
    and for pose_only / image_only; a condition without it is refused."""
    model = _tiny(av_crop=0.3).eval()
    c_lat = model.config.latent_shape[0]
    assert model.unet.config.in_channels == 3 * c_lat
    av, ih, T, fovy = _facing_batch(2)
    av2 = av.clone()
    av2[..., 20:, :] = 0  # the bottom half differs: the crop sees it, c_concat too
    x, t = torch.randn(2, 4, 16, 16), torch.tensor([100, 800])
    with torch.no_grad():
        cond = model.encode_condition(av, T, fovy)
        assert cond.crop.shape == cond.concat.shape and cond.crop.abs().sum() > 0
        shifted = model.encode_condition(av, T @ _shift(0.05), fovy)  # the gripper moved: the crop moved
        assert not torch.allclose(shifted.crop, cond.crop)
        torch.testing.assert_close(shifted.concat, cond.concat)
        swapped = type(cond)(cond.token, cond.concat, crop=model.encode_condition(av2, T, fovy).crop)
        assert not torch.allclose(model.denoise(x, t, cond), model.denoise(x, t, swapped))
        assert cond.unconditional().crop.abs().sum() == 0
        dropped = model.encode_condition(av, T, fovy, drop_concat=torch.tensor([True, False])).crop
        assert dropped[0].abs().sum() == 0 and torch.equal(dropped[1], cond.crop[1])
        for condition in ("pose_only", "image_only"):
            assert _tiny(av_crop=0.3, condition=condition).encode_condition(av, T, fovy).crop.abs().sum() == 0
        with pytest.raises(ValueError, match="agent-view crop"):
            model.denoise(x, t, type(cond)(cond.token, cond.concat))
    model.training_loss(av, ih, T, fovy, generator=torch.Generator().manual_seed(0)).backward()
    assert model.unet.conv_in.weight.grad[:, -c_lat:].abs().sum() > 0
    with pytest.raises(ValueError, match="av_crop=-0.1"):
        NVSConfig(av_crop=-0.1)


def test_a_model_of_a_finer_agent_view_reads_only_that_size():
    """av_source_size: the model reads (and trains on) agent views of that size and is refused one
    of another size (the policy's, by mistake) with a one-line error; bad sizes are refused."""
    av, ih, T, fovy = _facing_batch(2)
    fine = torch.nn.functional.interpolate(av.float(), size=(96, 96), mode="bicubic").clamp(0, 255).to(torch.uint8)
    model = _tiny(av_crop=0.3, av_source_size=fine.shape[-1]).eval()
    with torch.no_grad():
        cond = model.encode_condition(fine, T, fovy)
        assert cond.crop.abs().sum() > 0
        with pytest.raises(ValueError, match=rf"av_image is \({av.shape[-2]}, {av.shape[-1]}\).*{fine.shape[-1]}x{fine.shape[-1]}"):
            model.encode_condition(av, T, fovy)
    model.training_loss(fine, ih, T, fovy, generator=torch.Generator().manual_seed(0)).backward()
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="av_source_size"):
            NVSConfig(av_source_size=bad)


def test_a_model_of_the_reprojected_agent_view_reads_images_at_its_own_size():
    """av_warp: the condition image is the agent view already drawn in the in-hand camera at the
    model's size; the agent view itself (another size) is refused in one line, and so is a crop."""
    av, ih, T, fovy = _facing_batch(2)
    model = _tiny(av_warp=True).eval()
    size = model.config.image_size
    warp = torch.nn.functional.interpolate(av.float(), size=(size, size), mode="area").to(torch.uint8)
    with torch.no_grad():
        assert model.sample(warp, T, fovy, generator=torch.Generator().manual_seed(0)).shape[-2:] == (size, size)
        with pytest.raises(ValueError, match=rf"av_image is \({av.shape[-2]}, {av.shape[-1]}\).*av_warp"):
            model.encode_condition(av, T, fovy)
    model.training_loss(warp, ih, T, fovy, generator=torch.Generator().manual_seed(0)).backward()
    with pytest.raises(ValueError, match="av_warp with av_crop=0.3"):
        NVSConfig(av_warp=True, av_crop=0.3)


def _shift(dx: float) -> torch.Tensor:
    T = torch.eye(4)
    T[0, 3] = dx
    return T


def test_guidance_one_equals_conditional_and_uncond_branch_is_zeroed():
    model = _tiny().eval()
    av, _, T, fovy = _batch()
    x, t = torch.randn(2, 4, 16, 16), torch.tensor([100, 800])
    with torch.no_grad():
        cond = model.encode_condition(av, T, fovy)
        c = model.denoise(x, t, cond)
        u = model.denoise(x, t, type(cond)(torch.zeros_like(cond.token), torch.zeros_like(cond.concat)))
        torch.testing.assert_close(model.predict(x, t, cond, 1.0, skip_uncond_at_one=False), c, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(model.predict(x, t, cond, 3.0), u + 3.0 * (c - u), atol=1e-5, rtol=1e-5)
    assert not torch.allclose(c, u)


def test_condition_dropout_targets():
    av, _, T, fovy = _batch()
    drop = torch.tensor([True, False])
    for target in ("token", "image_embedding"):
        model = _tiny(drop_target=target).eval()
        with torch.no_grad():
            full = model.encode_condition(av, T, fovy)
            cond = model.encode_condition(av, T, fovy, drop_embedding=drop, drop_concat=~drop)
            pose = model.pose_encoding(T, fovy[:, 0])
            only_pose = model.cc_projection(torch.cat([torch.zeros(2, 32), pose], -1))[:, None]
        expected0 = torch.zeros_like(full.token[0]) if target == "token" else only_pose[0]
        torch.testing.assert_close(cond.token[0], expected0)
        torch.testing.assert_close(cond.token[1], full.token[1])
        assert cond.concat[1].abs().sum() == 0 and torch.equal(cond.concat[0], full.concat[0])


def test_pose_encoding_is_opengl_relative_pose():
    model = _tiny()
    T = torch.eye(4)[None].clone()
    T[0, 2, 3] = 0.7  # in-hand camera 0.7 m in front of the agent view (OpenCV +z = forward)
    enc = model.pose_encoding(T, torch.tensor([0.5]))
    assert enc.shape == (1, 19)
    assert enc[0, 11] == pytest.approx(5 * math.tanh(-1.0 / 10))  # OpenGL z points backward; /scale 0.7
    assert enc[0, [0, 5, 10, 15]].tolist() == [1.0, 1.0, 1.0, 1.0]
    assert enc[0, 16:].tolist() == pytest.approx([0.5, math.sin(0.5), math.cos(0.5)])


# ------------------------------------------------------------------------------- boundary checks
def test_wrong_inputs_give_clear_errors():
    model = _tiny().eval()
    av, ih, T, fovy = _batch()
    with pytest.raises(TypeError, match="av_image: expected a uint8"):
        model.sample(av.float(), T, fovy, num_steps=1)
    with pytest.raises(ValueError, match=r"av_image: expected uint8 \[B, 3, H, W\]"):
        model.sample(av[:, :1], T, fovy, num_steps=1)
    with pytest.raises(ValueError, match=r"T_av_ih: expected float \[2, 4, 4\]"):
        model.sample(av, T[:, :3], fovy, num_steps=1)
    with pytest.raises(ValueError, match="fovy: expected float"):
        model.sample(av, T, fovy[:1], num_steps=1)
    with pytest.raises(TypeError, match="ih_image"):
        model.training_loss(av, ih.float(), T, fovy)
    with pytest.raises(ValueError, match="denoise: x_t"):
        model.denoise(torch.randn(2, 4, 32, 32), 10, model.encode_condition(av, T, fovy))
    with pytest.raises(ValueError, match="sampler"):
        model.sample(av, T, fovy, sampler="euler")
    with pytest.raises(ValueError, match="zero_terminal_snr needs"):
        NVSConfig(prediction_type="epsilon", zero_terminal_snr=True)
    with pytest.raises(ValueError, match="image_size 60 must be a multiple of 8"):
        NVSConfig(image_size=60, latent="vae")


# --------------------------------------------------------------------------- TensorDictModule
def test_nvs_module_on_leading_dims_is_deterministic():
    model = _tiny(latent="pixel", image_size=16, unet_channels=(32, 64), unet_attention=(False, True))
    av, _, T, fovy = _batch(6, (28, 36))
    td = TensorDict({keys.AV_IMAGE: av.reshape(2, 3, 3, 28, 36), keys.T_AV_IH: T.reshape(2, 3, 4, 4),
                     keys.fovy_key(keys.AGENTVIEW): fovy.reshape(2, 3, 1)}, batch_size=[2, 3])
    module = NVSModule(model, num_steps=2, seed=3, out_hw=(20, 24))
    assert module.in_keys == [keys.AV_IMAGE, keys.T_AV_IH, keys.fovy_key(keys.AGENTVIEW)]
    assert module.out_keys == [keys.IH_IMAGE]
    out = module(td).get(keys.IH_IMAGE)
    assert out.shape == (2, 3, 3, 20, 24) and out.dtype == torch.uint8
    from synih.modules.nvs import frame_generators

    gens = frame_generators(3, av, T, fovy.reshape(6))
    # each frame sampled alone (batched kernels round differently at each batch size on some CPUs)
    # with the noise of its own seeded generator
    direct = torch.cat([model.sample(av[i : i + 1], T[i : i + 1], fovy[i : i + 1], num_steps=2, generator=[gens[i]],
                                     out_hw=(20, 24)) for i in range(6)])
    assert torch.equal(out.reshape(6, 3, 20, 24), direct)
    assert torch.equal(module(td.clone()).get(keys.IH_IMAGE), out)
    stream = NVSModule(model, num_steps=2, seed=3, out_hw=(20, 24), per_frame_noise=False)
    direct = model.sample(av, T, fovy, num_steps=2, generator=torch.Generator().manual_seed(3), out_hw=(20, 24))
    assert torch.equal(stream(td.clone()).get(keys.IH_IMAGE).reshape(6, 3, 20, 24), direct)
    stream.reset_seed(3)
    assert torch.equal(stream(td.clone()).get(keys.IH_IMAGE).reshape(6, 3, 20, 24), direct)
    with pytest.raises(KeyError, match="lacks"):
        module(TensorDict({keys.AV_IMAGE: av}, batch_size=[6]))


def test_save_load_nvs_roundtrip(tmp_path):
    model = _tiny(latent="pixel")
    with torch.no_grad():
        model.cc_projection.bias.fill_(0.25)
    save_nvs(tmp_path / "nvs", model)
    loaded = load_nvs(tmp_path / "nvs")
    assert loaded.config == model.config
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), k


# ------------------------------------------------------------------------------------ transform
def test_synthesize_in_hand_transform_writes_and_declares_the_in_hand_image():
    from torchrl.data import Bounded, Composite, Unbounded

    from synih.transforms import SynthesizeInHand

    model = _tiny(latent="pixel", image_size=16, unet_channels=(32, 64), unet_attention=(False, True))
    transform = SynthesizeInHand(NVSModule(model, num_steps=1, seed=0))
    av, _, T, fovy = _batch(2, (28, 36))
    fov_key = keys.fovy_key(keys.AGENTVIEW)
    spec = Composite({keys.AV_IMAGE: Bounded(0, 255, (2, 3, 28, 36), dtype=torch.uint8),
                      keys.T_AV_IH: Unbounded((2, 4, 4)), fov_key: Unbounded((2, 1))}, shape=(2,))
    out_spec = transform.transform_observation_spec(spec.clone())
    assert out_spec[keys.IH_IMAGE].shape == (2, 3, 28, 36) and out_spec[keys.IH_IMAGE].dtype == torch.uint8
    td = TensorDict({keys.AV_IMAGE: av, keys.T_AV_IH: T, fov_key: fovy}, batch_size=[2])
    stepped = transform(td.clone())
    assert out_spec.is_in(stepped.select(*out_spec.keys(True, True)))
    reset = transform._reset(td.clone(), td.clone())
    assert reset.get(keys.IH_IMAGE).shape == (2, 3, 28, 36)
    with pytest.raises(KeyError, match="no"):
        transform.transform_observation_spec(Composite({keys.AV_IMAGE: spec[keys.AV_IMAGE]}, shape=(2,)))


def test_loader_converts_the_full_paper_layout_on_meta_device():
    """Every tensor of a paper-size ZeroNVS state_dict (names/shapes generated from the ldm/CLIP
    structures) lands in the zeronvs preset with the right shape; nothing missing or left over."""
    from zeronvs_fixture import zeronvs_layout

    with torch.device("meta"):
        cfg = NVSConfig.preset("zeronvs")
        model = NVSModel(cfg)
        state = {k: torch.empty(shape) for k, shape in zeronvs_layout(cfg, text_width=768).items()}
    assert len(state) == 1938  # the tensor count of the released checkpoint
    report = load_zeronvs_into(model, state)
    assert report.ok and report.used_ema, report.summary()
    assert len(report.ignored) == 12 + 2 + 686 + 6  # schedule, EMA bookkeeping, raw UNet, CLIP text


def test_fixture_layout_equals_the_released_checkpoint_listing():
    """The generated paper-size layout equals tests/data/zeronvs_state_dict.json (if present)."""
    import json
    from pathlib import Path

    from zeronvs_fixture import zeronvs_layout

    candidates = [Path(__file__).parent / "data" / "zeronvs_state_dict.json",
                  Path(__file__).parents[2] / "shared" / "reference" / "zeronvs_state_dict.json"]
    path = next((p for p in candidates if p.is_file()), None)
    if path is None:
        pytest.skip("zeronvs_state_dict.json listing not available")
    listed = json.loads(path.read_text())["tensors"]
    ours = zeronvs_layout(NVSConfig.preset("zeronvs"), text_width=768)
    ours["cond_stage_model.model.token_embedding.weight"] = [49408, 768]
    assert {k: list(v) for k, v in listed.items()} == {k: list(v) for k, v in ours.items()}
