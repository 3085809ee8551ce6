"""The agent view's depth learned from RGB: the depth module's contract, its self-supervised
training on real demonstrations (the photometric loss and the error against the simulator's
depth both fall), the pipeline's ``nvs.model.depth=learned`` path that reads no depth anywhere,
and an RGB-only LeRobot recording taken through import -> synthesizer on learned depth -> deploy."""

from __future__ import annotations

import json
import math

import h5py
import pytest
import torch
from conftest import train_cli

from synih import keys
from synih.data import schema
from synih.modules.depth import DepthConfig, DepthModule, DepthNet, load_depth, save_depth

# A depth model and its training at test size: the real code paths in seconds.
TINY_DEPTH = dict(image_size=32, channels=(8, 16), bins=24)
SMOKE_DEPTH = ("depth.model.channels=[8,16]", "depth.model.bins=24", "depth.train.num_steps=12",
               "depth.train.time_budget_s=null", "depth.train.batch_size=4", "depth.train.val_every=6",
               "depth.train.checkpoint_every=6", "depth.train.log_every=6", "depth.train.volume_pixels=128")


def test_depth_module_declares_its_keys_bounds_the_depth_and_round_trips(tmp_path):
    torch.manual_seed(0)
    net = DepthNet(DepthConfig(**TINY_DEPTH, min_depth=0.5, max_depth=2.0))
    module = DepthModule(net)
    assert module.in_keys == [keys.AV_IMAGE_NVS] and module.out_keys == [keys.AV_DEPTH]
    from tensordict import TensorDict

    td = TensorDict({keys.AV_IMAGE_NVS: torch.randint(0, 256, (2, 3, 3, 32, 32), dtype=torch.uint8)}, batch_size=[2, 3])
    depth = module(td)[keys.AV_DEPTH]
    assert depth.shape == (2, 3, 1, 32, 32) and depth.dtype == torch.float32
    assert depth.min() >= 0.5 and depth.max() <= 2.0  # metres, bounded by the hypotheses
    save_depth(tmp_path / "d", net)
    again = load_depth(tmp_path / "d")
    assert again.config == net.config and torch.equal(again(td[keys.AV_IMAGE_NVS][0]), net(td[keys.AV_IMAGE_NVS][0]))
    with pytest.raises(ValueError, match=r"expected agent views \[B, 3, 32, 32\]"):
        net(torch.zeros(1, 3, 64, 64, dtype=torch.uint8))
    with pytest.raises(ValueError, match="divisible by"):
        DepthConfig(image_size=36, channels=(8, 16))
    with pytest.raises(ValueError, match="min_depth"):
        DepthConfig(**{**TINY_DEPTH, "min_depth": 2.0, "max_depth": 1.0})
    with pytest.raises(ValueError, match="unknown preset"):
        DepthConfig.preset("huge")
    assert DepthConfig.preset("large", image_size=128).bins > DepthConfig.preset("small", image_size=128).bins


def test_the_reprojection_predicts_the_depth_it_reads_no_depth_key():
    """With a depth model the reprojection's inputs hold no depth: it predicts it from the agent
    view and draws exactly what ``reproject`` draws by that depth."""
    from tensordict import TensorDict

    from synih.images import reproject
    from synih.transforms import ReprojectAgentView

    torch.manual_seed(0)
    module = DepthModule(DepthNet(DepthConfig(**TINY_DEPTH, min_depth=0.5, max_depth=2.0)), keys.AV_IMAGE)
    T = torch.eye(4).repeat(2, 1, 1)
    T[:, 2, 3] = -0.3  # the wrist camera 0.3 m behind the agent camera, looking the same way
    td = TensorDict({keys.AV_IMAGE: torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8), keys.T_AV_IH: T,
                     keys.fovy_key(keys.AGENTVIEW): torch.full((2, 1), 0.8),
                     keys.fovy_key(keys.EYE_IN_HAND): torch.full((2, 1), 1.2)}, batch_size=[2])
    warp = ReprojectAgentView(16, keys.AV_IMAGE, depth=module)
    assert keys.AV_DEPTH not in warp.in_keys and warp.out_keys == [keys.AV_WARP, keys.AV_DEPTH]
    out = warp(td.clone())
    expected = reproject(td[keys.AV_IMAGE], module.net(td[keys.AV_IMAGE]), torch.full((2,), 0.8), T,
                         torch.full((2,), 1.2), 16)
    assert torch.equal(out[keys.AV_WARP], expected) and (expected > 0).any(1).float().mean() > 0.2
    assert out[keys.AV_DEPTH].shape == (2, 1, 32, 32)
    with pytest.raises(ValueError, match="DepthModule reading"):
        ReprojectAgentView(16, keys.AV_IMAGE_NVS, depth=module)


@pytest.mark.slow
def test_depth_learns_from_the_wrist_images_of_real_demonstrations(smoke_run, tmp_path):
    """Trained on three Lift demonstrations' RGB pairs and poses alone, the held-out photometric
    loss over the depth hypotheses falls, and so does the error against the simulator's depth
    (never trained on) on the pixels the wrist camera sees."""
    from synih.data.buffer import load_buffer
    from synih.training.depth_trainer import DepthTrainerConfig, depth_errors, reference_depth, train_depth

    demos = tmp_path / "demos.hdf5"
    demos.write_bytes((smoke_run.data / "lift" / "demos.hdf5").read_bytes())
    with h5py.File(demos, "r") as f:  # RGB only: the file holds no depth of any camera
        assert not any("depth" in k for k in f["data/demo_0/obs"].keys())
    buffer = load_buffer(demos)
    held = buffer.spaced_frames("valid", 24)
    plain = lambda k: held.get(k).as_subclass(torch.Tensor)  # noqa: E731
    reference = reference_depth(demos, held, simulated=True)
    assert reference.shape == (24, 1, 32, 32) and (reference > 0.3).all()

    def errors(net):
        return depth_errors(net, plain(keys.AV_IMAGE), reference, plain(keys.T_AV_IH),
                            plain(keys.fovy_key(keys.AGENTVIEW)).reshape(-1), plain(keys.fovy_key(keys.EYE_IN_HAND)).reshape(-1))

    config = DepthConfig(**TINY_DEPTH, min_depth=0.3, max_depth=2.0)  # Lift's agent camera sees 0.5-2.7 m
    torch.manual_seed(0)
    before = errors(DepthNet(config))
    logged = []
    cfg = DepthTrainerConfig(num_steps=150, batch_size=8, val_every=50, val_frames=48, checkpoint_every=75, log_every=50,
                             volume_pixels=256, neighbours=(-3, 0, 3))
    out = train_depth(buffer, config, cfg, tmp_path / "run", logger=lambda v, s: logged.append((s, v)))
    val = [v["val/volume"] for s, v in logged if "val/volume" in v]
    after = errors(load_depth(out))
    assert before["pixels"] > 1000 and after["pixels"] == before["pixels"]
    assert val[-1] < val[0], val  # the held-out photometric loss falls (measured 0.140, 0.133, 0.129)
    # and the depth comes closer to the simulator's (measured AbsRel 0.64 -> 0.53, delta < 1.25 0.00 -> 0.14)
    assert after["abs_rel"] < 0.9 * before["abs_rel"] and after["delta1"] > before["delta1"] + 0.05, (before, after)
    # resumed from its last checkpoint, the finished run trains nothing more
    assert train_depth(buffer, config, cfg, tmp_path / "run") == out


def _env_has_no_depth(config) -> None:
    from synih.envs import make_env

    env = make_env(config)
    try:
        assert keys.AV_DEPTH not in env.observation_spec.keys(True, True)
    finally:
        env.close()


@pytest.mark.slow
def test_learned_depth_trains_and_synthesizes_with_no_depth_read(smoke_run, tmp_path):
    """``nvs.model.depth=learned``: the depth model trains on the demonstrations (which hold no
    depth), the synthesizer on the agent views it reprojects, and the evaluation's env renders
    no depth (the transform predicts it); results.json records the source and the depth check;
    the policies are the shared ones; the default stays ``sensor``."""
    from synih.artifacts import find
    from synih.envs import EnvConfig
    from synih.transforms import SynthesisFactory

    data = smoke_run.copy_data(tmp_path / "data")
    learned = ("nvs.model.depth=learned", "nvs.model.av_source_size=64", *SMOKE_DEPTH)
    out = train_cli(data, *learned, f"hydra.run.dir={tmp_path / 'run'}")
    assert "[depth] trained the agent view's depth on lift" in out and "by the learned depth" in out
    assert "[policy] trained" not in out and out.count("[policy] reusing") == 2
    res = json.loads((tmp_path / "run" / "results.json").read_text())
    assert res["nvs"]["model"]["depth"] == "learned" and res["errors"] == [] and "depth_noise" not in res
    check = res["nvs"]["depth"]
    assert check["frames"] > 0
    assert 0 < check["abs_rel"] < 10 and 0 <= check["delta1"] <= 1 and check["ms_per_frame"] > 0
    assert check["train_seconds"] > 0 and check["pixels"] > 0
    assert smoke_run.results["nvs"]["model"]["depth"] == "sensor"
    (depth_dir,) = find(tmp_path / "data" / "artifacts", "depth")
    (nvs_dir,) = find(tmp_path / "data" / "artifacts", "nvs", depth_model=depth_dir.name)
    # The env the evaluation built renders no depth; the synthesis transform predicts it.
    env_config = EnvConfig(env_name="Lift", image_size=32, nvs_image_size=64, horizon=4, seed=0)
    _env_has_no_depth(env_config)
    factory = SynthesisFactory(str(nvs_dir / "nvs"), {"name": "ddim", "num_steps": 1}, "cpu", out_hw=(32, 32),
                               depth_dir=str(depth_dir / "depth"))
    from synih.envs import make_env

    env = make_env(env_config)
    try:
        env = env.append_transform(factory())
        td = env.reset()
        assert td[keys.IH_IMAGE].shape == (3, 32, 32) and td[keys.AV_DEPTH].shape == (1, 64, 64)
        assert (td[keys.AV_WARP] > 0).any(0).float().mean() > 0.05
    finally:
        env.close()
    again = train_cli(data, *learned, "stage=nvs", f"hydra.run.dir={tmp_path / 'again'}")
    assert "[nvs] reusing" in again and "[depth] trained" not in again
    metrics = json.loads((tmp_path / "again" / "nvs_metrics.json").read_text())
    assert metrics["depth"] == check  # the check is cached beside the model


def test_depth_source_is_validated_and_the_default_keeps_its_key():
    from conftest import ROOT
    from hydra import compose, initialize_config_dir

    from synih.artifacts import config_hash
    from synih.stages.checks import check_config
    from synih.stages.inputs import nvs_env_settings
    from synih.stages.settings import settings_from
    from synih.stages.synthesizer import model_record, nvs_spec

    def cfg(*overrides):
        with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
            return compose("config", overrides=list(overrides))

    spec = lambda *o: config_hash(nvs_spec(cfg(*o), {"demos": "fp"}))  # noqa: E731
    assert spec() == spec("~nvs.model.depth") != spec("nvs.model.depth=learned")
    synth = lambda *o: settings_from(cfg(*o)).synth  # noqa: E731
    assert model_record(synth())["depth"] == "sensor" and model_record(synth("nvs.model.depth=learned"))["depth"] == "learned"
    assert nvs_env_settings(synth()) == {"nvs_image_size": 128, "nvs_depth": True}
    assert nvs_env_settings(synth("nvs.model.depth=learned")) == {"nvs_image_size": 128}  # the env renders no depth
    for overrides, match in [
        (("nvs.model.depth=stereo",), "nvs.model.depth='stereo': expected one of"),
        (("nvs.model.depth=learned", "nvs.model.av_warp=false"), "needs nvs.model.av_warp=true"),
        (("nvs.model.depth=learned", "depth.train.batch_size=0"), "DepthTrainerConfig.batch_size=0"),
        (("nvs.model.depth=learned", "depth.preset=huge"), "unknown preset 'huge'"),
        (("nvs.model.depth=learned", "eval.depth_noise.sigma_mm=5"), "reads no depth"),
    ]:
        with pytest.raises(ValueError, match=match) as err:
            settings = check_config(cfg(*overrides))
            from synih.stages.evaluation import with_depth_noise

            with_depth_noise(settings.eval, object())
        assert "\n" not in str(err.value)


@pytest.mark.slow
def test_an_rgb_only_lerobot_recording_runs_import_learned_depth_synthesis_and_deploy(smoke_run, tmp_path):
    """A LeRobot dataset with no depth (written here from the smoke demonstrations) is imported,
    the synthesizer trains on its agent views reprojected by the depth learned from them, and the
    dual-view policy runs on a simulated robot that renders no depth."""
    from synih.artifacts import find
    from synih.data.export_lerobot import STATE_NAMES, export_lerobot, image_key
    from synih.data.import_lerobot import LeRobotImportConfig, PoseSource, import_lerobot
    from synih.deploy import DeployLoop
    from synih.envs import EnvConfig
    from synih.envs.sim_robot import SimRobot
    from synih.modules.nvs import NVSModule, load_nvs
    from synih.modules.policy import load_policy
    from synih.transforms import depth_module

    exported = tmp_path / "lerobot"
    export_lerobot(smoke_run.data / "lift" / "demos.hdf5", exported)
    info = json.loads((exported / "meta" / "info.json").read_text())
    assert not any("depth" in k for k in info["features"])
    demos = tmp_path / "data" / "lift" / "demos.hdf5"
    cfg = LeRobotImportConfig(image_key(keys.AGENTVIEW), image_key(keys.EYE_IN_HAND),
                              pose=PoseSource("observation.state", tuple(STATE_NAMES[:7])), size=(32, 32),
                              gripper_key="observation.state", gripper_names=tuple(STATE_NAMES[7:]),
                              env_name="Lift", camera_features=True, action_key="action")
    import_lerobot(exported, None, demos, cfg)
    with h5py.File(demos, "r") as f:
        assert not any(schema.DEPTH_FIELD.name.split("/")[1] in k for k in f["data/demo_0/obs"].keys())
    recording = ("task.env_name=null", "nvs.model.depth=learned", "nvs.model.av_source_size=0", "nvs.train.val_every=0",
                 *SMOKE_DEPTH)
    out = train_cli(f"data.root={tmp_path / 'data'}", *recording, f"hydra.run.dir={tmp_path / 'run'}")
    assert "[depth] trained" in out and "by the learned depth" in out and "deploy it with python -m synih.deploy" in out
    art = tmp_path / "data" / "artifacts"
    (depth_dir,) = find(art, "depth")
    (nvs_dir,) = find(art, "nvs", depth_model=depth_dir.name)
    (policy_dir,) = find(art, "policy", cameras=[keys.AGENTVIEW, keys.EYE_IN_HAND])
    policy = load_policy(policy_dir / "policy", "cpu")
    model = load_nvs(nvs_dir / "nvs")
    robot = SimRobot(EnvConfig(env_name="Lift", image_size=32, horizon=12, seed=0), seed=0)
    assert robot.observe().av_depth is None  # an RGB camera
    loop = DeployLoop(robot, policy, robot.rig, tmp_path / "log", NVSModule(model, num_steps=1, seed=0, out_hw=(32, 32)),
                      rate_hz=None, depth=depth_module(depth_dir / "depth", model.config))
    summary = loop.run(8)
    assert summary.steps == 8 and summary.synthesized > 0 and math.isfinite(summary.mean_ms["policy_ms"])
