"""Check that robomimic's own SequenceDataset reads a synih demonstration file unchanged.

    pip install --no-deps --target /tmp/rm robomimic==0.3.0
    python scripts/check_robomimic_reader.py data/lift/demos.hdf5

robomimic 0.3.0 (the last on PyPI) imports torchvision for its image *models*; torchvision cannot
be installed beside this project's CPU torch, so the few names it imports are stubbed here — the
dataset reader never calls them. Our files carry no ``next_obs`` (robomimic's
``dataset_states_to_obs.py`` writes it, training reads it only with ``hdf5_load_next_obs``), so
the reader runs with ``load_next_obs=False``.
"""
import os
import sys

sys.path.append(os.environ.get("ROBOMIMIC_PATH", "/tmp/rm"))
import types

# robomimic 0.3 imports torchvision for its image models only; the dataset reader does not use it.
tv = types.ModuleType("torchvision"); tv.__path__ = []
for sub in ("transforms", "models", "transforms.functional", "ops"):
    m = types.ModuleType("torchvision." + sub); m.__path__ = []
    sys.modules["torchvision." + sub] = m
    setattr(tv, sub.split(".")[0], sys.modules["torchvision." + sub.split(".")[0]])
class _Any:
    def __init__(self, *a, **k): pass
for n in ("Lambda", "Compose", "ColorJitter", "RandomCrop", "CenterCrop", "Resize", "Normalize"):
    setattr(sys.modules["torchvision.transforms"], n, _Any)
sys.modules["torchvision.transforms"].functional = sys.modules["torchvision.transforms.functional"]
sys.modules["torchvision"] = tv
import robomimic.utils.file_utils as FileUtils
import robomimic.utils.obs_utils as ObsUtils
from robomimic.utils.dataset import SequenceDataset

path = sys.argv[1]
ObsUtils.initialize_obs_utils_with_obs_specs({"obs": {"low_dim": ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"],
                                                      "rgb": ["agentview_image", "robot0_eye_in_hand_image"]}})
meta = FileUtils.get_env_metadata_from_dataset(path)
print("env_name", meta["env_name"])
ds = SequenceDataset(hdf5_path=path, obs_keys=("agentview_image", "robot0_eye_in_hand_image", "robot0_eef_pos"),
                     dataset_keys=("actions", "rewards", "dones"), frame_stack=2, seq_length=16, pad_frame_stack=True,
                     pad_seq_length=True, get_pad_mask=False, goal_mode=None, hdf5_cache_mode=None,
                     hdf5_use_swmr=True, hdf5_normalize_obs=False, filter_by_attribute="train", load_next_obs=False)
print("samples", len(ds))
x = ds[0]
print({k: tuple(v.shape) for k, v in x["obs"].items()}, x["actions"].shape)
