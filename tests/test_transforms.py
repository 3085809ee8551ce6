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


def test_the_reprojection_reads_the_pose_a_calibration_error_perturbed():
    """Compose(PerturbPose, ReprojectAgentView): the agent view is drawn from the pose the
    synthesizer reads, so a hand-eye error moves the drawn scene (and none leaves it as it was);
    leading dims (batch, window) are kept."""
    import math

    from tensordict import TensorDict

    from synih.transforms import ReprojectAgentView

    gen = torch.Generator().manual_seed(0)
    frames = TensorDict({
        keys.AV_IMAGE: torch.randint(0, 256, (2, 1, 3, 16, 16), generator=gen, dtype=torch.uint8),
        keys.AV_DEPTH: torch.ones(2, 1, 1, 16, 16),
        keys.T_AV_IH: torch.eye(4).repeat(2, 1, 1, 1),
        keys.fovy_key(keys.AGENTVIEW): torch.full((2, 1, 1), math.radians(60.0)),
        keys.fovy_key(keys.EYE_IN_HAND): torch.full((2, 1, 1), math.radians(60.0)),
    }, batch_size=[2, 1])
    exact = ReprojectAgentView(16)(frames.clone()).get(keys.AV_WARP)
    assert exact.shape == (2, 1, 3, 16, 16) and torch.equal(exact, frames.get(keys.AV_IMAGE))  # same camera: itself
    for trans_mm, moved in ((0.0, False), (50.0, True)):
        noise = PerturbPose(rot_deg=0.0, trans_mm=trans_mm, seed=0)
        noise.new_episodes(frames.batch_size)
        warp = Compose(noise, ReprojectAgentView(16))(frames.clone()).get(keys.AV_WARP)
        assert torch.equal(warp, exact) != moved
    with pytest.raises(ValueError, match="ReprojectAgentView: size=0"):
        ReprojectAgentView(0)
