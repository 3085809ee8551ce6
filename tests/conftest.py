"""Test-wide settings: headless EGL rendering by default and one torch thread (2 shared cores)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports robosuite/mujoco

import torch  # noqa: E402

torch.set_num_threads(1)


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: takes more than ~20 s (deselect with -m 'not slow')")


# The policy cameras of each view config in conf/views/ (tests build policies without Hydra).
VIEW_CAMERAS = {"av": ("agentview",), "av_gtih": ("agentview", "robot0_eye_in_hand"),
                "av_synih": ("agentview", "robot0_eye_in_hand")}
