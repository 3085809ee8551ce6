"""The in-hand synthesis transform: the NVS module run on environment observations.

``SynthesizeInHand`` is TorchRL's ``ModuleTransform`` around an ``NVSModule``: on every step and
reset it reads the agent-view image, T_AV->IH and the AV fovy and writes the synthesized in-hand
image under keys.IH_IMAGE (the key the policy reads), declared in the observation spec as uint8
[*batch, 3, H, W]. A batched env's observations go through the model as one batch; no_grad.
"""

from __future__ import annotations

import time

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite
from torchrl.envs.transforms import ModuleTransform

from synih.modules.nvs import NVSModule


class SynthesizeInHand(ModuleTransform):
    """Write NVS(AV image, T_AV->IH, fovy) to the module's out key on step and reset.

    device: where the NVS model runs (observations are moved there and results moved back).
    """

    def __init__(self, nvs: NVSModule, device: torch.device | str | None = None):
        if not isinstance(nvs, NVSModule):
            raise TypeError(f"SynthesizeInHand: expected an NVSModule, got {type(nvs).__name__}")
        if device is not None:
            nvs.model.to(device)
        super().__init__(module=nvs, no_grad=True, observation_spec_transform=self._add_spec)
        self.frames, self.seconds = 0, 0.0  # synthesized frames and wall time spent on them

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        t0 = time.perf_counter()
        out = super()._call(next_tensordict)
        self.seconds += time.perf_counter() - t0
        self.frames += max(next_tensordict.numel(), 1)
        return out

    def _add_spec(self, observation_spec: Composite) -> Composite:
        av_key, pose_key, fov_key = self.module.in_keys
        for key in (av_key, pose_key, fov_key):
            if key not in observation_spec.keys(True, True):
                raise KeyError(f"SynthesizeInHand: the env's observation spec has no {key} (needed by the NVS model)")
        av = observation_spec[av_key]
        h, w = self.module.out_hw or tuple(av.shape[-2:])
        observation_spec[self.module.out_keys[0]] = Bounded(
            low=0, high=255, shape=(*av.shape[:-3], 3, h, w), dtype=torch.uint8, device=av.device
        )
        return observation_spec

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    @property
    def ms_per_frame(self) -> float:
        """Mean synthesis latency so far (model + transfers), per frame of the batch."""
        return 1000.0 * self.seconds / max(self.frames, 1)
