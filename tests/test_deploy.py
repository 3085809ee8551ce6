"""The deployment loop end to end on the simulated robot (Lift, av_synih, tiny real models).

Untrained tiny models: the tests check the wiring (chunking, history, calibration chain, log,
cleanup), not success.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import yaml
from conftest import VIEW_CAMERAS
from PIL import Image
from tensordict import TensorDict

from synih import keys
from synih.data import schema
from synih.data.hdf5 import DemoWriter, Episode
from synih.deploy import DeployLoop, RateLimiter, main, rig_from_demos
from synih.deploy_log import read_meta, replay, summarize_log
from synih.envs import EnvConfig, make_env
from synih.envs.sim_robot import SimRobot
from synih.modules.checkpoint import save_checkpoint
from synih.modules.nvs import NVSConfig, NVSModel, NVSModule, save_nvs
from synih.modules.policy import PolicyConfig, VisuomotorPolicy
from synih.modules.policy_module import PolicyActor
from synih.robot import CameraRig, Observation
from synih.rollout import make_eval_env

SIZE = 24
OBS_H, N_ACT = 2, 4


def tiny_policy(views: str = "av_synih") -> VisuomotorPolicy:
    torch.manual_seed(0)
    cfg = PolicyConfig(
        cameras=VIEW_CAMERAS[views], image_size=(SIZE, SIZE), action_dim=7, stem_pool=False,
        obs_horizon=OBS_H, pred_horizon=8, n_action_steps=N_ACT, width=8, feature_dim=16, num_keypoints=8,
        down_dims=(16, 32), time_embed_dim=16, num_inference_steps=2,
    )  # fmt: skip
    policy = VisuomotorPolicy(cfg)
    policy.action_normalizer.set_range(-torch.ones(7), torch.ones(7))
    policy.proprio_normalizer.set_range(-torch.ones(9) * 2, torch.ones(9) * 2)
    return policy.eval()


def tiny_nvs_model() -> NVSModel:
    torch.manual_seed(0)
    return NVSModel(NVSConfig.preset(
        "small", image_size=16, unet_channels=(32, 64), unet_attention=(False, True), unet_heads=2,
        clip_image_size=16, clip_patch_size=8, clip_width=32, clip_layers=1, clip_heads=2, clip_mlp_dim=64, embed_dim=32,
        prediction_type="sample", num_inference_steps=1,
    ))  # fmt: skip


@pytest.fixture(scope="module")
def models():
    return tiny_policy(), tiny_nvs_model()


def sim_robot(**kw) -> SimRobot:
    return SimRobot(EnvConfig(env_name="Lift", image_size=SIZE, horizon=200, seed=0), seed=5, **kw)


class FailingRobot:
    """A real SimRobot that keeps the sim's state at each observe (the ground truth of each step)
    and whose ``act`` raises ``exc`` at call ``fail_at`` (fault injection; None: never)."""

    def __init__(self, robot: SimRobot, fail_at: int | None = None, exc: BaseException | None = None):
        self.robot, self.fail_at, self.exc, self.acts, self.closes, self.states = robot, fail_at, exc, 0, 0, []

    def observe(self):
        self.states.append(self.robot.state)
        return self.robot.observe()

    def act(self, actions):
        if self.acts == self.fail_at:
            raise self.exc
        self.acts += 1
        self.robot.act(actions)

    def close(self):
        self.closes += 1
        self.robot.close()


def test_loop_runs_av_synih_on_sim_robot_and_its_log_replays(tmp_path, models):
    policy, nvs_model = models
    sim = sim_robot(render_in_hand=True)
    robot = FailingRobot(sim)
    log_path = tmp_path / "run"
    loop = DeployLoop(robot, policy, sim.rig, log_path, NVSModule(nvs_model, num_steps=1, seed=0), rate_hz=None,
                      meta={"task": "lift"})
    steps, after_each_step = 10, []
    with loop:
        while loop.t < steps:  # one policy query and its chunk per step(), the last one cut to the budget
            assert loop.step(steps - loop.t)
            after_each_step.append(loop.t)
        model_xml = sim.env.model_xml()
    assert sim.closed and robot.closes == 1 and loop.stop_reason == "closed"
    assert after_each_step == [4, 8, 10] and robot.acts == steps
    assert len(robot.states) == steps + 1  # the first observation, then one after each action
    env_T = [s.get(keys.T_AV_IH).double().numpy() for s in robot.states]
    env_av = [s.get(keys.AV_IMAGE).permute(1, 2, 0).numpy() for s in robot.states]
    states = [s.exclude("done", "terminated", "truncated", "reward") for s in robot.states[:steps]]

    rows = list(replay(log_path))
    assert len(rows) == steps and [int(r["step"]) for r in rows] == list(range(steps))
    queried = [t for t, r in enumerate(rows) if r["queried"]]
    assert queried == [0, 4, 8]  # one policy query per n_action_steps
    # The synthesized images a query read: the obs_horizon frames before (and at) each query.
    assert [t for t, r in enumerate(rows) if r["synth/valid"]] == [0, 3, 4, 7, 8]
    # The evaluation's env synthesizes each window once, after the chunk before its query (the
    # first at the reset): the query row carries that time. The window after the last chunk,
    # (9, 10), is synthesized too but read by no query: row 9 stays unread.
    assert [t for t, r in enumerate(rows) if r["timing/nvs_ms"] > 0] == [0, 4, 8]
    assert loop.synthesis.frames == 7
    for t, r in enumerate(rows):
        assert r["obs/agentview_image"].shape == (SIZE, SIZE, 3) and r["obs/agentview_image"].dtype == np.uint8
        assert np.array_equal(r["obs/agentview_image"], env_av[t])
        assert r["synth/robot0_eye_in_hand_image"].shape == (SIZE, SIZE, 3)
        assert r["obs/robot0_eye_in_hand_image"].shape == (SIZE, SIZE, 3)  # real in-hand: log only
        assert r["action"].shape == (7,) and r["pose/T_w_gripper"].shape == (4, 4)
        np.testing.assert_allclose(r["pose/T_av_ih"], env_T[t], atol=1e-5)  # the chain == the sim's camera poses
        assert r["timing/work_ms"] >= r["timing/policy_ms"] >= 0
    assert rows[5]["synth/robot0_eye_in_hand_image"].max() == 0 and rows[4]["synth/robot0_eye_in_hand_image"].max() > 0
    assert np.allclose(rows[1]["obs/timestamp"] - rows[0]["obs/timestamp"], 1 / 20)  # sim time, 20 Hz control
    s = summarize_log(log_path)
    assert (s["steps"], s["queries"], s["synthesized"]) == (steps, 3, 5)
    meta = read_meta(log_path)
    assert meta["meta"]["task"] == "lift" and meta["meta"]["policy"]["n_action_steps"] == N_ACT
    assert meta["stop_reason"] == "closed"

    # The log replays the policy: the same seed on the logged history reproduces the executed actions.
    actor = PolicyActor(policy, seed=0)
    for q in queried:
        hist = [max(q - OBS_H + 1 + i, 0) for i in range(OBS_H)]
        td = {keys.AV_IMAGE: [], keys.IH_IMAGE: [], keys.EEF_POS: [], keys.EEF_QUAT: [], keys.GRIPPER_QPOS: []}
        for i in hist:
            td[keys.AV_IMAGE].append(torch.from_numpy(rows[i]["obs/agentview_image"]).permute(2, 0, 1))
            td[keys.IH_IMAGE].append(torch.from_numpy(rows[i]["synth/robot0_eye_in_hand_image"]).permute(2, 0, 1))
            for k, name in ((keys.EEF_POS, "eef_pos"), (keys.EEF_QUAT, "eef_quat"), (keys.GRIPPER_QPOS, "gripper_qpos")):
                td[k].append(torch.as_tensor(rows[i][f"obs/robot0_{name}"], dtype=torch.float32))
        obs = TensorDict({k: torch.stack(v) for k, v in td.items()}, batch_size=[])
        chunk = actor(obs).get(keys.ACTION_CHUNK).numpy()
        logged = np.stack([rows[t]["action"] for t in range(q, min(q + N_ACT, steps))])
        np.testing.assert_allclose(logged, chunk[: len(logged)], atol=1e-6)

    # A recorded task's deployment calibration: T_gripper->IH from the calib file, T_W->AV and
    # the fovy from the demos (here written from the sim's own frames) == the sim's exact rig.
    frames = torch.stack(states)
    n = len(states)
    ep = Episode(actions=np.zeros((n, 7)), states=np.zeros((n, 3)), rewards=np.zeros(n), dones=np.zeros(n, np.int64),
                 obs=schema.tensordict_to_obs(frames), model_file=model_xml)
    with DemoWriter(tmp_path / "demos.hdf5", schema.env_args("Lift")) as writer:
        writer.add(ep)
    (tmp_path / "calib.yaml").write_text(yaml.safe_dump({"T_gripper_ih": sim.rig.T_gripper_ih.tolist(),
                                                         "T_av_ih_t0": env_T[0].tolist()}))
    rig = rig_from_demos(tmp_path / "calib.yaml", tmp_path / "demos.hdf5")
    np.testing.assert_allclose(rig.T_w_av, sim.rig.T_w_av, atol=1e-5)
    np.testing.assert_allclose(rig.T_gripper_ih, sim.rig.T_gripper_ih, atol=1e-12)
    assert rig.av_fovy == pytest.approx(sim.rig.av_fovy, abs=1e-5)
    again = CameraRig.from_first_frame(sim.rig.T_gripper_ih, env_T[0], rows[0]["pose/T_w_gripper"], rig.av_fovy)
    np.testing.assert_allclose(again.T_w_av, sim.rig.T_w_av, atol=1e-5)  # the paper's t0 chain

    out = tmp_path / "frames.png"
    assert main(["replay", str(log_path), "--frames", str(out), "--every", "2"]) == 0
    assert Image.open(out).size == (5 * SIZE, 3 * SIZE)  # 5 steps x (AV, synthesized, real in-hand)


def test_robot_exception_mid_run_closes_robot_and_leaves_a_readable_log(tmp_path, models):
    policy, nvs_model = models
    robot = FailingRobot(sim_robot(), fail_at=3, exc=RuntimeError("arm fault: joint 3 over torque"))
    loop = DeployLoop(robot, policy, robot.robot.rig, tmp_path / "crash", NVSModule(nvs_model, num_steps=1), rate_hz=None)
    with pytest.raises(RuntimeError, match="over torque"):
        loop.run(20)
    assert robot.closes == 1 and robot.robot.closed and robot.acts == 3
    info = read_meta(tmp_path / "crash")
    assert info["steps"] == 3 and info["stop_reason"] == "error: RuntimeError: arm fault: joint 3 over torque"
    assert len(list(replay(tmp_path / "crash"))) == 3


def test_loop_stops_inside_a_chunk_when_the_robot_reports_done(tmp_path, models):
    policy, nvs_model = models
    robot = FailingRobot(SimRobot(EnvConfig(env_name="Lift", image_size=SIZE, horizon=7, seed=0), seed=5))
    summary = DeployLoop(robot, policy, robot.robot.rig, tmp_path / "done", NVSModule(nvs_model, num_steps=1),
                         rate_hz=None).run(20)
    # done after the 7th action (the horizon), 3 actions into the second chunk: nothing more is sent
    assert (summary.steps, summary.queries, summary.stop_reason, robot.acts) == (7, 2, "done", 7)
    assert robot.closes == 1 and summary.synthesized == 3
    info = read_meta(tmp_path / "done")
    assert info["stop_reason"] == "done" and info["final"] == {"success": 0.0} and info["steps"] == 7
    assert [int(r["step"]) for r in replay(tmp_path / "done") if r["synth/valid"]] == [0, 3, 4]


def test_rate_limiter_sleeps_to_the_period_and_counts_overruns():
    now, slept = [0.0], []

    def sleep(dt):
        slept.append(dt)
        now[0] += dt

    rate = RateLimiter(20.0, clock=lambda: now[0], sleep=sleep)  # 50 ms period
    rate.start()
    for work in (0.02, 0.01, 0.08, 0.03):  # the third step overruns by 30 ms
        now[0] += work
        rate.wait()
    assert (rate.waits, rate.sleeps, rate.overruns) == (4, 3, 1)
    np.testing.assert_allclose(slept, [0.03, 0.04, 0.02])  # no catch-up burst after the overrun
    assert rate.max_overrun_s == pytest.approx(0.03)
    with pytest.raises(ValueError, match="rate_hz"):
        RateLimiter(0)


def test_av_only_loop_sleeps_each_step_and_stops_cleanly_on_ctrl_c(tmp_path, models):
    now, slept = [0.0], []

    def sleep(dt):
        slept.append(dt)
        now[0] += dt

    rate = RateLimiter(10.0, clock=lambda: now[0], sleep=sleep)  # work takes no time on this clock
    robot = sim_robot()
    policy, nvs_model = models
    with pytest.raises(ValueError, match="nvs=None"):  # wiring errors come before anything is opened
        DeployLoop(robot, policy, robot.rig, tmp_path / "x")
    with pytest.raises(ValueError, match="out_hw"):
        DeployLoop(robot, policy, robot.rig, tmp_path / "x", NVSModule(nvs_model, out_hw=(8, 8)))
    with pytest.raises(ValueError, match="reads only"):
        DeployLoop(robot, tiny_policy("av"), robot.rig, tmp_path / "x", NVSModule(nvs_model))
    with pytest.raises(TypeError, match="Robot protocol"):
        DeployLoop(object(), policy, robot.rig, tmp_path / "x")
    assert not (tmp_path / "x").exists()
    failing = FailingRobot(robot, fail_at=6, exc=KeyboardInterrupt())  # Ctrl-C while sending the 7th action
    av_policy = tiny_policy("av")
    summary = DeployLoop(failing, av_policy, robot.rig, tmp_path / "av", rate_limiter=rate).run(20)
    assert (summary.steps, summary.sleeps, summary.overruns, summary.synthesized) == (6, 6, 0, 0)
    np.testing.assert_allclose(slept, [0.1] * 6)
    assert summary.stop_reason == "interrupted" and failing.closes == 1 and robot.closed
    info = read_meta(tmp_path / "av")
    assert info["stop_reason"] == "interrupted" and info["steps"] == 6 and info["meta"]["rate_hz"] == pytest.approx(10.0)

    # The same actions as the evaluation rollout (TorchRL env + CatFrames + MultiAction) from the
    # same initial state and noise seed: the loop chunks and stacks history exactly like it.
    env = make_eval_env(av_policy, make_env(dataclasses.replace(robot.env.config)))
    try:
        env.set_seed(5)
        rollout = env.rollout(2, PolicyActor(av_policy, seed=0))
    finally:
        env.close()
    logged = np.stack([r["action"] for r in replay(tmp_path / "av")])
    np.testing.assert_allclose(logged, rollout.get(keys.ACTION_CHUNK).reshape(-1, 7)[:6].numpy(), atol=1e-5)


def reprojecting_nvs_model() -> NVSModel:
    """A tiny synthesizer that reads the agent view at 2x the policy's size reprojected into the
    in-hand camera by its depth (the default synthesizer's inputs)."""
    torch.manual_seed(0)
    return NVSModel(NVSConfig.preset(
        "small", image_size=16, unet_channels=(32, 64), unet_attention=(False, True), unet_heads=2,
        clip_image_size=16, clip_patch_size=8, clip_width=32, clip_layers=1, clip_heads=2, clip_mlp_dim=64, embed_dim=32,
        prediction_type="sample", num_inference_steps=1, av_warp=True, av_source_size=2 * SIZE,
    ))  # fmt: skip


def rgbd_sim_robot() -> SimRobot:
    config = EnvConfig(env_name="Lift", image_size=SIZE, nvs_image_size=2 * SIZE, nvs_depth=True, horizon=200, seed=0)
    return SimRobot(config, seed=5)


class NoDepth(FailingRobot):
    """An RGB-only agent camera: the observations lack ``av_depth``."""

    def observe(self):
        return dataclasses.replace(super().observe(), av_depth=None)


def test_loop_synthesizes_from_the_agent_view_reprojected_by_its_depth(tmp_path, models):
    from synih.envs import RobotEnv
    from synih.transforms import ReprojectAgentView

    policy, _ = models
    model = reprojecting_nvs_model()
    nvs = lambda **kw: NVSModule(model, num_steps=1, seed=0, **kw)  # noqa: E731
    robot = rgbd_sim_robot()
    assert robot.observe().av_image.shape == (2 * SIZE, 2 * SIZE, 3)  # one image, at the finest size read
    assert robot.observe().av_depth.shape == (2 * SIZE, 2 * SIZE)
    loop = DeployLoop(robot, policy, robot.rig, tmp_path / "warp", nvs(out_hw=(SIZE, SIZE)), rate_hz=None)
    assert loop.nvs.in_keys[0] == keys.AV_WARP
    summary = loop.run(6)
    assert summary.steps == 6 and summary.queries == 2 and summary.synthesized > 0

    # The first query's frame is the synthesis of the reset observation's reprojected agent view,
    # as the evaluation's env computes it (the same robot, seed and calibration chain).
    twin = rgbd_sim_robot()
    base = RobotEnv(twin, twin.rig, (SIZE, SIZE), nvs_image_size=2 * SIZE, nvs_depth=True)
    try:
        first = ReprojectAgentView(16, keys.AV_IMAGE_NVS)(base.reset())
    finally:
        base.close()
    assert first[keys.AV_WARP].shape == (3, 16, 16) and (first[keys.AV_WARP].sum(0) > 0).float().mean() > 0.3
    expected = nvs(out_hw=(SIZE, SIZE))(first[None])[keys.IH_IMAGE][0].permute(1, 2, 0).numpy()
    rows = list(replay(tmp_path / "warp"))
    assert rows[0]["synth/valid"] and np.array_equal(rows[0]["synth/robot0_eye_in_hand_image"], expected)
    assert rows[0]["obs/agentview_image"].shape == (SIZE, SIZE, 3)  # the policy's view, resized from the camera's

    # Wiring errors name the fix, before anything is opened: the module must read the warp at the
    # policy's output size, the rig must know the in-hand camera, the camera must give depth.
    other = rgbd_sim_robot()
    try:
        for kw, rig, match in [
            (dict(out_hw=(SIZE, SIZE), in_keys=(keys.AV_IMAGE, keys.T_AV_IH, keys.fovy_key(keys.AGENTVIEW))), other.rig,
             "without in_keys"),
            ({}, other.rig, "out_hw=None"),
            (dict(out_hw=(SIZE, SIZE)), dataclasses.replace(other.rig, ih_fovy=None), "rig.ih_fovy is None"),
        ]:
            with pytest.raises(ValueError, match=match) as err:
                DeployLoop(other, policy, rig, tmp_path / "x", nvs(**kw), rate_hz=None)
            assert "\n" not in str(err.value)
        assert not (tmp_path / "x").exists()
    finally:
        other.close()
    rgb_only = NoDepth(rgbd_sim_robot())
    with pytest.raises(ValueError, match="gave no av_depth"):
        DeployLoop(rgb_only, policy, rgb_only.robot.rig, tmp_path / "rgb", nvs(out_hw=(SIZE, SIZE)), rate_hz=None).run(4)
    assert rgb_only.closes == 1

    # The CLI builds the same stack from saved models: an RGB-D simulated camera for this synthesizer.
    save_checkpoint(tmp_path / "policy", policy, policy.config.to_dict())
    save_nvs(tmp_path / "nvs", model)
    args = ["run", "--policy", str(tmp_path / "policy"), "--nvs", str(tmp_path / "nvs"), "--robot", "sim",
            "--task", "Lift", "--steps", "4", "--log", str(tmp_path / "cli"), "--rate", "0"]
    assert main(args) == 0 and summarize_log(tmp_path / "cli")["synthesized"] > 0


def test_cli_run_on_the_sim_robot(tmp_path, models, capsys):
    policy, nvs_model = models
    save_checkpoint(tmp_path / "policy", policy, policy.config.to_dict())
    save_nvs(tmp_path / "nvs", nvs_model)
    log_path = tmp_path / "cli"
    args = ["run", "--policy", str(tmp_path / "policy"), "--nvs", str(tmp_path / "nvs"), "--robot", "sim",
            "--task", "Lift", "--steps", "5", "--log", str(log_path), "--rate", "0"]
    assert main(args) == 0
    assert "5 steps, 2 policy queries" in capsys.readouterr().out
    assert summarize_log(log_path)["steps"] == 5
    assert main(args) == 2  # an existing log is never overwritten
    assert "never overwritten" in capsys.readouterr().err and summarize_log(log_path)["steps"] == 5
    assert main(["run", *args[1:8], "strawberry", *args[9:]]) == 2
    assert "expected a simulated env name" in capsys.readouterr().err

    # Without --task the env is the one the policy was trained on (task.json beside its weights).
    no_task = [a for a in args if a not in ("--task", "Lift")]
    no_task[no_task.index(str(log_path))] = str(tmp_path / "cli2")
    assert main(no_task) == 2 and "pass --task" in capsys.readouterr().err
    (tmp_path / "policy" / "task.json").write_text('{"task": "lift", "env_name": "Lift", "robot": "Panda"}')
    assert main(no_task) == 0 and summarize_log(tmp_path / "cli2")["steps"] == 5
    (tmp_path / "policy" / "task.json").write_text('{"task": "strawberry", "env_name": null, "robot": null}')
    no_task[no_task.index(str(tmp_path / "cli2"))] = str(tmp_path / "cli3")
    assert main(no_task) == 2 and "real-robot task" in capsys.readouterr().err


def test_observation_validates_what_a_robot_returns():
    img, quat = np.zeros((4, 4, 3), np.uint8), np.r_[0, 0, 0, 1.0]
    with pytest.raises(ValueError, match="Observation.av_image: expected uint8"):
        Observation(img.astype(float), np.zeros(3), quat, np.zeros(2), np.eye(4), 0.0)
    with pytest.raises(ValueError, match="Observation.gripper_qpos: expected finite float \\[2\\]"):
        Observation(img, np.zeros(3), quat, np.zeros(1), np.eye(4), 0.0)
    with pytest.raises(ValueError, match="T_w_gripper"):
        Observation(img, np.zeros(3), quat, np.zeros(2), 2 * np.eye(4), 0.0)
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # 90 deg about z
    T[:3, 3] = [0.1, 0.2, 0.3]
    obs = Observation.from_gripper_pose(img, T, [0.02, -0.02], 1.5)
    np.testing.assert_allclose(obs.eef_pos, [0.1, 0.2, 0.3])
    np.testing.assert_allclose(obs.eef_quat, [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)
