"""robosuite tasks as TorchRL environments (the headless GL backend is chosen on import)."""

from synih.envs import render

render.configure_gl_backend()  # must precede the first robosuite/mujoco import

from synih.envs.robosuite_env import (  # noqa: E402
    TASKS,
    EnvConfig,
    RobosuiteEnv,
    env_factory,
    make_env,
)

__all__ = ["TASKS", "EnvConfig", "RobosuiteEnv", "env_factory", "make_env"]
