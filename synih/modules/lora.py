"""LoRA fine-tuning of the NVS denoiser through PEFT: attach, freeze the rest, save / load adapters.

ZeroNVS/VISTA-style: low-rank adapters on the UNet's attention projections only (``to_q``,
``to_k``, ``to_v``, ``to_out.0`` of both self- and cross-attention); the VAE (which has the same
projection names), the image encoder and the base UNet stay frozen; ``cc_projection`` optionally
trains. Adapters are saved as safetensors + a JSON of their LoRA settings (no pickles).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from peft import LoraConfig, get_peft_model_state_dict, set_peft_model_state_dict
from safetensors.torch import load_file, save_file
from torch import nn

from synih.files import atomic_path, write_json

TARGET_MODULES = ("to_q", "to_k", "to_v", "to_out.0")
ADAPTER_FILE, ADAPTER_CONFIG = "lora.safetensors", "lora.json"


def attach_lora(
    unet: nn.Module,
    rank: int = 128,
    alpha: float = 256,
    dropout: float = 0.1,
    target_modules: tuple[str, ...] = TARGET_MODULES,
) -> LoraConfig:
    """Freeze ``unet`` and add one PEFT LoRA adapter (B initialized to zero: no change at step 0).

    Only the adapter matrices are trainable afterwards. Returns the LoraConfig used.
    """
    if rank < 1 or alpha <= 0 or not 0.0 <= dropout < 1.0:
        raise ValueError(f"attach_lora: rank={rank} (>=1), alpha={alpha} (>0), dropout={dropout} ([0, 1)) out of range")
    if not target_modules:
        raise ValueError("attach_lora: target_modules is empty")
    config = LoraConfig(r=int(rank), lora_alpha=float(alpha), lora_dropout=float(dropout),
                        target_modules=list(target_modules), init_lora_weights=True)
    unet.requires_grad_(False)
    unet.add_adapter(config)  # diffusers' PeftAdapterMixin -> peft.inject_adapter_in_model
    for name, p in unet.named_parameters():
        p.requires_grad_("lora_" in name)
    return config


def prepare_lora_finetune(model: nn.Module, *, rank: int = 128, alpha: float = 256, dropout: float = 0.1,
                          target_modules: tuple[str, ...] = TARGET_MODULES,
                          train_cc_projection: bool = True) -> list[nn.Parameter]:
    """Freeze an NVSModel entirely, attach LoRA to its UNet, optionally unfreeze cc_projection.

    Returns the trainable parameters (for the optimizer; ZeroNVS gave cc_projection 10x the lr).
    """
    model.requires_grad_(False)
    attach_lora(model.unet, rank, alpha, dropout, target_modules)
    model.cc_projection.requires_grad_(train_cc_projection)
    return [p for p in model.parameters() if p.requires_grad]


def save_lora(directory: str | os.PathLike, unet: nn.Module) -> Path:
    """Write the UNet's adapter weights (safetensors) and LoRA settings (JSON) into ``directory``."""
    cfg = getattr(unet, "peft_config", {}).get("default")
    if cfg is None:
        raise ValueError("save_lora: the UNet has no LoRA adapter attached (call attach_lora first)")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in get_peft_model_state_dict(unet).items()}
    with atomic_path(directory / ADAPTER_FILE) as tmp:
        save_file(state, str(tmp))
    write_json(directory / ADAPTER_CONFIG, {
        "rank": cfg.r, "alpha": cfg.lora_alpha, "dropout": cfg.lora_dropout,
        "target_modules": sorted(cfg.target_modules),
    })
    return directory


def load_lora(directory: str | os.PathLike, unet: nn.Module) -> dict:
    """Attach an adapter with the saved settings to a (base) UNet and fill it; returns the settings."""
    directory = Path(directory)
    try:
        settings = json.loads((directory / ADAPTER_CONFIG).read_text())
        state = load_file(str(directory / ADAPTER_FILE))
    except (OSError, ValueError) as e:
        raise ValueError(f"load_lora {directory}: no readable {ADAPTER_CONFIG}/{ADAPTER_FILE} ({e})") from None
    attach_lora(unet, settings["rank"], settings["alpha"], settings["dropout"], tuple(settings["target_modules"]))
    result = set_peft_model_state_dict(unet, state)
    missing_lora = [k for k in getattr(result, "missing_keys", []) if "lora_" in k]
    if missing_lora or getattr(result, "unexpected_keys", []):
        raise ValueError(f"load_lora {directory}: {len(missing_lora)} adapter tensors missing "
                         f"(e.g. {missing_lora[:2]}), unexpected {list(result.unexpected_keys)[:2]}")
    return settings


def lora_parameter_count(unet: nn.Module) -> int:
    """Number of trainable adapter parameters in ``unet``."""
    return sum(p.numel() for n, p in unet.named_parameters() if "lora_" in n and p.requires_grad)

