"""Our Coffee and MugCleanup robosuite tasks: registration, reset ranges, success predicates set
by state (success and near misses for each condition), physics sanity under short scripted
interactions, state replay from the model xml, the TorchRL env route, and the experts."""

import numpy as np
import pytest
import robosuite
from robosuite.controllers import load_composite_controller_config
from scipy.spatial.transform import Rotation

import synih.envs.tasks  # noqa: F401  (registers Coffee and MugCleanup with robosuite)
from synih.envs.tasks.coffee import LID_CLOSED_MAX
from synih.envs.tasks.mug_cleanup import DRAWER_CLOSED_MIN


def _make(name, seed=0, **kw):
    """Physics-only env (no rendering): what the predicates and the experts read."""
    return robosuite.make(
        name, robots="Panda", controller_configs=load_composite_controller_config(robot="Panda"),
        has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False,
        hard_reset=False, ignore_done=True, seed=seed, **kw,
    )


@pytest.fixture(scope="module")
def coffee():
    env = _make("Coffee")
    env.reset()
    yield env
    env.close()


@pytest.fixture(scope="module")
def mug():
    env = _make("MugCleanup")
    env.reset()
    yield env
    env.close()


def _wxyz(R):
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


def _hold_still(env, steps):
    """Step with a zero OSC delta (the arm holds its pose, gripper command 0)."""
    for _ in range(steps):
        env.step(np.zeros(env.action_dim))


# ------------------------------------------------------------------------------------ Coffee
def _seat_pod(env, offset=(0.0, 0.0, 0.0), tilt=0.0, lid=0.0):
    """Puts the pod upright (or tilted about the machine x axis) at the holder floor + offset
    (machine frame), sets the lid angle, and runs forward kinematics (no physics step)."""
    env.reset()
    g = env.geometry
    floor, R = env.holder_frame()
    R_pod = R @ Rotation.from_euler("x", tilt).as_matrix()
    center = floor + R @ np.asarray(offset) + R_pod[:, 2] * g.pod_half_height
    env.sim.data.set_joint_qpos(env.pod.joints[0], np.r_[center, _wxyz(R_pod)])
    env.sim.data.set_joint_qvel(env.pod.joints[0], np.zeros(6))
    env.sim.data.qpos[env.lid_qpos_addr] = lid
    env.sim.forward()


def test_coffee_registered_and_reset_in_ranges(coffee):
    assert "Coffee" in robosuite.ALL_ENVIRONMENTS and "MugCleanup" in robosuite.ALL_ENVIRONMENTS
    (mx, my, myaw), (px, py, _) = coffee.machine_ranges, coffee.pod_ranges
    machine_xy = []
    for _ in range(3):
        obs = coffee.reset()
        assert np.shape(obs["lid_angle"]) == () and obs["pod_pos"].shape == (3,) and obs["holder_quat"].shape == (4,)
        p, R = coffee.holder_frame()
        machine_xy.append(p[:2])
        assert mx[0] <= p[0] <= mx[1] and my[0] <= p[1] <= my[1], p
        assert myaw[0] - 1e-9 <= np.arctan2(R[1, 0], R[0, 0]) <= myaw[1] + 1e-9
        pod = coffee.sim.data.body_xpos[coffee.pod_body_id]
        assert px[0] <= pod[0] <= px[1] and py[0] <= pod[1] <= py[1], pod
        assert coffee.lid_angle == pytest.approx(coffee.geometry.lid_open)
        assert not coffee._check_success()
    assert np.ptp(np.array(machine_xy), axis=0).max() > 1e-3, "machine placement is not randomized"


def test_coffee_success_and_near_misses(coffee):
    g = coffee.geometry
    slack = g.holder_inner_radius - g.pod_radius
    _seat_pod(coffee)
    assert coffee.pod_seated() and coffee.lid_closed() and coffee._check_success()
    _seat_pod(coffee, lid=LID_CLOSED_MAX - 0.01)
    assert coffee._check_success()
    _seat_pod(coffee, lid=LID_CLOSED_MAX + 0.01)  # lid not closed enough
    assert coffee.pod_seated() and not coffee.lid_closed() and not coffee._check_success()
    _seat_pod(coffee, offset=(slack - 0.002, 0, 0))
    assert coffee._check_success()
    _seat_pod(coffee, offset=(0, slack + 0.002, 0))  # radially outside the holder
    assert not coffee.pod_seated() and not coffee._check_success()
    _seat_pod(coffee, offset=(0, 0, 0.008))
    assert coffee._check_success()
    _seat_pod(coffee, offset=(0, 0, 0.015))  # floating above the floor
    assert not coffee.pod_seated()
    _seat_pod(coffee, tilt=np.deg2rad(60))  # lying in the holder: its top is too low
    assert not coffee.pod_seated()
    _seat_pod(coffee, offset=(0.15, 0, 0))  # pod on the table beside the machine
    assert not coffee.pod_seated()


def test_coffee_lid_stays_open_then_closes_under_its_own_motion(coffee):
    coffee.reset()
    _hold_still(coffee, 10)
    assert coffee.lid_angle == pytest.approx(coffee.geometry.lid_open, abs=0.01), "open lid must rest on its limit"
    qvel_addr = coffee.sim.model.get_joint_qvel_addr(coffee.lid_joint)
    coffee.sim.data.qpos[coffee.lid_qpos_addr] = np.deg2rad(80)  # just past vertical, toward closed
    coffee.sim.forward()
    angles, speeds = [], []
    for _ in range(40):
        coffee.step(np.zeros(coffee.action_dim))
        angles.append(coffee.lid_angle)
        speeds.append(abs(coffee.sim.data.qvel[qvel_addr]))
    assert np.isfinite(coffee.sim.data.qpos).all() and max(speeds) < 30.0, max(speeds)
    assert min(angles) > -0.02, "lid went through its closed limit"
    assert angles[-1] < np.deg2rad(2) and speeds[-1] < 0.1, (angles[-1], speeds[-1])


def test_coffee_lid_closes_under_a_push(coffee):
    coffee.reset()
    sim = coffee.sim
    lid = coffee.lid_body_id
    # Push the open lid's free end toward the holder (machine -y) until it passes vertical.
    _, R = coffee.holder_frame()
    for _ in range(30):
        if coffee.lid_angle < np.deg2rad(80):
            break
        sim.data.xfrc_applied[lid, :3] = R @ np.array([0.0, -0.4, 0.0])
        coffee.step(np.zeros(coffee.action_dim))
    sim.data.xfrc_applied[lid] = 0.0
    assert coffee.lid_angle < np.deg2rad(80), "push did not move the lid past vertical"
    _hold_still(coffee, 40)
    assert np.isfinite(sim.data.qpos).all() and np.abs(sim.data.qvel).max() < 5.0
    assert coffee.lid_closed()


@pytest.mark.parametrize("height", [0.03, 0.12])
def test_coffee_dropped_pod_lands_in_holder(coffee, height):
    _seat_pod(coffee, offset=(0.003, -0.002, height), lid=coffee.geometry.lid_open)
    floor, _ = coffee.holder_frame()
    lowest = np.inf
    for _ in range(30):
        coffee.step(np.zeros(coffee.action_dim))
        bottom, top = coffee.pod_axis_points()
        lowest = min(lowest, bottom[2], top[2])
    assert lowest > floor[2] - 0.003, f"pod went {floor[2] - lowest:.4f} m through the holder floor"
    assert coffee.pod_seated(), "pod dropped into the holder must end seated"


def test_coffee_pod_dropped_on_ring_stays_out(coffee):
    g = coffee.geometry
    # Centre over the ring wall: it must not pass through the wall into the holder.
    _seat_pod(coffee, offset=(g.holder_inner_radius + g.holder_wall / 2, 0, g.holder_height + 0.01), lid=g.lid_open)
    _hold_still(coffee, 30)
    floor, _ = coffee.holder_frame()
    assert np.isfinite(coffee.sim.data.qpos).all()
    assert min(p[2] for p in coffee.pod_axis_points()) > floor[2] - 0.003


# -------------------------------------------------------------------------------- MugCleanup
def _place_mug(env, drawer=0.0, offset=(0.0, 0.0, 0.0), tilt=0.0):
    """Sets the drawer slide, puts the mug on the tray bottom (0.5 mm into it so the contact
    exists) at the tray centre + offset (cabinet frame), optionally tilted, and runs forward."""
    env.reset()
    g = env.geometry
    env.sim.data.qpos[env.slide_qpos_addr] = drawer
    env.sim.forward()
    p = env.sim.data.body_xpos[env.drawer_body_id]
    R = env.sim.data.body_xmat[env.drawer_body_id].reshape(3, 3)
    R_mug = R @ Rotation.from_euler("y", tilt).as_matrix()
    bottom = p + R @ (np.array([g.drawer_center_x, 0.0, g.drawer_bottom_z - 0.0005]) + np.asarray(offset))
    center = bottom + R_mug[:, 2] * g.mug_half_height
    env.sim.data.set_joint_qpos(env.mug.joints[0], np.r_[center, _wxyz(R_mug)])
    env.sim.data.set_joint_qvel(env.mug.joints[0], np.zeros(6))
    env.sim.forward()


@pytest.mark.parametrize("name, kw, key", [
    ("Coffee", {"pod_x_range": (0.1, 0.0)}, "pod_x_range"),
    ("Coffee", {"machine_yaw_range": (0.0,)}, "machine_yaw_range"),
    ("MugCleanup", {"cabinet_y_range": (0.3, 0.2)}, "cabinet_y_range"),
])
def test_placement_range_rejected_by_name(name, kw, key):
    with pytest.raises(ValueError, match=f"^{key}: expected \\(low, high\\)"):
        _make(name, **kw)


def test_mug_reset_in_ranges(mug):
    (cx, cy, _), (mx, my, _) = mug.cabinet_ranges, mug.mug_ranges
    for _ in range(3):
        obs = mug.reset()
        assert np.shape(obs["drawer_qpos"]) == () and obs["mug_pos"].shape == (3,) and obs["mug_quat"].shape == (4,)
        p = mug.sim.data.body_xpos[mug.housing_body_id]
        assert cx[0] <= p[0] <= cx[1] and cy[0] <= p[1] <= cy[1], p
        m = mug.sim.data.body_xpos[mug.mug_body_id]
        assert mx[0] <= m[0] <= mx[1] and my[0] <= m[1] <= my[1], m
        assert mug.drawer_qpos == 0.0 and mug.drawer_closed() and mug.mug_upright()
        assert not mug.mug_on_drawer_bottom() and not mug._check_success()


def test_mug_success_and_near_misses(mug):
    _place_mug(mug)
    assert mug.drawer_closed() and mug.mug_upright() and mug.mug_on_drawer_bottom() and mug._check_success()
    _place_mug(mug, drawer=DRAWER_CLOSED_MIN + 0.004)
    assert mug._check_success()
    _place_mug(mug, drawer=DRAWER_CLOSED_MIN - 0.004)  # drawer still open by 1.4 cm
    assert not mug.drawer_closed() and mug.mug_on_drawer_bottom() and not mug._check_success()
    _place_mug(mug, tilt=np.deg2rad(10))
    assert mug.mug_upright()
    _place_mug(mug, tilt=np.deg2rad(25))  # tipped over
    assert not mug.mug_upright() and not mug._check_success()
    _place_mug(mug, offset=(0, 0, 0.004))  # hovering above the tray bottom
    assert not mug.mug_on_drawer_bottom() and not mug._check_success()
    _place_mug(mug, drawer=-0.12)
    assert mug.mug_on_drawer_bottom() and not mug._check_success()


def test_drawer_slides_and_stops_at_its_limits(mug):
    mug.reset()
    g, sim = mug.geometry, mug.sim
    _hold_still(mug, 5)
    assert abs(mug.drawer_qpos) < 1e-3, "closed drawer drifts"
    trace = []
    for force in (-25.0, 25.0):  # pull out, then push in, hard, along the slide
        for _ in range(40):
            sim.data.qfrc_applied[mug.slide_qvel_addr] = force
            mug.step(np.zeros(mug.action_dim))
            trace.append(mug.drawer_qpos)
        if force < 0:
            assert mug.drawer_qpos == pytest.approx(-g.travel, abs=0.005), "drawer did not open to its limit"
    sim.data.qfrc_applied[mug.slide_qvel_addr] = 0.0
    assert min(trace) > -g.travel - 0.005 and max(trace) < 0.005, (min(trace), max(trace))
    assert mug.drawer_qpos == pytest.approx(0.0, abs=0.005)
    assert np.isfinite(sim.data.qpos).all() and abs(sim.data.qvel[mug.slide_qvel_addr]) < 0.5
    # Left alone half open, the drawer stays put (friction), mug on the table stays upright.
    sim.data.qpos[mug.slide_qpos_addr] = -0.08
    sim.forward()
    _hold_still(mug, 20)
    assert mug.drawer_qpos == pytest.approx(-0.08, abs=0.003) and mug.mug_upright()


def test_mug_set_in_open_drawer_rides_with_it(mug):
    _place_mug(mug, drawer=-0.14, offset=(0, 0, 0.02))
    _hold_still(mug, 15)
    assert mug.mug_on_drawer_bottom() and mug.mug_upright()
    for _ in range(60):  # close the drawer gently (a spring to 0) with the mug inside: it clears the roof
        mug.sim.data.qfrc_applied[mug.slide_qvel_addr] = 1.0 - 60.0 * mug.drawer_qpos
        mug.step(np.zeros(mug.action_dim))
    mug.sim.data.qfrc_applied[mug.slide_qvel_addr] = 0.0
    _hold_still(mug, 5)
    assert mug._check_success(), (mug.drawer_qpos, mug.mug_upright(), mug.mug_on_drawer_bottom())


# ------------------------------------------------------------------------------- state replay
def _poses(env, body_ids):
    return np.concatenate([np.r_[env.sim.data.body_xpos[b], env.sim.data.body_xquat[b]] for b in body_ids])


@pytest.mark.parametrize("name", ["Coffee", "MugCleanup"])
def test_replay_from_model_xml_reproduces_poses(name):
    src, dst = _make(name, seed=1), _make(name, seed=2)
    src.reset()
    dst.reset()
    _hold_still(src, 3)
    if name == "Coffee":
        src.sim.data.qpos[src.lid_qpos_addr] = 1.0
        bodies = [src.holder_body_id, src.lid_body_id, src.pod_body_id]
    else:
        src.sim.data.qpos[src.slide_qpos_addr] = -0.05
        bodies = [src.housing_body_id, src.drawer_body_id, src.mug_body_id]
    src.sim.forward()
    xml, state = src.sim.model.get_xml(), src.sim.get_state().flatten()
    expected = _poses(src, bodies)
    assert not np.allclose(_poses(dst, bodies), expected, atol=1e-3), "seeds 1 and 2 gave the same scene"
    dst.reset_from_xml_string(xml)
    dst.sim.set_state_from_flattened(state)
    dst.sim.forward()
    np.testing.assert_allclose(_poses(dst, bodies), expected, atol=1e-5)  # the xml keeps ~6 digits
    assert dst._check_success() == src._check_success()
    src.close()
    dst.close()


# ------------------------------------------------------------------------- the TorchRL route
def _colour_fraction(img, rgb_test) -> float:
    """Fraction of pixels of a uint8 [3, H, W] image whose (r, g, b) satisfy ``rgb_test``."""
    r, g, b = (img[i].float() for i in range(3))
    return rgb_test(r, g, b).float().mean().item()


PROP_COLOURS = {  # parts that must show in the 84 px agent view's table area (objects.py colours)
    "Coffee": {"red lid": lambda r, g, b: (r > 70) & (g * 3 < r) & (b * 3 < r),
               "amber pod": lambda r, g, b: (r > 120) & (g > r * 0.4) & (g < r * 0.8) & (b * 3 < r),
               "dark machine": lambda r, g, b: (r < 70) & (g < 70) & (b < 80) & ((b - r).abs() < 25)},
    "MugCleanup": {"navy cabinet": lambda r, g, b: (b > 90) & (b > r + 50),
                   "green mug": lambda r, g, b: (g > 90) & (g > r + 40) & (g > b + 30),
                   "sand drawer front": lambda r, g, b: (r > 170) & (g > 140) & (b < 150) & (r > b + 40)},
}


@pytest.fixture(scope="module", params=["Coffee", "MugCleanup"])
def torchrl_env(request):
    from synih.envs import EnvConfig, make_env

    env = make_env(EnvConfig(request.param, image_size=84, horizon=6, seed=0))
    yield env
    env.close()


def test_torchrl_env_specs_images_and_replay(torchrl_env):
    from torchrl.envs.utils import check_env_specs

    from synih import keys

    name = torchrl_env.config.env_name
    check_env_specs(torchrl_env)
    td = torchrl_env.reset()
    for key in (keys.AV_IMAGE, keys.IH_IMAGE):
        img = td[key]
        assert img.shape == (3, 84, 84) and img.dtype.is_floating_point is False
        high_freq = (img[:, 1:].float() - img[:, :-1].float()).abs().mean().item()
        assert high_freq < 30 and img.float().std() > 10, f"{name} {key}: noise or blank"
    av = td[keys.AV_IMAGE]
    rows = av.shape[1] // 4
    assert av[:, -rows:].float().mean() > av[:, :rows].float().mean() + 30, f"{name}: agent view not upright"
    table = av[:, rows:]  # below the robot base and the floor
    for part, test in PROP_COLOURS[name].items():
        assert _colour_fraction(table, test) > 0.0015, f"{name}: {part} not visible in the 84 px agent view"
    # Replay: a later state from its own model xml reproduces images and camera poses.
    torchrl_env.rollout(4, break_when_any_done=False)
    state, xml = torchrl_env.get_state(), torchrl_env.model_xml()
    obs = torchrl_env.reset_to_state(state)
    torchrl_env.reset()  # a new placement
    replayed = torchrl_env.reset_to_state(state, model_file=xml)
    for key in (keys.AV_IMAGE, keys.IH_IMAGE):
        diff = (replayed[key].int() - obs[key].int()).abs()
        assert diff.float().mean() < 0.5 and diff.max() <= 8, f"{name} {key}: replay differs ({diff.max()})"
    for cam in keys.CAMERAS:
        np.testing.assert_allclose(replayed[keys.extrinsic_key(cam)], obs[keys.extrinsic_key(cam)], atol=1e-5)


# -------------------------------------------------------------------------------- the experts
@pytest.mark.parametrize("name,seed", [("Coffee", 0), ("MugCleanup", 0)])
def test_expert_solves_task(name, seed):
    import synih.envs.experts  # noqa: F401  (registers the experts)
    from synih.envs.experts import make_expert, run_expert_episode

    env = _make(name, seed=seed)
    env.reset()
    result = run_expert_episode(env, make_expert(name, np.random.default_rng(seed)), env.horizon)
    assert result.success, f"{name} expert failed on seed {seed} after {result.steps} steps"
    assert result.actions.shape == (result.steps, 7) and np.abs(result.actions).max() <= 1.0
    env.close()
