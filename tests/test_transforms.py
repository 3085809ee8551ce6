"""The contract every transform of synih.transforms keeps: TorchRL's env-spec check passes with it
on a serial env and on a ParallelEnv, alone and composed as the pipeline composes them."""

from __future__ import annotations

import functools

import pytest
import torch
from conftest import TINY_NVS, VIEW_CAMERAS
from torchrl.envs import ParallelEnv, TransformedEnv
from torchrl.envs.transforms import Compose
from torchrl.envs.utils import check_env_specs

from synih import keys
from synih.envs import EnvConfig, make_env
from synih.modules.nvs import NVSConfig, NVSModel, NVSModule
from synih.transforms import PerturbPose, SynthesizeInHand

TINY = TINY_NVS
ENV = EnvConfig(env_name="Lift", image_size=24, render_cameras=VIEW_CAMERAS["av"], horizon=20, seed=0)


def synthesize() -> SynthesizeInHand:
    torch.manual_seed(0)
    return SynthesizeInHand(NVSModule(NVSModel(NVSConfig(**TINY)), seed=0))


TRANSFORMS = {
    "synthesize": synthesize,
    "perturb_pose": lambda: PerturbPose(2.0, 5.0, seed=0),
    "perturb_then_synthesize": lambda: Compose(PerturbPose(2.0, 5.0, seed=0), synthesize()),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", TRANSFORMS)
@pytest.mark.parametrize("batched", [False, True], ids=["serial", "parallel"])
def test_transform_passes_the_env_spec_check(name, batched):
    base = ParallelEnv(2, functools.partial(make_env, ENV), mp_start_method="spawn") if batched else make_env(ENV)
    env = TransformedEnv(base, TRANSFORMS[name]())
    try:
        check_env_specs(env, seed=0)
        td = env.reset()
        lead = (2,) if batched else ()
        if "synthesize" in name:
            assert td[keys.IH_IMAGE].shape == (*lead, 3, 24, 24) and td[keys.IH_IMAGE].dtype == torch.uint8
            assert keys.IH_IMAGE in env.observation_spec.keys(True, True)
        assert td[keys.T_AV_IH].shape == (*lead, 4, 4)
    finally:
        env.close()
