"""Scripted experts on plain robosuite envs (physics only): they solve their task, emit actions in
[-1, 1], are reproducible per rng seed and differ across rng seeds; bad input fails clearly."""

import numpy as np
import pytest
import robosuite

from synih.envs.experts import make_expert, register_expert, run_expert_episode, supported_tasks
from synih.envs.experts.base import nearest_equivalent, wrap

HORIZON = 400


def _env(task: str, seed: int):
    env = robosuite.make(
        task, robots="Panda", has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False,
        control_freq=20, horizon=HORIZON, hard_reset=False, ignore_done=True, seed=seed,
    )
    env.reset()
    return env


def _episode(task: str, env_seed: int, rng_seed: int):
    env = _env(task, env_seed)
    try:
        return run_expert_episode(env, make_expert(task, np.random.default_rng(rng_seed)), HORIZON)
    finally:
        env.close()


def test_supported_tasks():
    assert {"Lift", "PickPlaceCan", "NutAssemblySquare", "Stack"} <= set(supported_tasks())


def test_unknown_task_names_supported_ones():
    with pytest.raises(ValueError, match=r"no scripted expert for 'Door'; supported: .*Lift.*Stack"):
        make_expert("Door", np.random.default_rng(0))


def test_rng_must_be_a_generator():
    with pytest.raises(TypeError, match="numpy.random.Generator"):
        make_expert("Lift", 0)


def test_duplicate_registration_is_refused():
    with pytest.raises(ValueError, match="already registered"):
        register_expert("Lift")(type("Other", (), {}))


def test_expert_refuses_another_task_env():
    env = _env("Lift", 0)
    with pytest.raises(ValueError, match="drives 'Stack', got a Lift env"):
        make_expert("Stack", np.random.default_rng(0)).reset(env)
    env.close()


def test_act_before_reset_fails():
    with pytest.raises(RuntimeError, match="before reset"):
        make_expert("Lift", np.random.default_rng(0)).act(None)


def test_angle_helpers():
    assert wrap(3 * np.pi / 2) == pytest.approx(-np.pi / 2)
    # A cube at 100 deg, gripper at 0 deg: the closest equivalent face yaw is 10 deg.
    assert nearest_equivalent(np.radians(100), 0.0, np.pi / 2) == pytest.approx(np.radians(10))


@pytest.mark.parametrize("seed", [0, 1])
def test_lift_succeeds_with_bounded_actions(seed):
    r = _episode("Lift", seed, seed)
    assert r.success, f"Lift seed {seed} failed after {r.steps} steps"
    assert r.steps < 120  # a lift takes ~45 steps; well inside the 400-step horizon
    assert r.actions.shape == (r.steps, 7)
    assert np.all(np.abs(r.actions) <= 1.0)
    assert set(np.unique(r.actions[:, 6])) == {-1.0, 1.0}  # opens, then grasps


def test_same_rng_seed_reproduces_different_rng_seed_varies():
    a, b, c = _episode("Lift", 3, 7), _episode("Lift", 3, 7), _episode("Lift", 3, 8)
    np.testing.assert_array_equal(a.actions, b.actions)
    n = min(len(a.actions), len(c.actions))
    assert np.abs(a.actions[:n, :3] - c.actions[:n, :3]).mean() > 0.02
    assert a.success and c.success


@pytest.mark.parametrize("task", ["PickPlaceCan", "NutAssemblySquare", "Stack"])
def test_task_expert_succeeds(task):  # ~3-6 s each
    r = _episode(task, 0, 0)
    assert r.success, f"{task} seed 0 failed after {r.steps} steps"
    assert np.all(np.abs(r.actions) <= 1.0)
