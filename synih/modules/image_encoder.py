"""The image encoder behind NVS's cross-attention token: a CLIP vision tower with ZeroNVS's input path.

ZeroNVS (via zero123's ``FrozenCLIPImageEmbedder``) resizes the [-1, 1] condition image to the
CLIP resolution (bicubic, align_corners=True, no antialias), maps it to [0, 1], normalizes with
CLIP's mean/std and takes the projected image embedding (``encode_image``: ln_post of the class
token @ proj). transformers' ``CLIPVisionModelWithProjection`` computes the same thing, so one class
serves both the paper-size ViT-L/14 (filled from a ZeroNVS checkpoint) and tiny CPU configs.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection

# OpenAI CLIP's preprocessing statistics (the values zero123 hard-codes).
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


class CLIPImageEncoder(nn.Module):
    """[B, 3, H, W] in [-1, 1] -> [B, embed_dim] projected CLIP image embedding.

    Any H, W: the input is resized to the tower's ``image_size`` first.
    """

    def __init__(
        self,
        *,
        image_size: int = 224,
        patch_size: int = 14,
        width: int = 1024,
        layers: int = 24,
        heads: int = 16,
        mlp_dim: int = 4096,
        embed_dim: int = 768,
    ):
        super().__init__()
        if image_size % patch_size:
            raise ValueError(f"CLIPImageEncoder: image_size {image_size} is not a multiple of patch_size {patch_size}")
        if width % heads:
            raise ValueError(f"CLIPImageEncoder: width {width} is not a multiple of heads {heads}")
        config = CLIPVisionConfig(
            hidden_size=width,
            intermediate_size=mlp_dim,
            num_hidden_layers=layers,
            num_attention_heads=heads,
            image_size=image_size,
            patch_size=patch_size,
            projection_dim=embed_dim,
            hidden_act="quick_gelu",  # OpenAI CLIP's activation
            layer_norm_eps=1e-5,  # torch LayerNorm default, as in OpenAI CLIP
        )
        self.clip = CLIPVisionModelWithProjection(config)
        self.image_size = image_size
        self.embed_dim = embed_dim
        self.register_buffer("mean", torch.tensor(CLIP_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(CLIP_STD).view(1, 3, 1, 1), persistent=False)

    def preprocess(self, x: torch.Tensor) -> torch.Tensor:
        """[-1, 1] images -> CLIP-normalized [B, 3, image_size, image_size] (zero123's order of ops)."""
        if x.shape[-2:] != (self.image_size, self.image_size):
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bicubic", align_corners=True)
        x = (x + 1.0) / 2.0
        return (x - self.mean.to(x.dtype)) / self.std.to(x.dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.clip(pixel_values=self.preprocess(x)).image_embeds
