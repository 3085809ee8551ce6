"""The contract of RobotEnv: a Robot as a TorchRL env that gives the policy and the synthesizer
what the simulator's env gives them (keys, dtypes, shapes, values), checked on the SimRobot."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from conftest import VIEW_CAMERAS
from torchrl.envs.utils import check_env_specs

from synih import keys
from synih.envs import EnvConfig, RobotEnv
from synih.envs.sim_robot import SimRobot
from synih.images import resize_image
from synih.modules.nvs import NVSConfig, NVSModel, NVSModule
from synih.modules.policy import PolicyConfig, VisuomotorPolicy
from synih.modules.policy_module import PolicyActor
from synih.rollout import make_eval_env
from synih.transforms import SynthesizeInHand

SIZE = 24
FOVY_AV = keys.fovy_key(keys.AGENTVIEW)


def sim_robot(horizon: int = 200) -> SimRobot:
    return SimRobot(EnvConfig(env_name="Lift", image_size=SIZE, horizon=horizon, seed=0), seed=5)


def synthesize() -> SynthesizeInHand:
    torch.manual_seed(0)
    return SynthesizeInHand(NVSModule(NVSModel(NVSConfig.preset(
        "small", image_size=16, unet_channels=(32, 64), unet_attention=(False, True), unet_heads=2,
        clip_image_size=16, clip_patch_size=8, clip_width=32, clip_layers=1, clip_heads=2, clip_mlp_dim=64, embed_dim=32,
        prediction_type="sample", num_inference_steps=1,
    )), num_steps=1))  # fmt: skip


class Driver:
    """A Robot without ``action_dim`` (a real arm's driver need not have one) around a SimRobot:
    counts its closes; from observe number ``finish_at`` on it reports done with success."""

    def __init__(self, robot: SimRobot, finish_at: int | None = None):
        self.robot, self.finish_at, self.observes, self.closes = robot, finish_at, 0, 0

    def observe(self):
        obs = self.robot.observe()
        self.observes += 1
        if self.finish_at is not None and self.observes > self.finish_at:
            obs = dataclasses.replace(obs, done=True, info={"success": 1.0})
        return obs

    def act(self, actions):
        self.robot.act(actions)

    def close(self):
        self.closes += 1
        self.robot.close()


def test_robot_env_passes_the_spec_check_and_runs_one_episode():
    robot = sim_robot(horizon=3)
    driver = Driver(robot)
    seen = []  # the observation at each after_act: still the one the action was chosen on
    env = RobotEnv(
        driver, robot.rig, (SIZE, SIZE), 7, after_act=lambda action: seen.append((env.observation.timestamp, action))
    )
    try:
        check_env_specs(env)  # one reset, then a random rollout up to done (the horizon, 3 steps)
        assert [t for t, _ in seen] == pytest.approx([0.0, 0.05, 0.1]) and all(a.shape == (7,) for _, a in seen)
        assert env.observation.done and env.observation.timestamp == pytest.approx(0.15)
        flags = env.observation_td.select("done", "terminated", "truncated")
        assert flags.to_dict() == {
            "done": torch.tensor([True]),
            "terminated": torch.tensor([False]),
            "truncated": torch.tensor([True]),
        }  # done without success: truncated
        assert env.timings["observe_ms"] > 0 and env.timings["act_ms"] > 0
        with pytest.raises(RuntimeError, match="a Robot has no reset"):
            env.reset()
        with pytest.raises(RuntimeError, match="reported done"):
            env.rand_step(env.observation_td.clone())
    finally:
        env.close()
    env.close(raise_if_closed=False)
    assert robot.closed and driver.closes == 1


def test_robot_env_gives_what_the_simulators_env_gives_the_policy_and_the_synthesizer():
    robot = sim_robot()
    cfg = PolicyConfig(
        cameras=VIEW_CAMERAS["av_synih"],
        image_size=(SIZE, SIZE),
        action_dim=7,
        stem_pool=False,
        obs_horizon=2,
        pred_horizon=8,
        n_action_steps=4,
        width=8,
        feature_dim=16,
        num_keypoints=8,
        down_dims=(16, 32),
        time_embed_dim=16,
        num_inference_steps=2,
    )
    policy = VisuomotorPolicy(cfg).eval()
    base = RobotEnv(robot, robot.rig, cfg.image_size, cfg.action_dim)
    read = [
        *synthesize().module.in_keys,
        *keys.PROPRIO_KEYS,
    ]  # what the base env gives (the in-hand image is synthesized)
    try:
        for k in read:
            mine, sims = base.observation_spec[k], robot.env.observation_spec[k]
            assert (mine.shape, mine.dtype) == (sims.shape, sims.dtype), k
        td = base.reset()
        for k in read:
            assert td[k].dtype == robot.state[k].dtype and td[k].shape == robot.state[k].shape, k
            torch.testing.assert_close(td[k], robot.state[k], atol=1e-5, rtol=0)  # T_AV->IH: the rig's chain
        # Wrapped by the evaluation's env, both give the actor the same keys, shapes and dtypes.
        stacks = [make_eval_env(policy, env, synthesize).observation_spec for env in (base, robot.env)]
        for k in PolicyActor(policy).in_keys:
            assert (stacks[0][k].shape, stacks[0][k].dtype) == (stacks[1][k].shape, stacks[1][k].dtype), k
        # Any camera resolution: the agent view is resized to the policy's size, as the import did.
        other = RobotEnv(robot, robot.rig, (16, 20)).reset()
        expected = resize_image(robot.observe().av_image, (16, 20))
        assert torch.equal(other[keys.AV_IMAGE], torch.from_numpy(expected).permute(2, 0, 1))
        # Success ends the episode as terminated (reward 1); a robot done at the start shows it at the reset.
        rollout = RobotEnv(Driver(robot, finish_at=2), robot.rig, (SIZE, SIZE), 7).rollout(5)
        assert rollout["next", "terminated"][:, 0].tolist() == [False, True] == rollout["next", "done"][:, 0].tolist()
        assert rollout["next", "reward"][:, 0].tolist() == [0.0, 1.0] and not rollout["next", "truncated"].any()
        assert RobotEnv(Driver(robot, finish_at=0), robot.rig, (SIZE, SIZE), 7).reset()["terminated"].item()
    finally:
        base.close()


def test_robot_env_gives_a_reprojecting_synthesizer_the_finer_agent_view_and_its_depth():
    config = EnvConfig(env_name="Lift", image_size=SIZE, nvs_image_size=2 * SIZE, nvs_depth=True, horizon=3, seed=0)
    robot = SimRobot(config, seed=5)
    env = RobotEnv(robot, robot.rig, (SIZE, SIZE), 7, nvs_image_size=2 * SIZE, nvs_depth=True)
    try:
        td = env.reset()
        for k in (keys.AV_IMAGE_NVS, keys.AV_DEPTH, keys.fovy_key(keys.EYE_IN_HAND)):
            mine, sims = env.observation_spec[k], robot.env.observation_spec[k]
            assert (mine.shape, mine.dtype) == (sims.shape, sims.dtype), k
            torch.testing.assert_close(td[k], robot.state[k], atol=1e-6, rtol=0)  # the camera's image and depth as they are
        # The policy's view is the camera's image resized to the policy's size.
        expected = resize_image(robot.observe().av_image, (SIZE, SIZE))
        assert torch.equal(td[keys.AV_IMAGE], torch.from_numpy(expected).permute(2, 0, 1))
        # A camera at another resolution: depth resized by nearest neighbour, never averaged across edges.
        small = RobotEnv(robot, robot.rig, (SIZE, SIZE), 7, nvs_depth=True)
        depth = small.reset()[keys.AV_DEPTH]
        assert depth.shape == (1, SIZE, SIZE) and torch.isin(depth, robot.state[keys.AV_DEPTH]).all()
    finally:
        env.close()
    other = SimRobot(config, seed=5)
    env = RobotEnv(other, other.rig, (SIZE, SIZE), 7, nvs_image_size=2 * SIZE, nvs_depth=True)
    try:
        check_env_specs(env)  # a reset and a rollout to the horizon (3 steps)
    finally:
        env.close()


def test_robot_env_rejects_bad_construction_in_one_line():
    robot = sim_robot()
    try:
        for args, kw, exc, match in [
            ((object(), robot.rig, (SIZE, SIZE)), {}, TypeError, "Robot protocol"),
            ((robot, np.eye(4), (SIZE, SIZE)), {}, TypeError, "rig must be a synih.robot.CameraRig"),
            ((robot, robot.rig, SIZE), {}, ValueError, "image_size=24, expected \\(H, W\\)"),
            ((robot, robot.rig, (SIZE, 0)), {}, ValueError, "image_size=\\(24, 0\\)"),
            ((Driver(robot), robot.rig, (SIZE, SIZE)), {}, ValueError, "action_dim not given and Driver"),
            ((robot, robot.rig, (SIZE, SIZE), 4), {}, ValueError, "action_dim=4 but SimRobot.action_dim=7"),
            ((robot, robot.rig, (SIZE, SIZE), 0), {}, ValueError, "action_dim=0, expected a positive int"),
            ((robot, robot.rig, (SIZE, SIZE)), {"after_act": 3}, ValueError, "after_act=3"),
            ((robot, robot.rig, (SIZE, SIZE)), {"nvs_image_size": 0}, ValueError, "nvs_image_size=0"),
            ((robot, robot.rig, (SIZE, SIZE)), {"nvs_depth": 1}, ValueError, "nvs_depth=1, expected true or false"),
            ((robot, dataclasses.replace(robot.rig, ih_fovy=None), (SIZE, SIZE)), {"nvs_depth": True}, ValueError,
             "rig.ih_fovy is None"),
        ]:
            with pytest.raises(exc, match=match) as err:
                RobotEnv(*args, **kw)
            assert "\n" not in str(err.value)
        assert RobotEnv(Driver(robot), robot.rig, (SIZE, SIZE), 7).action_spec.shape == (7,)
        assert not robot.closed  # a failed construction leaves the robot to its owner
    finally:
        robot.close()
