"""Convert the original ZeroNVS Lightning checkpoint (``zeronvs.ckpt``) into our NVSModel parts.

Layout of ``ckpt["state_dict"]`` (tests/data/zeronvs_state_dict.json lists every name and shape):
  model.diffusion_model.*   ldm UNetModel           -> UNet2DConditionModel (diffusers' converter)
  model_ema.*               EMA UNet, dots removed   (preferred for inference)
  first_stage_model.*       ldm AutoencoderKL        -> diffusers AutoencoderKL (diffusers' converter)
  cond_stage_model.model.visual.*  OpenAI CLIP ViT   -> transformers CLIPVisionModelWithProjection
  cc_projection.{weight,bias}                        -> NVSModel.cc_projection
  schedule buffers, CLIP text leftovers, model_ema.decay/num_updates: ignored (rebuilt / unused).
The target model is duck-typed (``.unet``, ``.vae``, ``.image_encoder.clip``, ``.cc_projection``)
so this module does not import nvs.py.
"""

from __future__ import annotations

import functools
import logging
import os
import pickle
import re
import types
from dataclasses import dataclass, field

import torch
from diffusers.loaders.single_file_utils import convert_ldm_unet_checkpoint, convert_ldm_vae_checkpoint
from torch import nn

log = logging.getLogger(__name__)

UNET, EMA, VAE, CLIP, CLIP_ROOT, CC = (
    "model.diffusion_model.", "model_ema.", "first_stage_model.", "cond_stage_model.model.visual.",
    "cond_stage_model.model.", "cc_projection.",
)
SCHEDULE_BUFFERS = frozenset({
    "betas", "alphas_cumprod", "alphas_cumprod_prev", "sqrt_alphas_cumprod", "sqrt_one_minus_alphas_cumprod",
    "log_one_minus_alphas_cumprod", "sqrt_recip_alphas_cumprod", "sqrt_recipm1_alphas_cumprod",
    "posterior_variance", "posterior_log_variance_clipped", "posterior_mean_coef1", "posterior_mean_coef2",
    "logvar", "lvlb_weights",
})
EMA_BOOKKEEPING = frozenset({EMA + "decay", EMA + "num_updates"})


def ema_name(unet_key: str) -> str:
    """LitEma's flat name of ``model.diffusion_model.<name>``: 'model_ema.' + dots removed."""
    return EMA + unet_key[len("model."):].replace(".", "")


class _Inert:
    """Stands in for every object of a checkpoint that is not a tensor or a plain container
    (Lightning's callbacks, hyper-parameter containers, numpy scalars, ...): built from its pickled
    arguments and state without importing or calling anything the file names."""

    def __init__(self, *args, **kwargs):
        pass

    def __call__(self, *args, **kwargs):  # a placeholder of a function (``getattr(cls, name)(...)``)
        return _Inert()

    def __setstate__(self, state):
        pass

    def __setitem__(self, key, value):  # pickled dict subclasses
        pass

    def append(self, value):  # pickled list subclasses
        pass

    def extend(self, values):
        pass


# The globals a state dict of tensors needs; every other global becomes an _Inert placeholder.
_TENSOR_GLOBALS = {
    ("torch._utils", "_rebuild_tensor_v2"), ("torch._utils", "_rebuild_parameter"),
    ("torch._utils", "_rebuild_parameter_with_state"), ("collections", "OrderedDict"),
    ("torch", "Size"), ("torch", "device"),
}


class _InertUnpickler(pickle.Unpickler):
    """An unpickler that runs no code from the file: tensor rebuilds and ``OrderedDict`` resolve to
    torch's own functions, dtypes to torch's dtypes, anything else to an inert placeholder class."""

    def find_class(self, module: str, name: str):
        if (module, name) in _TENSOR_GLOBALS or (module == "torch" and isinstance(getattr(torch, name, None), torch.dtype)):
            return super().find_class(module, name)
        return type(name, (_Inert,), {"__module__": f"inert:{module}"})


_inert_pickle = types.SimpleNamespace(__name__="synih_inert_pickle", Unpickler=_InertUnpickler, load=pickle.load)


def read_zeronvs_state_dict(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """``torch.load(path)["state_dict"]`` of a ZeroNVS Lightning checkpoint; refuses other files.

    Runs no code from the file: Lightning pickles non-tensor objects, which torch's
    ``weights_only=True`` loader refuses, so the file is read with an unpickler that rebuilds
    tensors and plain containers and turns every other object into an inert placeholder (a
    pickle that calls a function gets a placeholder, never the function). mmap=True keeps the
    8.6 GB file out of RAM until tensors are copied.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"ZeroNVS checkpoint {path}: no such file")
    load = functools.partial(torch.load, path, map_location="cpu", weights_only=False, pickle_module=_inert_pickle)
    try:
        ckpt = load(mmap=True)
    except Exception as e:  # not a torch zip file: retry without mmap (legacy format) for a clear error
        try:
            ckpt = load()
        except Exception:
            raise ValueError(f"ZeroNVS checkpoint {path}: not a PyTorch checkpoint ({type(e).__name__}: {e})") from None
    state = ckpt.get("state_dict") if isinstance(ckpt, dict) else None
    if not isinstance(state, dict):
        raise ValueError(f"ZeroNVS checkpoint {path}: no 'state_dict' dict (not a Lightning checkpoint)")
    lacking = [p for p in (UNET, VAE, CLIP, CC) if not any(k.startswith(p) for k in state)]
    if lacking:
        raise ValueError(f"ZeroNVS checkpoint {path}: not the ZeroNVS layout (no tensors under {lacking})")
    return state


@dataclass
class LoadReport:
    """What the conversion did, per part: tensors missing from the file, tensors the model does not
    have (unexpected), shape mismatches, file tensors nobody consumed, and those ignored on purpose."""

    missing: dict[str, list[str]] = field(default_factory=dict)
    unexpected: dict[str, list[str]] = field(default_factory=dict)
    mismatched: dict[str, list[str]] = field(default_factory=dict)
    unused: list[str] = field(default_factory=list)
    ignored: list[str] = field(default_factory=list)
    used_ema: bool = False

    @property
    def ok(self) -> bool:
        return not (any(self.missing.values()) or any(self.unexpected.values()) or any(self.mismatched.values())
                    or self.unused)

    def summary(self, limit: int = 3) -> str:
        parts = []
        for label, d in (("missing", self.missing), ("unexpected", self.unexpected), ("shape mismatch", self.mismatched)):
            for part, names in d.items():
                if names:
                    parts.append(f"{part}: {len(names)} {label} (e.g. {', '.join(names[:limit])})")
        if self.unused:
            parts.append(f"{len(self.unused)} file tensors unused (e.g. {', '.join(self.unused[:limit])})")
        head = f"{'EMA' if self.used_ema else 'non-EMA'} UNet; {len(self.ignored)} tensors ignored"
        return head + ("; " + "; ".join(parts) if parts else "; all parts complete")


def convert_unet(state: dict, unet_config: dict, use_ema: bool = True) -> tuple[dict, bool, list[str]]:
    """ldm UNet tensors -> diffusers names. Returns (converted, used_ema, file keys taken)."""
    keys = [k for k in state if k.startswith(UNET)]
    has_ema = bool(keys) and all(ema_name(k) in state for k in keys)
    if use_ema and not has_ema:
        log.warning("ZeroNVS checkpoint has no complete model_ema copy: using the non-EMA UNet weights")
    take_ema = use_ema and has_ema
    src = {k: state[ema_name(k)] if take_ema else state[k] for k in keys}
    # We pick EMA vs not ourselves, so the converter's >100-key EMA heuristic never decides.
    converted = convert_ldm_unet_checkpoint(src, dict(unet_config), extract_ema=False)
    taken = [ema_name(k) for k in keys] if take_ema else keys
    return converted, take_ema, taken


def convert_vae(state: dict, vae_config: dict) -> tuple[dict, list[str]]:
    """ldm first_stage_model tensors -> diffusers AutoencoderKL names."""
    keys = [k for k in state if k.startswith(VAE)]
    return convert_ldm_vae_checkpoint({k: state[k] for k in keys}, dict(vae_config)), keys


_CLIP_BLOCK = {
    "attn.out_proj": "self_attn.out_proj", "ln_1": "layer_norm1", "ln_2": "layer_norm2",
    "mlp.c_fc": "mlp.fc1", "mlp.c_proj": "mlp.fc2",
}
_CLIP_TOP = {
    "conv1.weight": "vision_model.embeddings.patch_embedding.weight",
    "class_embedding": "vision_model.embeddings.class_embedding",
    "positional_embedding": "vision_model.embeddings.position_embedding.weight",
    "ln_pre.weight": "vision_model.pre_layrnorm.weight", "ln_pre.bias": "vision_model.pre_layrnorm.bias",
    "ln_post.weight": "vision_model.post_layernorm.weight", "ln_post.bias": "vision_model.post_layernorm.bias",
}
_RESBLOCK = re.compile(r"transformer\.resblocks\.(\d+)\.(.+)$")


def convert_clip_visual(state: dict) -> tuple[dict, list[str]]:
    """OpenAI CLIP ``visual.*`` -> transformers CLIPVisionModelWithProjection names.

    in_proj (q, k, v packed along dim 0) is split in three; ``proj`` [width, out] becomes
    ``visual_projection.weight`` = proj.T. Names we do not know are left out (reported unused).
    """
    out, taken = {}, []
    for key, value in state.items():
        if not key.startswith(CLIP):
            continue
        name = key[len(CLIP):]
        m = _RESBLOCK.match(name)
        if name in _CLIP_TOP:
            out[_CLIP_TOP[name]] = value
        elif name == "proj":
            out["visual_projection.weight"] = value.t()
        elif m:
            i, rest = m.groups()
            prefix = f"vision_model.encoder.layers.{i}."
            if rest in ("attn.in_proj_weight", "attn.in_proj_bias"):
                kind = rest.rsplit("_", 1)[1]  # weight | bias
                for part, chunk in zip(("q", "k", "v"), value.chunk(3, dim=0)):
                    out[f"{prefix}self_attn.{part}_proj.{kind}"] = chunk
            else:
                base, _, leaf = rest.rpartition(".")
                if base not in _CLIP_BLOCK:
                    continue
                out[f"{prefix}{_CLIP_BLOCK[base]}.{leaf}"] = value
        else:
            continue
        taken.append(key)
    return out, taken


def _load_part(module: nn.Module, converted: dict, part: str, report: LoadReport) -> None:
    """Copy ``converted`` into ``module``, recording missing / unexpected / mis-shaped names."""
    own = module.state_dict()
    report.missing[part] = sorted(set(own) - set(converted))
    report.unexpected[part] = sorted(set(converted) - set(own))
    report.mismatched[part] = sorted(
        f"{k} {tuple(converted[k].shape)} vs {tuple(own[k].shape)}"
        for k in set(own) & set(converted) if tuple(own[k].shape) != tuple(converted[k].shape)
    )
    ok = {k: v for k, v in converted.items() if k in own and tuple(v.shape) == tuple(own[k].shape)}
    module.load_state_dict(ok, strict=False)


def load_zeronvs_into(model: nn.Module, state: dict, *, use_ema: bool = True, strict: bool = True,
                      source: str = "state_dict") -> LoadReport:
    """Fill ``model`` (an NVSModel in the ZeroNVS latent layout) from a ZeroNVS state dict.

    ``strict``: any missing / unexpected / mis-shaped / unconsumed tensor raises a one-line
    ValueError naming the first few; otherwise they are logged. Returns the LoadReport.
    """
    if getattr(model, "vae", None) is None:
        raise ValueError(f"ZeroNVS checkpoint {source}: the target NVS config is pixel-space; ZeroNVS needs latent='vae'")
    report = LoadReport()
    unet_sd, report.used_ema, taken_unet = convert_unet(state, model.unet.config, use_ema)
    vae_sd, taken_vae = convert_vae(state, model.vae.config)
    clip_sd, taken_clip = convert_clip_visual(state)
    cc_sd = {k[len(CC):]: v for k, v in state.items() if k.startswith(CC)}
    _load_part(model.unet, unet_sd, "unet", report)
    _load_part(model.vae, vae_sd, "vae", report)
    _load_part(model.image_encoder.clip, clip_sd, "clip", report)
    _load_part(model.cc_projection, cc_sd, "cc_projection", report)

    taken = set(taken_unet) | set(taken_vae) | set(taken_clip) | {CC + k for k in cc_sd}
    for k in state:
        if k in taken:
            continue
        if (k in SCHEDULE_BUFFERS or k in EMA_BOOKKEEPING or k.startswith(UNET) or k.startswith(EMA)
                or (k.startswith(CLIP_ROOT) and not k.startswith(CLIP))):
            report.ignored.append(k)  # rebuilt schedule, EMA bookkeeping, the other UNet copy, CLIP text tower
        else:
            report.unused.append(k)
    if not report.ok and strict:
        raise ValueError(f"ZeroNVS checkpoint {source}: {report.summary()}")
    (log.info if report.ok else log.warning)("ZeroNVS checkpoint %s: %s", source, report.summary())
    return report
