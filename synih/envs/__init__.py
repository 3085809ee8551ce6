"""robosuite tasks as TorchRL environments (the headless GL backend is chosen on import).

The TorchRL env is imported lazily, so ``synih.envs.experts`` and ``synih.envs.tasks`` can be
used with plain robosuite without importing torch.
"""

from synih.envs import quiet, render

render.configure_gl_backend()  # must precede the first robosuite/mujoco import
quiet.import_robosuite()  # without its announcements of robots and wrappers synih does not use

__all__ = ["TASKS", "EnvConfig", "RobosuiteEnv", "RobotEnv", "SimRobot", "env_factory", "make_env"]


def __getattr__(name):
    if name == "SimRobot":
        from synih.envs.sim_robot import SimRobot

        return SimRobot
    if name == "RobotEnv":
        from synih.envs.robot_env import RobotEnv

        return RobotEnv
    if name in __all__:
        from synih.envs import robosuite_env

        return getattr(robosuite_env, name)
    raise AttributeError(f"module 'synih.envs' has no attribute {name!r}")
