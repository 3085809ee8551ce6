"""Our robosuite tasks (MimicGen-style, own assets). Importing this package registers them with
robosuite (its env metaclass registers each class on definition), so ``robosuite.make("Coffee",
...)`` and ``robosuite.make("MugCleanup", ...)`` work afterwards."""

from synih.envs.tasks.coffee import Coffee
from synih.envs.tasks.mug_cleanup import MugCleanup

__all__ = ["Coffee", "MugCleanup"]
