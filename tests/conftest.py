"""Test-wide settings (headless EGL rendering by default, one torch thread: 2 shared cores) and the
tiny models several test modules build (``from conftest import ...``)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports robosuite/mujoco

import torch  # noqa: E402

torch.set_num_threads(1)


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: takes more than ~20 s (deselect with -m 'not slow')")


# The policy cameras of each view config in conf/views/ (tests build policies without Hydra).
VIEW_CAMERAS = {"av": ("agentview",), "av_gtih": ("agentview", "robot0_eye_in_hand"),
                "av_synih": ("agentview", "robot0_eye_in_hand")}

# The tiny pixel-space synthesizer of the tests (NVSConfig fields): the real code paths, built in
# well under a second. Files change single fields, e.g. {**TINY_NVS, "num_inference_steps": 2}.
TINY_NVS = dict(name="test", image_size=16, latent="pixel", unet_channels=(32, 64), unet_attention=(False, True),
                unet_heads=2, clip_image_size=16, clip_patch_size=8, clip_width=32, clip_layers=1, clip_heads=2,
                clip_mlp_dim=64, embed_dim=32, prediction_type="sample", zero_terminal_snr=True, num_inference_steps=1)


def tiny_policy(views: str = "av_gtih"):
    """A dual- or single-view FMP policy at 32 px (obs_horizon 2, 4 actions per query), its
    normalizers fitted to Lift-sized ranges, in eval mode; the same weights every call."""
    from tensordict import TensorDict

    from synih import keys
    from synih.modules.policy import PROPRIO_DIMS, PolicyConfig, VisuomotorPolicy

    cfg = PolicyConfig(
        cameras=VIEW_CAMERAS[views], image_size=(32, 32), action_dim=7, obs_horizon=2, pred_horizon=8,
        n_action_steps=4, width=8, stem_pool=False, feature_dim=16, num_keypoints=8, down_dims=(16, 32),
        time_embed_dim=16, num_inference_steps=2,
    )  # fmt: skip
    torch.manual_seed(0)
    # normalizer ranges of the right order of magnitude for Lift (two rows: min, max)
    ranges = {keys.ACTION: (-1.0, 1.0), keys.EEF_POS: (-0.3, 1.2), keys.EEF_QUAT: (-1.0, 1.0), keys.GRIPPER_QPOS: (-0.05, 0.05)}
    dims = {keys.ACTION: 7, **PROPRIO_DIMS}
    data = TensorDict({k: torch.tensor([[lo] * dims[k], [hi] * dims[k]]) for k, (lo, hi) in ranges.items()}, batch_size=[2])
    return VisuomotorPolicy(cfg).fit_normalizers(data).eval()


def tiny_synthesis():
    """The in-hand synthesis transform of a tiny diffusion synthesizer (1 DDIM step, seeded noise);
    module level, so evaluation can take it as its transform factory."""
    from zeronvs_fixture import tiny_config

    from synih.modules.nvs import NVSConfig, NVSModel, NVSModule
    from synih.transforms import SynthesizeInHand

    torch.manual_seed(0)
    cfg = NVSConfig(**{**tiny_config().to_dict(), "latent": "pixel", "image_size": 16, "unet_channels": (32, 64),
                       "unet_attention": (False, True)})
    return SynthesizeInHand(NVSModule(NVSModel(cfg), num_steps=1, seed=0))
