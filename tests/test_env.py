"""RobosuiteEnv on real robosuite (EGL/llvmpipe): specs, camera poses, rendering, seeding, replay,
parallel workers. Env instances are shared per module; images are 84 px or smaller."""

import dataclasses
import gc
import os

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from synih import keys
from synih.envs import TASKS, EnvConfig, env_factory, make_env
from synih.geometry import make_se3, quat_xyzw_to_matrix

AV, IH = keys.AGENTVIEW, keys.EYE_IN_HAND


@pytest.fixture(scope="module")
def lift():
    env = make_env(EnvConfig("Lift", seed=0))
    yield env
    env.close()


@pytest.fixture(scope="module")
def lift_av():
    """Agent view only (views=av_synih): the in-hand camera must never be rendered."""
    env = make_env(EnvConfig("Lift", render_cameras=(AV,), image_size=64, horizon=5, seed=0))
    yield env
    env.close()


def _random_rollout(env, steps, seed=0):
    torch.manual_seed(seed)
    return env.rollout(steps, break_when_any_done=False)


def _high_freq(img: torch.Tensor) -> float:
    """Mean |difference| of vertically adjacent pixels: ~3-6 for a rendered scene, ~85 for noise."""
    img = img.float()
    return (img[:, 1:] - img[:, :-1]).abs().mean().item()


def _assert_not_noise(img: torch.Tensor, what: str):
    assert img.dtype == torch.uint8 and img.shape[0] == 3, what
    # rendered scenes: 4-12 at 84 px, up to ~21 for PickPlaceCan's textured bins at 32 px
    assert _high_freq(img) < 30, f"{what}: looks like noise (high-frequency energy {_high_freq(img):.1f})"
    assert img.float().std() > 10, f"{what}: blank image"


def _assert_scene_image(img: torch.Tensor, what: str):
    """Not noise, and upright for the white-table scenes (Lift, Stack, NutAssemblySquare)."""
    _assert_not_noise(img, what)
    rows = img.shape[1] // 4
    top, bottom = img[:, :rows].float().mean().item(), img[:, -rows:].float().mean().item()
    # agent view: bright table at the bottom, robot and dark background at the top
    assert bottom > top + 50, f"{what}: not upright (top mean {top:.0f}, bottom mean {bottom:.0f})"


def _project(td, camera, point):
    """Pixel (u, v) of a world point using the env's own extrinsic (OpenCV) and intrinsic."""
    E = td[keys.extrinsic_key(camera)].double().numpy()
    K = td[keys.intrinsic_key(camera)].double().numpy()
    p = np.linalg.inv(E) @ np.append(point, 1.0)
    assert p[2] > 0, f"{camera}: point behind the camera"
    uv = K @ p[:3]
    return int(round(uv[0] / uv[2])), int(round(uv[1] / uv[2]))


def _is_red(pixel: torch.Tensor) -> bool:
    r, g, b = (int(c) for c in pixel)
    return r > g + 60 and r > b + 60


def _assert_cheap_render(env):
    import mujoco

    ctx = env.robosuite_env.sim._render_context_offscreen
    scn = ctx.scn
    assert ctx.con.offSamples == 0, "multisampling still on"
    for flag in (mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_SKYBOX):
        assert scn.flags[flag] == 0, flag


# ------------------------------------------------------------------------------------ config
def test_unknown_task_fails_with_one_line_listing_valid_names():
    with pytest.raises(ValueError) as err:
        EnvConfig("Lfit")
    msg = str(err.value)
    assert "\n" not in msg and "'Lfit'" in msg and all(name in msg for name in TASKS)


@pytest.mark.parametrize(
    "kwargs", [dict(render_cameras=(IH,)), dict(render_cameras=(AV, "frontview")), dict(image_size=0),
               dict(nvs_image_size=0), dict(nvs_image_size=64.0), dict(nvs_depth=1)]
)
def test_bad_config_is_rejected(kwargs):
    with pytest.raises(ValueError, match="EnvConfig"):
        EnvConfig("Lift", **kwargs)


@pytest.mark.parametrize("present,expected", [({"EGL", "OSMesa"}, "egl"), ({"OSMesa"}, "osmesa"), (set(), None)])
def test_gl_backend_choice(monkeypatch, present, expected):
    """EGL by default, OSMesa when libEGL is missing, a clear error when neither exists."""
    import ctypes.util

    from synih.envs import render

    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    monkeypatch.setattr(ctypes.util, "find_library", lambda name: f"lib{name}.so" if name in present else None)
    if expected is None:
        with pytest.raises(RuntimeError, match="libosmesa6"):
            render.configure_gl_backend()
        return
    assert render.configure_gl_backend() == expected
    assert os.environ["MUJOCO_GL"] == os.environ["PYOPENGL_PLATFORM"] == expected
    monkeypatch.setenv("MUJOCO_GL", "osmesa")  # an explicit choice is respected
    assert render.configure_gl_backend() == "osmesa"


# ------------------------------------------------------------------------------------ specs
def test_check_env_specs_lift(lift):
    check_env_specs(lift, seed=0)
    td = lift.reset()
    assert td[keys.AV_IMAGE].shape == td[keys.IH_IMAGE].shape == (3, 84, 84)
    assert lift.action_spec.shape == (7,)
    assert torch.equal(lift.action_spec.space.low, -torch.ones(7))
    assert torch.equal(lift.action_spec.space.high, torch.ones(7))


@pytest.mark.parametrize("task", ["PickPlaceCan", "NutAssemblySquare", "Stack"])
def test_check_env_specs_other_tasks(task):
    env = make_env(EnvConfig(task, image_size=32, seed=0))
    try:
        check_env_specs(env, seed=0)
        td = env.reset()
        assert td[keys.IH_IMAGE].shape == (3, 32, 32)
        _assert_not_noise(td[keys.AV_IMAGE], task)
    finally:
        env.close()


# ------------------------------------------------------------------------------------ poses
def test_agentview_pose_constant_and_in_hand_pose_follows_eef(lift):
    lift.set_seed(1)
    r = _random_rollout(lift, 20)
    av = r[keys.extrinsic_key(AV)]
    assert torch.equal(av, av[:1].expand_as(av)), "agent-view pose changed during the episode"
    ih = r[keys.extrinsic_key(IH)].double().numpy()
    eef = r[keys.EEF_POS].double().numpy()
    assert np.linalg.norm(ih[:, :3, 3] - ih[0, :3, 3], axis=-1).max() > 0.02, "random actions did not move the hand"
    # the camera is rigidly mounted on the hand: its pose in the eef frame is constant
    T_w_eef = make_se3(quat_xyzw_to_matrix(r[keys.EEF_QUAT].double().numpy()), eef)
    offset = np.linalg.inv(T_w_eef) @ ih
    assert np.abs(offset - offset[:1]).max() < 1e-4
    assert 0.05 < np.linalg.norm(offset[0, :3, 3]) < 0.2


def test_relative_pose_equals_robosuite_camera_utils(lift):
    from robosuite.utils import camera_utils

    lift.set_seed(2)
    r = _random_rollout(lift, 3)
    sim = lift.robosuite_env.sim  # the state of the last step
    E_av = camera_utils.get_camera_extrinsic_matrix(sim, AV)
    E_ih = camera_utils.get_camera_extrinsic_matrix(sim, IH)
    last = r[-1]["next"]
    np.testing.assert_allclose(last[keys.extrinsic_key(AV)].numpy(), E_av, atol=1e-6)
    np.testing.assert_allclose(last[keys.extrinsic_key(IH)].numpy(), E_ih, atol=1e-6)
    np.testing.assert_allclose(last[keys.T_AV_IH].numpy(), np.linalg.inv(E_av) @ E_ih, atol=1e-5)
    K = camera_utils.get_camera_intrinsic_matrix(sim, IH, 84, 84)
    np.testing.assert_allclose(last[keys.intrinsic_key(IH)].numpy(), K, rtol=1e-6)
    fovy = np.deg2rad(sim.model.cam_fovy[sim.model.camera_name2id(IH)])
    np.testing.assert_allclose(last[keys.fovy_key(IH)].item(), fovy, rtol=1e-6)


# ------------------------------------------------------------------------------------ images
def test_images_upright_and_aligned_with_camera_poses(lift):
    """The red cube, projected with the env's own pose and intrinsics, lands on red pixels in both
    images; the vertically mirrored pixel does not (an upside-down image would fail)."""
    td = lift.reset()
    sim = lift.robosuite_env.sim
    cube = sim.data.body_xpos[sim.model.body_name2id("cube_main")].copy()
    _assert_scene_image(td[keys.AV_IMAGE], "agentview")
    for camera, key in ((AV, keys.AV_IMAGE), (IH, keys.IH_IMAGE)):
        u, v = _project(td, camera, cube)
        img = td[key]
        assert _is_red(img[:, v, u]), f"{camera}: cube pixel {tuple(img[:, v, u].tolist())} at (u={u}, v={v})"
        assert not _is_red(img[:, img.shape[1] - 1 - v, u]), f"{camera}: image looks flipped"


def test_images_stay_correct_after_hard_resets(lift):
    """robosuite 1.5.2 returns noise after a hard reset (old GL context freed while the new one is
    current). A hard-reset env in the same process as another env: both keep rendering right."""
    state = lift.get_state()
    before = lift.reset_to_state(state)[keys.AV_IMAGE]
    env = make_env(EnvConfig("Lift", hard_reset=True, render_cameras=(AV,), image_size=64, seed=0))
    try:
        for i in range(2):
            td = env.reset()
            gc.collect()  # a late collection of the old context is what corrupted frames
            _assert_scene_image(td[keys.AV_IMAGE], f"hard reset {i}")
            _assert_cheap_render(env)  # the new sim's new context got the cheap settings too
            td = env.step(td.set(keys.ACTION, env.action_spec.zero()))["next"]
            _assert_scene_image(td[keys.AV_IMAGE], f"step after hard reset {i}")
    finally:
        env.close()
    gc.collect()
    after = lift.reset_to_state(state)[keys.AV_IMAGE]
    assert torch.equal(before, after), "the other env's frames changed after a hard-reset env ran"


def test_images_stay_correct_after_many_soft_resets(lift_av):
    for i in range(5):
        td = lift_av.reset()
        _assert_scene_image(td[keys.AV_IMAGE], f"reset {i}")


def test_agentview_only_never_renders_in_hand_camera(lift_av):
    sim = lift_av.robosuite_env.sim
    rendered = []
    real_render = sim.render

    def counting_render(*args, **kwargs):
        rendered.append(kwargs.get("camera_name"))
        return real_render(*args, **kwargs)

    sim.render = counting_render  # instance attribute: robosuite's camera sensors call sim.render
    try:
        r = _random_rollout(lift_av, 4)
    finally:
        del sim.render
    assert rendered and set(rendered) == {AV}, f"rendered cameras: {sorted(set(map(str, rendered)))}"
    assert lift_av.robosuite_env.camera_names == [AV]
    assert not [name for name in lift_av.robosuite_env._observables if name.endswith("_image")]
    assert keys.IH_IMAGE not in r.keys(True) and keys.IH_IMAGE not in lift_av.observation_spec.keys(True)
    # ... while the in-hand pose is still there, every step (what av_synih needs)
    assert r["next", keys.extrinsic_key(IH)].shape == (4, 4, 4)
    assert r["next", keys.T_AV_IH].shape == (4, 4, 4)


def test_the_agent_view_is_rendered_again_at_the_synthesizers_size_where_asked(lift_av):
    """nvs_image_size: a second, finer agent view of the same scene under AV_IMAGE_NVS (declared in
    the spec), the policy's image unchanged; unset, neither the key nor the config record has it."""
    fine = make_env(EnvConfig("Lift", render_cameras=(AV,), image_size=64, horizon=5, seed=0, nvs_image_size=128))
    try:
        lift_av.set_seed(3)
        fine.set_seed(3)
        a, b = lift_av.reset(), fine.reset()
        assert fine.observation_spec[keys.AV_IMAGE_NVS].shape == (3, 128, 128)
        check_env_specs(fine)
    finally:
        fine.close()
    assert b[keys.AV_IMAGE_NVS].shape == (3, 128, 128) and b[keys.AV_IMAGE_NVS].dtype == torch.uint8
    assert torch.equal(a[keys.AV_IMAGE], b[keys.AV_IMAGE])
    _assert_scene_image(b[keys.AV_IMAGE_NVS], "finer agent view")
    shrunk = torch.nn.functional.interpolate(b[keys.AV_IMAGE_NVS][None].float(), size=64, mode="area")[0]
    other = torch.nn.functional.interpolate(b[keys.AV_IMAGE_NVS][None].float().flip(-1), size=64, mode="area")[0]
    same, mirrored = (shrunk - a[keys.AV_IMAGE].float()).abs().mean(), (other - a[keys.AV_IMAGE].float()).abs().mean()
    assert same < 0.5 * mirrored, (same, mirrored)  # the same view, only finer
    assert keys.AV_IMAGE_NVS not in a.keys(True) and "nvs_image_size" not in lift_av.config.record()
    assert fine.config.record()["nvs_image_size"] == 128


def test_the_agent_view_reprojected_by_its_depth_matches_what_the_wrist_camera_sees():
    """nvs_depth: the depth of the synthesizer's agent view (AV_DEPTH, metres, declared in the
    spec). ReprojectAgentView draws that view in the in-hand camera by it (AV_WARP, declared by the
    transform): where it covers the frame it agrees with the real in-hand image far better than
    the real image mirrored does, and the policy's images are unchanged."""
    from torchrl.envs import TransformedEnv

    from synih.transforms import ReprojectAgentView

    cfg = EnvConfig("Lift", render_cameras=(AV, IH), image_size=64, horizon=5, seed=0, nvs_image_size=128)
    env = TransformedEnv(make_env(dataclasses.replace(cfg, nvs_depth=True)), ReprojectAgentView(32, keys.AV_IMAGE_NVS))
    plain = make_env(cfg)
    try:
        env.set_seed(3)
        plain.set_seed(3)
        td, ref = env.reset(), plain.reset()
        assert env.observation_spec[keys.AV_DEPTH].shape == (1, 128, 128)
        assert env.observation_spec[keys.AV_WARP].shape == (3, 32, 32)
        check_env_specs(env)
        assert env.base_env.config.record()["nvs_depth"] is True and "nvs_depth" not in plain.config.record()
    finally:
        env.close()
        plain.close()
    depth = td[keys.AV_DEPTH]
    assert depth.dtype == torch.float32 and 0.5 < float(depth.min()) < float(depth.max()) < 10.0  # metres: table, wall
    assert torch.equal(td[keys.AV_IMAGE], ref[keys.AV_IMAGE]) and torch.equal(td[keys.AV_IMAGE_NVS], ref[keys.AV_IMAGE_NVS])
    warp = td[keys.AV_WARP]
    ih = torch.nn.functional.interpolate(td[keys.IH_IMAGE][None].float(), size=32, mode="area")[0]
    covered = warp.sum(0) > 0
    assert warp.dtype == torch.uint8 and covered.float().mean() > 0.5
    err = (warp.float() - ih).abs().mean(0)[covered].mean()
    mirrored = (warp.float() - ih.flip(-2)).abs().mean(0)[covered].mean()
    assert err < 0.6 * mirrored, (err, mirrored)
    with pytest.raises(KeyError, match="no .*depth.*EnvConfig.nvs_depth"):
        TransformedEnv(make_env(cfg), ReprojectAgentView(32, keys.AV_IMAGE_NVS)).observation_spec


def test_truncated_at_horizon(lift_av):
    r = _random_rollout(lift_av, 5)
    truncated = r["next", "truncated"].squeeze(-1)
    assert truncated.tolist() == [False] * 4 + [True]
    assert torch.equal(r["next", "done"], r["next", "truncated"] | r["next", "terminated"])
    assert torch.equal(r["next", "reward"].bool(), r["next", "terminated"])


# ------------------------------------------------------------------------------------ seeding, replay
def test_same_seed_same_initial_state_different_seed_differs(lift, lift_av):
    def initial(env, seed):
        env.set_seed(seed)
        env.reset()
        return env.get_state()[1:]  # drop time

    a, b = initial(lift, 7), initial(lift_av, 7)
    np.testing.assert_array_equal(a, b)  # two envs built from the same seed: same object sizes too
    assert not np.allclose(initial(lift, 8)[:], a), "a different seed gave the same initial state"
    np.testing.assert_array_equal(initial(lift, 7), a)


def test_reset_to_state_reproduces_observation(lift):
    lift.set_seed(3)
    r = _random_rollout(lift, 3)
    state, xml = lift.get_state(), lift.model_xml()
    last = r[-1]["next"]
    same = lift.reset_to_state(state)
    assert torch.equal(same[keys.AV_IMAGE], last[keys.AV_IMAGE])
    assert torch.equal(same[keys.extrinsic_key(IH)], last[keys.extrinsic_key(IH)])
    replay = lift.reset_to_state(state, model_file=xml)  # robomimic-style: rebuild from the MJCF first
    for key in (keys.AV_IMAGE, keys.IH_IMAGE):
        # the MJCF round trip moves a few edge pixels (float printing); nothing else may differ
        off = ((replay[key].int() - last[key].int()).abs() > 8).float().mean().item()
        assert off < 0.005, f"{key}: {off:.2%} of pixels differ after replay from model_file"
    np.testing.assert_allclose(replay[keys.T_AV_IH].numpy(), last[keys.T_AV_IH].numpy(), atol=1e-5)
    _assert_cheap_render(lift)
    assert 'offsamples="0"' not in lift.model_xml(), "a render setting leaked into the saved MJCF"
    sim = lift.robosuite_env.sim
    for _ in range(3):  # elsewhere in the same model, then the next demo of the same MJCF
        lift.robosuite_env.step(np.ones(lift.action_spec.shape))
    assert not torch.equal(lift.reset_to_state(lift.get_state())[keys.EEF_POS], replay[keys.EEF_POS])
    again = lift.reset_to_state(state, model_file=xml)
    assert lift.robosuite_env.sim is sim  # not rebuilt
    for key in (keys.AV_IMAGE, keys.IH_IMAGE, keys.EEF_POS, keys.T_AV_IH):
        assert torch.equal(again[key], replay[key]), key
    with pytest.raises(ValueError, match="reset_to_state"):
        lift.reset_to_state(state[:-1])


# ------------------------------------------------------------------------------------ parallel
@pytest.mark.slow
def test_parallel_env_and_collectors():
    from torchrl.collectors import Collector, MultiSyncCollector
    from torchrl.envs import ParallelEnv

    config = EnvConfig("Lift", render_cameras=keys.CAMERAS, image_size=32, horizon=20, seed=0)
    factory = env_factory(config)
    penv = ParallelEnv(2, factory)  # spawn: the factory is pickled into the workers
    try:
        penv.set_seed(0)
        r = penv.rollout(3)
        assert r.batch_size == (2, 3) and r[keys.IH_IMAGE].shape == (2, 3, 3, 32, 32)
        assert not torch.equal(r[keys.extrinsic_key(IH)][0], r[keys.extrinsic_key(IH)][1])
        collector = Collector(penv, policy=None, frames_per_batch=4, total_frames=4)
        batch = next(iter(collector))
        assert batch.numel() == 4 and keys.T_AV_IH in batch.keys(True)
        collector.shutdown()
    finally:
        penv.close(raise_if_closed=False)  # the collector's shutdown may have closed it
    multi = MultiSyncCollector([factory, factory], policy=None, frames_per_batch=4, total_frames=4)
    try:
        batch = next(iter(multi))
        assert batch.numel() == 4 and keys.AV_IMAGE in batch.keys(True)
    finally:
        multi.shutdown()


def test_env_factory_is_picklable():
    import pickle

    factory = pickle.loads(pickle.dumps(env_factory(EnvConfig("Stack", image_size=32))))
    assert factory.func is make_env and factory.args[0].env_name == "Stack"
