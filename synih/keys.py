"""Tensordict keys shared by the environment, the datasets, the NVS transform and the policy.

One place for every name, so the env, the replay buffer and the modules cannot drift apart.
Images are uint8 [3, H, W] (CHW, upright); poses are float32 [4, 4] camera-to-world in the
OpenCV axes convention (x right, y down, z forward) that robosuite's
``camera_utils.get_camera_extrinsic_matrix`` returns; intrinsics float32 [3, 3].
"""

AGENTVIEW = "agentview"  # robosuite camera names
EYE_IN_HAND = "robot0_eye_in_hand"
CAMERAS = (AGENTVIEW, EYE_IN_HAND)

# Images. The policy reads its in-hand input from IH_IMAGE, whoever wrote it (the renderer in
# views=av_gtih, the synthesis transform in views=av_synih).
AV_IMAGE = ("pixels", AGENTVIEW)
IH_IMAGE = ("pixels", EYE_IN_HAND)
# The real in-hand image rendered for metrics/videos only in av_synih: never a policy input.
IH_IMAGE_GT = ("pixels_gt", EYE_IN_HAND)
# The agent view rendered a second time at the synthesizer's own input size
# (EnvConfig.nvs_image_size = NVSConfig.av_source_size): never a policy input.
AV_IMAGE_NVS = ("pixels_nvs", AGENTVIEW)
# The agent view's depth, float32 [1, S, S] metres along its optical axis, at the size of the agent
# view the synthesizer reads (EnvConfig.nvs_depth), and that view reprojected into the in-hand
# camera by it (synih.transforms.ReprojectAgentView), uint8 [3, s, s] at the synthesizer's size
# (NVSConfig.av_warp): the synthesizer's inputs, never a policy input.
AV_DEPTH = ("depth", AGENTVIEW)
AV_WARP = ("pixels_warp", AGENTVIEW)

# Proprioception (float32): eef position [3], eef quaternion xyzw [4], gripper qpos [2].
EEF_POS = ("proprio", "eef_pos")
EEF_QUAT = ("proprio", "eef_quat")
GRIPPER_QPOS = ("proprio", "gripper_qpos")
PROPRIO_KEYS = (EEF_POS, EEF_QUAT, GRIPPER_QPOS)


def extrinsic_key(camera: str) -> tuple[str, str, str]:
    """Camera-to-world pose [4, 4] (OpenCV axes) of ``camera``."""
    return ("camera", camera, "extrinsic")


def intrinsic_key(camera: str) -> tuple[str, str, str]:
    """Pinhole intrinsics [3, 3] of ``camera`` at the rendered resolution."""
    return ("camera", camera, "intrinsic")


def fovy_key(camera: str) -> tuple[str, str, str]:
    """Vertical field of view [1] in radians of ``camera``."""
    return ("camera", camera, "fovy")


# Relative pose T_AV->IH = inv(T_W<-AV) @ T_W<-IH, [4, 4], OpenCV axes.
T_AV_IH = ("camera", "T_av_ih")

ACTION = "action"
# The chunk of actions the policy asks the env to execute (TorchRL's MultiAction chunk key):
# [*B, n_action_steps, action_dim].
ACTION_CHUNK = "action_chunk"
