"""robosuite manipulation tasks as a TorchRL environment with both cameras' poses every step.

TorchRL has no robosuite wrapper; this follows its LIBERO wrapper (robosuite underneath): CHW
uint8 images under nested keys, success -> reward/terminated, horizon -> truncated. What is ours:
the camera-to-world pose, intrinsics and fovy of BOTH cameras and T_AV->IH are written every step
even when the in-hand image is not rendered (views=av_synih needs the pose, not the pixels), and
only the cameras in ``EnvConfig.render_cameras`` are rendered at all.

Every output describes the sim state at the END of the step, i.e. exactly ``get_state()``:
robosuite's own observables sample at the first physics substep of a step (and lite physics
leaves kinematics one substep stale), so images, proprio and poses would not match the stored
state, and a replay of ``states`` would not reproduce them. We therefore run ``sim.forward()``,
force-update robosuite's (cheap, non-image) observables, and render the requested cameras
ourselves (robosuite's camera observables are off: no render is wasted on a substep).

Output keys (synih.keys), all batch-less:
    AV_IMAGE                       uint8 [3, H, W], upright (always)
    IH_IMAGE                       uint8 [3, H, W], upright (only if EYE_IN_HAND is rendered)
    AV_IMAGE_NVS                   uint8 [3, S, S], the agent view at S = nvs_image_size (only if set)
    AV_DEPTH                       float32 [1, S, S] metres, the depth of the agent view at nvs_image_size, else
                                   image_size (only if nvs_depth)
    EEF_POS, EEF_QUAT (xyzw), GRIPPER_QPOS   float32 [3], [4], [2]
    extrinsic_key(cam)             float32 [4, 4] camera-to-world, OpenCV axes, cam in CAMERAS
    intrinsic_key(cam)             float32 [3, 3] at image_size
    fovy_key(cam)                  float32 [1], radians
    T_AV_IH                        float32 [4, 4] = inv(T_W<-AV) @ T_W<-IH
    reward float32 [1] (= success), done / terminated (= success) / truncated (= horizon) bool [1]
Action: float32 [A] in [-1, 1], robosuite's composite controller (Panda BASIC: OSC pose + gripper).
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from synih import keys
from synih.envs import render
from synih.geometry import relative_pose

render.configure_gl_backend()  # before robosuite is imported (it reads MUJOCO_GL on import)

import robosuite  # noqa: E402
from robosuite.controllers import load_composite_controller_config  # noqa: E402
from robosuite.environments.base import REGISTERED_ENVS  # noqa: E402
from robosuite.utils import camera_utils  # noqa: E402

ROBOSUITE_TASKS = ("Lift", "PickPlaceCan", "NutAssemblySquare", "Stack")
# Our own tasks (Coffee, Mug Cleanup): robosuite registers an env class when its module is imported.
SYNIH_TASK_MODULES = {"Coffee": "synih.envs.tasks.coffee", "MugCleanup": "synih.envs.tasks.mug_cleanup"}
TASKS = ROBOSUITE_TASKS + tuple(SYNIH_TASK_MODULES)


@dataclass(frozen=True)
class EnvConfig:
    """What the environment is: task, robot, cameras, timing, render quality, seed.

    ``render_cameras`` names the cameras whose images are rendered (must include the agent view;
    add ``keys.EYE_IN_HAND`` for the real in-hand image). Poses of both cameras are always given.
    ``seed`` fixes object placement, robot initial noise and object sizes (None: unseeded).
    ``nvs_image_size``: also render the agent view at this size under ``keys.AV_IMAGE_NVS``, for a
    synthesizer that reads a finer agent view than the policy (``NVSConfig.av_source_size``); a
    real camera's frame is far larger than the policy's input, so this costs no extra sensor.
    ``nvs_depth``: also render the depth of that agent view under ``keys.AV_DEPTH``, for a
    synthesizer that reads the agent view reprojected into the in-hand camera
    (``NVSConfig.av_warp``; an RGB-D agent camera).
    """

    env_name: str = "Lift"
    robot: str = "Panda"
    image_size: int = 84
    render_cameras: tuple[str, ...] = keys.CAMERAS
    horizon: int = 400
    control_freq: int = 20
    cheap_render: bool = True
    hard_reset: bool = False
    seed: int | None = 0
    nvs_image_size: int | None = None
    nvs_depth: bool = False

    def __post_init__(self):
        if self.env_name not in TASKS:
            raise ValueError(f"EnvConfig.env_name: unknown task {self.env_name!r}, expected one of {list(TASKS)}")
        cams = tuple(self.render_cameras)
        object.__setattr__(self, "render_cameras", cams)
        bad = [c for c in cams if c not in keys.CAMERAS]
        if bad or len(set(cams)) != len(cams) or keys.AGENTVIEW not in cams:
            raise ValueError(
                f"EnvConfig.render_cameras: got {cams}, expected distinct names from {keys.CAMERAS} "
                f"including {keys.AGENTVIEW!r}"
            )
        for name in ("image_size", "horizon", "control_freq"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"EnvConfig.{name}: expected a positive int, got {value!r}")
        if self.seed is not None and (not isinstance(self.seed, int) or self.seed < 0):
            raise ValueError(f"EnvConfig.seed: expected a non-negative int or None, got {self.seed!r}")
        size = self.nvs_image_size
        if size is not None and (not isinstance(size, int) or isinstance(size, bool) or size <= 0):
            raise ValueError(f"EnvConfig.nvs_image_size: expected a positive int or None, got {size!r}")
        if not isinstance(self.nvs_depth, bool):
            raise ValueError(f"EnvConfig.nvs_depth: expected true or false, got {self.nvs_depth!r}")

    def record(self) -> dict:
        """The config as a plain dict, without ``nvs_image_size`` / ``nvs_depth`` where unset
        (records written before they existed, e.g. cached evaluations and demonstration files, stay
        as they were)."""
        out = dataclasses.asdict(self)
        if out["nvs_image_size"] is None:
            del out["nvs_image_size"]
        if not out["nvs_depth"]:
            del out["nvs_depth"]
        return out

    def robosuite_kwargs(self) -> dict:
        """Keyword arguments of ``robosuite.make(env_name, **kwargs)`` (also robomimic's env_kwargs)."""
        return dict(
            robots=self.robot,
            controller_configs=load_composite_controller_config(robot=self.robot),  # Panda: BASIC, OSC pose
            has_renderer=False,
            has_offscreen_renderer=True,
            renderer="mujoco",  # frees the old sim on a hard reset instead of leaving it to the GC
            use_camera_obs=False,  # we render at the end-of-step state ourselves (module docstring)
            use_object_obs=True,
            camera_names=list(self.render_cameras),  # what robomimic re-renders with use_camera_obs
            camera_heights=self.image_size,
            camera_widths=self.image_size,
            reward_shaping=False,
            control_freq=self.control_freq,
            horizon=self.horizon,
            ignore_done=True,  # truncation is ours; robosuite would raise when stepped past it
            hard_reset=self.hard_reset,
            seed=self.seed,
        )


def _ensure_registered(env_name: str) -> None:
    """Import the module of one of our own tasks so robosuite knows it; clear error if absent."""
    if env_name in REGISTERED_ENVS:
        return
    module = SYNIH_TASK_MODULES.get(env_name)
    if module is not None:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as err:
            raise ValueError(f"task {env_name!r} is not available: its module {module} cannot be imported ({err})") from err
    if env_name not in REGISTERED_ENVS:
        raise ValueError(f"task {env_name!r} is not registered with robosuite; expected one of {list(TASKS)}")


def _float32(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float32))


class RobosuiteEnv(EnvBase):
    """A robosuite task as a TorchRL env (see the module docstring for keys and shapes).

    ``robosuite_env`` is the underlying robosuite env (experts and the collector read its
    ``sim``); call :meth:`activate_render_context` before rendering from it directly.
    """

    def __init__(self, config: EnvConfig, device: torch.device | str | None = None):
        if not isinstance(config, EnvConfig):
            raise TypeError(f"RobosuiteEnv: expected an EnvConfig, got {type(config).__name__}")
        super().__init__(device=device, batch_size=torch.Size([]))
        self.config = config
        self.render_ih = keys.EYE_IN_HAND in config.render_cameras
        _ensure_registered(config.env_name)
        self.robosuite_env = robosuite.make(config.env_name, **config.robosuite_kwargs())
        sim = self.robosuite_env.sim
        render.apply_render_quality(sim, cheap=config.cheap_render)
        size = config.image_size
        self._intrinsics = {
            cam: _float32(camera_utils.get_camera_intrinsic_matrix(sim, cam, size, size)) for cam in keys.CAMERAS
        }
        self._fovy = {
            cam: _float32([np.deg2rad(sim.model.cam_fovy[sim.model.camera_name2id(cam)])]) for cam in keys.CAMERAS
        }
        self._elapsed = 0
        self._replayed_model: str | None = None  # the model_file the sim was last rebuilt from
        self._make_specs()

    # ---------------------------------------------------------------- specs
    def _make_specs(self) -> None:
        H = W = self.config.image_size
        rs_obs = self.robosuite_env._get_observations(force_update=True)  # proprio shapes
        image = dict(shape=(3, H, W), dtype=torch.uint8, device=self.device)
        obs = Composite(shape=(), device=self.device)
        obs[keys.AV_IMAGE] = Unbounded(**image)
        if self.render_ih:
            obs[keys.IH_IMAGE] = Unbounded(**image)
        if self.config.nvs_image_size:
            s = self.config.nvs_image_size
            obs[keys.AV_IMAGE_NVS] = Unbounded(**{**image, "shape": (3, s, s)})
        if self.config.nvs_depth:
            s = self.config.nvs_image_size or H
            obs[keys.AV_DEPTH] = Unbounded(shape=(1, s, s), dtype=torch.float32, device=self.device)
        obs[keys.EEF_POS] = Unbounded(shape=(3,), dtype=torch.float32, device=self.device)
        obs[keys.EEF_QUAT] = Bounded(-1.0, 1.0, shape=(4,), dtype=torch.float32, device=self.device)
        gripper_dim = np.asarray(rs_obs["robot0_gripper_qpos"]).shape
        obs[keys.GRIPPER_QPOS] = Unbounded(shape=gripper_dim, dtype=torch.float32, device=self.device)
        for cam in keys.CAMERAS:
            obs[keys.extrinsic_key(cam)] = Unbounded(shape=(4, 4), dtype=torch.float32, device=self.device)
            obs[keys.intrinsic_key(cam)] = Unbounded(shape=(3, 3), dtype=torch.float32, device=self.device)
            obs[keys.fovy_key(cam)] = Bounded(0.0, np.pi, shape=(1,), dtype=torch.float32, device=self.device)
        obs[keys.T_AV_IH] = Unbounded(shape=(4, 4), dtype=torch.float32, device=self.device)
        self.observation_spec = obs
        low, high = self.robosuite_env.action_spec
        self.action_spec = Bounded(
            low=_float32(low), high=_float32(high), shape=(len(low),), dtype=torch.float32, device=self.device
        )
        self.reward_spec = Bounded(0.0, 1.0, shape=(1,), dtype=torch.float32, device=self.device)
        flag = dict(n=2, shape=(1,), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(
            done=Categorical(**flag), terminated=Categorical(**flag), truncated=Categorical(**flag), shape=()
        )

    # ---------------------------------------------------------------- observations
    def _render(self, camera: str, size: int | None = None, depth: bool = False):
        """uint8 [3, S, S] at ``size`` (default image_size), upright: MuJoCo reads pixels bottom
        row first, so flip rows once. ``depth``: also its depth, float32 [1, S, S] in metres
        along the camera's axis, from the same render."""
        size = size or self.config.image_size
        sim = self.robosuite_env.sim
        out = sim.render(camera_name=camera, width=size, height=size, depth=depth)
        img = out[0] if depth else out
        rgb = torch.from_numpy(np.ascontiguousarray(img[::-1])).permute(2, 0, 1).contiguous()
        if not depth:
            return rgb
        metres = camera_utils.get_real_depth_map(sim, np.ascontiguousarray(out[1][::-1]))
        return rgb, torch.from_numpy(np.asarray(metres, dtype=np.float32)).reshape(1, size, size)

    def camera_poses(self) -> dict[str, np.ndarray]:
        """Camera-to-world [4, 4] float64 (OpenCV axes) of every camera in keys.CAMERAS, now."""
        sim = self.robosuite_env.sim
        return {cam: camera_utils.get_camera_extrinsic_matrix(sim, cam) for cam in keys.CAMERAS}

    def _observe(self) -> TensorDict:
        """All observation keys for the current sim state (see the module docstring)."""
        rs = self.robosuite_env
        rs.sim.forward()
        rs_obs = rs._get_observations(force_update=True)
        out = TensorDict({}, batch_size=[], device=self.device)
        self.activate_render_context()
        cfg = self.config
        if cfg.nvs_depth and not cfg.nvs_image_size:  # one RGB-D render: the agent view and its depth
            out[keys.AV_IMAGE], out[keys.AV_DEPTH] = self._render(keys.AGENTVIEW, depth=True)
        else:
            out[keys.AV_IMAGE] = self._render(keys.AGENTVIEW)
        if self.render_ih:
            out[keys.IH_IMAGE] = self._render(keys.EYE_IN_HAND)
        if cfg.nvs_depth and cfg.nvs_image_size:  # one RGB-D render: the finer agent view and its depth
            out[keys.AV_IMAGE_NVS], out[keys.AV_DEPTH] = self._render(keys.AGENTVIEW, cfg.nvs_image_size, depth=True)
        elif cfg.nvs_image_size:
            out[keys.AV_IMAGE_NVS] = self._render(keys.AGENTVIEW, cfg.nvs_image_size)
        out[keys.EEF_POS] = _float32(rs_obs["robot0_eef_pos"])
        out[keys.EEF_QUAT] = _float32(rs_obs["robot0_eef_quat"])
        out[keys.GRIPPER_QPOS] = _float32(rs_obs["robot0_gripper_qpos"])
        poses = self.camera_poses()
        for cam in keys.CAMERAS:
            out[keys.extrinsic_key(cam)] = _float32(poses[cam])
            out[keys.intrinsic_key(cam)] = self._intrinsics[cam].clone()
            out[keys.fovy_key(cam)] = self._fovy[cam].clone()
        out[keys.T_AV_IH] = _float32(relative_pose(poses[keys.AGENTVIEW], poses[keys.EYE_IN_HAND]))
        return out

    # ---------------------------------------------------------------- EnvBase API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self.activate_render_context()  # a hard reset frees the old context: it must be current
        self.robosuite_env.reset()
        render.apply_render_quality(self.robosuite_env.sim, cheap=self.config.cheap_render)  # new context?
        self._elapsed = 0
        self._replayed_model = None  # a hard reset builds the env's own model again
        out = self._observe()
        out.update(self.full_done_spec.zero())
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(keys.ACTION).detach().cpu().numpy().astype(np.float64)
        self.robosuite_env.step(action)
        self._elapsed += 1
        out = self._observe()  # after its sim.forward(): success is judged on the same state
        success = bool(self.robosuite_env._check_success())
        truncated = self._elapsed >= self.config.horizon
        out["reward"] = torch.tensor([float(success)], dtype=torch.float32, device=self.device)
        out["terminated"] = torch.tensor([success], dtype=torch.bool, device=self.device)
        out["truncated"] = torch.tensor([truncated], dtype=torch.bool, device=self.device)
        out["done"] = torch.tensor([success or truncated], dtype=torch.bool, device=self.device)
        return out

    def _set_seed(self, seed: int | None) -> None:
        """Reseed robosuite's generator in place: object placement and robot init noise share it."""
        if seed is None:
            return
        rng = self.robosuite_env.rng
        rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state

    def close(self, *, raise_if_closed: bool = True) -> None:
        if getattr(self, "robosuite_env", None) is not None and self.robosuite_env.sim is not None:
            self.activate_render_context()
            self.robosuite_env.close()
        super().close(raise_if_closed=raise_if_closed)

    # ---------------------------------------------------------------- state replay
    def activate_render_context(self) -> None:
        """Make this env's GL context current (needed when several envs share a process)."""
        render.activate(self.robosuite_env.sim)

    def get_state(self) -> np.ndarray:
        """Flattened sim state [1 + nq + nv] float64 (time, qpos, qvel), robomimic's ``states``."""
        return np.asarray(self.robosuite_env.sim.get_state().flatten(), dtype=np.float64)

    def model_xml(self) -> str:
        """The current MJCF (robomimic's ``model_file``)."""
        return self.robosuite_env.sim.model.get_xml()

    def reset_to_state(self, state: np.ndarray, model_file: str | None = None) -> TensorDictBase:
        """Set the sim to a flattened ``state`` (optionally rebuilt from ``model_file`` first, as
        robomimic replays demos) and return the observation tensordict with done flags cleared.
        A ``model_file`` the sim was last rebuilt from is not rebuilt again (the sim's data is
        reset instead): a task's demonstrations often share one (Lift's do), and a rebuild with its
        new GL context costs about a second (``bench/replay_speed.py``)."""
        rs = self.robosuite_env
        self.activate_render_context()
        if model_file is not None and model_file != self._replayed_model:
            rs.reset_from_xml_string(rs.edit_model_xml(model_file))
            render.apply_render_quality(rs.sim, cheap=self.config.cheap_render)
            self._replayed_model = model_file
        if model_file is not None:
            rs.sim.reset()
        state = np.asarray(state, dtype=np.float64)
        expected = (rs.sim.get_state().flatten().shape[0],)
        if state.shape != expected:
            raise ValueError(f"reset_to_state: state has shape {state.shape}, expected {expected} for {self.config.env_name}")
        rs.sim.set_state_from_flattened(state)
        self._elapsed = 0
        out = self._observe()
        out.update(self.full_done_spec.zero())
        return out


def make_env(config: EnvConfig) -> RobosuiteEnv:
    """Build the env for ``config`` (module level, so ``env_factory`` pickles for spawn workers)."""
    return RobosuiteEnv(config)


def env_factory(config: EnvConfig) -> functools.partial:
    """A picklable zero-argument callable for ``ParallelEnv`` / collectors (spawn start method)."""
    if not isinstance(config, EnvConfig):
        raise TypeError(f"env_factory: expected an EnvConfig, got {type(config).__name__}")
    return functools.partial(make_env, dataclasses.replace(config))
