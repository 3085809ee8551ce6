"""Policies that tolerate synthesis: in-hand frames the synthesizer would give, for training.

At evaluation the dual-view policy of ``views=av_synih`` reads synthesized in-hand views, which it
never saw in training. With ``policy.train.synth_ih_prob=p`` it does: the task's synthesizer
renders every training frame once - the view it would give the policy at evaluation (same model,
sampler and output size) - cached beside the buffer under ``synth/<key>/<split>``, and each
training window's in-hand images are swapped for these with probability p (all ``obs_horizon``
frames of a window together, as in evaluation). This is an arm beyond the paper, reported apart
(``results.arm``).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import torch
from tensordict import TensorDict

from synih import keys
from synih.data.buffer import DemoBuffer
from synih.files import temp_name

NVS_IN_KEYS = (keys.AV_IMAGE, keys.T_AV_IH, keys.fovy_key(keys.AGENTVIEW))


@torch.no_grad()
def synthesized_in_hand(buffer: DemoBuffer, nvs_dir, sampler_kwargs: dict, key: str, split: str = "train",
                        batch_size: int = 32, device: str = "cpu") -> torch.Tensor:
    """uint8 [N, 3, H, W]: the synthesized in-hand view of every frame of ``split`` (memmap), at
    the buffer's in-hand image size. Built once per ``key`` (name it after the synthesizer and
    its sampler) and reused; written to a temporary folder and renamed, so a killed build leaves
    nothing half-written."""
    from synih.modules.nvs import NVSModule, load_nvs

    out = Path(buffer.path) / "synth" / key / split
    if not (out / "meta.json").exists():
        frames = buffer.frames(split)
        hw = tuple(frames.get(keys.IH_IMAGE).shape[-2:])
        # the buffer holds the model's condition image under keys.AV_IMAGE (nvs_buffer's frames)
        module = NVSModule(load_nvs(nvs_dir).to(device), **{**sampler_kwargs, "out_hw": hw}, in_keys=NVS_IN_KEYS)
        n, parts = frames.batch_size[0], []
        for i in range(0, n, batch_size):
            td = frames[i : i + batch_size].select(*NVS_IN_KEYS).apply(lambda x: x.as_subclass(torch.Tensor).to(device))
            parts.append(module(td).get(keys.IH_IMAGE).cpu())
        tmp = temp_name(out, suffix="")
        TensorDict({keys.IH_IMAGE: torch.cat(parts)}, batch_size=[n]).memmap_(tmp)
        out.parent.mkdir(parents=True, exist_ok=True)
        try:
            tmp.rename(out)
        except OSError:  # another job built it first: keep theirs
            shutil.rmtree(tmp, ignore_errors=True)
            if not (out / "meta.json").exists():
                raise
    return TensorDict.load_memmap(out).get(keys.IH_IMAGE).as_subclass(torch.Tensor)


__all__ = ["synthesized_in_hand"]
