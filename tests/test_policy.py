"""Visuomotor policy: encoders, UNet, objectives, TensorDictModule wiring, checkpoints, trainer.

All sizes are tiny (CPU, 2 shared cores); the same code runs at paper width.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest
import torch
from conftest import VIEW_CAMERAS
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import Compose
from torchrl.envs.utils import check_env_specs

from synih import keys
from synih.modules.checkpoint import load_checkpoint, load_extra_state, save_checkpoint
from synih.modules.encoders import ViewEncoder
from synih.modules.normalizer import LinearNormalizer
from synih.modules.policy import FlowMatching, PolicyConfig, VisuomotorPolicy, load_policy
from synih.modules.policy_module import ACTION_CHUNK, PolicyActor, chunk_executor, obs_history_transforms
from synih.modules.resnet import ResNet18
from synih.modules.unet1d import ConditionalUnet1D, SinusoidalEmbedding
from synih.training.policy_trainer import PolicyTrainer, TrainerConfig, checkpoint_policy


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(n)


def tiny_config(views: str = "av_gtih", objective: str = "fmp", **kw) -> PolicyConfig:
    base = dict(
        objective=objective, cameras=VIEW_CAMERAS[views], image_size=(24, 24), action_dim=4, stem_pool=False,
        obs_horizon=2, pred_horizon=8, n_action_steps=4, width=8, feature_dim=16, num_keypoints=8,
        down_dims=(16, 32), time_embed_dim=16, num_inference_steps=4,
    )  # fmt: skip
    base.update(kw)
    return PolicyConfig(**base)


def make_batch(cfg: PolicyConfig, batch: int, seed: int = 0) -> TensorDict:
    """Real-shaped batch; actions are a smooth function of eef_pos (learnable structure)."""
    g = torch.Generator().manual_seed(seed)
    t, (h, w) = cfg.obs_horizon, cfg.image_size
    data = {k: torch.randint(0, 256, (batch, t, 3, h, w), generator=g, dtype=torch.uint8) for k in cfg.image_keys}
    pos = torch.rand(batch, t, 3, generator=g)
    data[keys.EEF_POS] = pos
    data[keys.EEF_QUAT] = torch.nn.functional.normalize(torch.randn(batch, t, 4, generator=g), dim=-1)
    data[keys.GRIPPER_QPOS] = torch.rand(batch, t, 2, generator=g) * 0.04
    phase = torch.linspace(0, 1, cfg.pred_horizon)[None, :, None]
    base = pos[:, -1:, :1].expand(batch, cfg.pred_horizon, cfg.action_dim)
    data[keys.ACTION] = torch.sin(3 * base + phase * torch.arange(1, cfg.action_dim + 1)) * 0.8
    return TensorDict(data, batch_size=[batch])


def fitted_policy(cfg: PolicyConfig, batch: TensorDict) -> VisuomotorPolicy:
    return VisuomotorPolicy(cfg).fit_normalizers(batch)


# --- building blocks ---------------------------------------------------------------------------


def test_resnet18_full_width_matches_resnet18_parameter_count():
    # torchvision's resnet18 has 11,689,512 parameters, 513,000 of them in the fc head; GroupNorm
    # has the same affine parameters as BatchNorm, so the trunk must have 11,176,512.
    assert sum(p.numel() for p in ResNet18(64).parameters()) == 11_176_512
    assert ResNet18(16)(torch.zeros(1, 3, 76, 76)).shape == (1, 128, 3, 3) and ResNet18(16).output_size(76) == 3
    assert ResNet18(8, stem_pool=False)(torch.zeros(1, 3, 58, 58)).shape == (1, 64, 4, 4)
    assert ResNet18(8, stem_pool=False).output_size(58) == 4
    assert not any(isinstance(m, nn.BatchNorm2d) for m in ResNet18(16).modules())


def test_view_encoder_crops_random_in_train_center_in_eval():
    enc = ViewEncoder((20, 20), crop_ratio=0.9, width=8, feature_dim=8, pool="avg")
    assert enc.crop == (18, 18)
    img = torch.arange(20 * 20, dtype=torch.int64).reshape(1, 1, 20, 20).expand(64, 3, 20, 20)
    enc.train()
    crops = enc.crop_images(img)
    assert crops.shape == (64, 3, 18, 18)
    assert len({int(c[0, 0, 0]) for c in crops}) > 1  # per-image offsets
    for c in crops[:8]:  # each crop is a contiguous window of the source
        top, left = divmod(int(c[0, 0, 0]), 20)
        assert torch.equal(c, img[0, :, top : top + 18, left : left + 18])
    enc.eval()
    assert torch.equal(enc.crop_images(img)[0], img[0, :, 1:19, 1:19])
    with pytest.raises(ValueError, match="uint8"):
        enc(torch.zeros(2, 3, 20, 20))
    with pytest.raises(ValueError, match="1x1 feature map"):
        ViewEncoder((32, 32), width=8)  # crop 29 -> 1x1: keypoints would carry no image information


def test_normalizer_maps_range_to_unit_and_inverts():
    x = torch.tensor([[0.0, -2.0, 5.0], [1.0, 2.0, 5.0], [0.5, 0.0, 5.0]])
    norm = LinearNormalizer(3)
    with pytest.raises(RuntimeError, match="before fit"):
        norm(x)
    y = norm.fit(x)(x)
    assert torch.allclose(y[:, :2].amin(0), torch.tensor([-1.0, -1.0]))
    assert torch.allclose(y[:, :2].amax(0), torch.tensor([1.0, 1.0]))
    assert torch.allclose(y[:, 2], torch.zeros(3))  # constant dim: centered, not divided by ~0
    assert torch.allclose(norm.unnormalize(y), x)
    assert set(norm.state_dict()) == {"scale", "offset", "fitted"}


def test_unet_rejects_horizon_not_divisible_and_keeps_shape():
    net = ConditionalUnet1D(3, 5, down_dims=(16, 32, 64), time_embed_dim=8)
    assert net(torch.zeros(2, 8, 3), torch.tensor([1.0, 2.0]), torch.zeros(2, 5)).shape == (2, 8, 3)
    with pytest.raises(ValueError, match="divisible by 4"):
        net(torch.zeros(2, 6, 3), torch.tensor([1.0, 2.0]), torch.zeros(2, 5))


# --- the policy --------------------------------------------------------------------------------


@pytest.mark.parametrize("objective", ["fmp", "dp"])
@pytest.mark.parametrize("views", ["av", "av_gtih"])
def test_policy_shapes_per_view_config_and_backbone(views, objective):
    cfg = tiny_config(views, objective)
    batch = make_batch(cfg, 3)
    policy = fitted_policy(cfg, batch)
    assert list(policy.encoder.views) == list(VIEW_CAMERAS[views])
    loss = policy.compute_loss(batch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    policy.eval()
    chunk = policy.predict_action(batch.exclude(keys.ACTION))
    assert chunk.shape == (3, cfg.pred_horizon, cfg.action_dim)
    out = PolicyActor(policy)(batch.exclude(keys.ACTION))
    assert out[ACTION_CHUNK].shape == (3, cfg.n_action_steps, cfg.action_dim)
    if views == "av":  # the AV-only policy never reads the in-hand key
        assert keys.IH_IMAGE not in PolicyActor(policy).in_keys
    else:
        with pytest.raises(KeyError, match="robot0_eye_in_hand"):
            policy.predict_action(batch.exclude(keys.IH_IMAGE))


@pytest.mark.parametrize("objective", ["fmp", "dp"])
def test_loss_decreases_on_fixed_batch(objective):
    cfg = tiny_config("av_gtih", objective)
    batch = make_batch(cfg, 8)
    policy = fitted_policy(cfg, batch)

    def fixed_noise_loss():
        policy.eval()
        with torch.no_grad():
            losses = [policy.compute_loss(batch, generator=torch.Generator().manual_seed(s)).item() for s in range(4)]
        return sum(losses) / len(losses)

    before = fixed_noise_loss()
    policy.train()
    opt = torch.optim.AdamW(policy.parameters(), lr=5e-3)
    for _ in range(90):
        loss = policy.compute_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = fixed_noise_loss()
    assert after < 0.8 * before, (before, after)  # measured ~0.5 (fmp), ~0.6 (dp)


class _TinyVelocity(nn.Module):
    """Condition-free MLP velocity field for [B, 1, 1] samples."""

    def __init__(self):
        super().__init__()
        self.embed = SinusoidalEmbedding(16)
        self.net = nn.Sequential(nn.Linear(17, 128), nn.SiLU(), nn.Linear(128, 128), nn.SiLU(), nn.Linear(128, 1))

    def forward(self, x, t, cond):
        assert cond is None
        return self.net(torch.cat([x.flatten(1), self.embed(t)], -1)).view_as(x)


@pytest.mark.parametrize("integrator", ["euler", "midpoint"])
def test_flow_matching_sampler_produces_both_modes_of_bimodal_toy(integrator):
    torch.manual_seed(0)
    fm = FlowMatching(num_inference_steps=20, integrator=integrator)
    net = _TinyVelocity()
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(1200):
        sign = torch.randint(0, 2, (256, 1, 1)).float() * 2 - 1
        x1 = sign + 0.05 * torch.randn(256, 1, 1)
        loss = fm.loss(net, x1, None)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        x = fm.sample(net, torch.randn(2000, 1, 1, generator=torch.Generator().manual_seed(0)), None).flatten()
    pos, neg = ((x - 1).abs() < 0.3).float().mean(), ((x + 1).abs() < 0.3).float().mean()
    assert 0.35 < pos < 0.65 and 0.35 < neg < 0.65, (pos, neg)
    assert (x.abs() < 0.5).float().mean() < 0.05  # not collapsed onto the mean


@pytest.mark.parametrize("objective", ["fmp", "dp"])
def test_checkpoint_round_trip_reproduces_actions_exactly(tmp_path, objective):
    cfg = tiny_config("av_gtih", objective)
    batch = make_batch(cfg, 2)
    policy = fitted_policy(cfg, batch)
    policy.compute_loss(batch).backward()
    torch.optim.SGD(policy.parameters(), lr=0.1).step()  # weights differ from a fresh init
    save_checkpoint(tmp_path / "policy", policy, cfg.to_dict())
    loaded = load_policy(tmp_path / "policy")
    assert loaded.config == cfg and bool(loaded.action_normalizer.fitted)
    obs = batch.exclude(keys.ACTION)
    policy.eval()
    a = policy.predict_action(obs, generator=torch.Generator().manual_seed(7))
    b = loaded.predict_action(obs, generator=torch.Generator().manual_seed(7))
    c = loaded.predict_action(obs, generator=torch.Generator().manual_seed(8))
    assert torch.equal(a, b) and not torch.equal(a, c)
    actor = PolicyActor(loaded, seed=3)
    first = actor(obs.clone())[ACTION_CHUNK]
    actor.set_seed(3)
    assert torch.equal(first, actor(obs.clone())[ACTION_CHUNK])  # eval repeats reproduce


def test_checkpoint_is_replaced_whole_and_keeps_extra_state(tmp_path):
    d = tmp_path / "ck"
    save_checkpoint(d, {"w": torch.zeros(2)}, {"v": 1})
    extra = {"step": 5, "state": {0: {"m": torch.ones(3)}}, "betas": (0.9, 0.99), "rng": torch.get_rng_state()}
    save_checkpoint(d, {"w": torch.ones(2)}, {"v": 2}, extra)
    state, config = load_checkpoint(d)
    assert torch.equal(state["w"], torch.ones(2)) and config == {"v": 2}
    back = load_extra_state(d)
    assert back["step"] == 5 and back["betas"] == (0.9, 0.99) and torch.equal(back["state"][0]["m"], torch.ones(3))
    assert [p.name for p in tmp_path.iterdir()] == ["ck"]  # no temp/old leftovers
    # a crash between moving the old version aside and renaming the new one in: the old one loads
    d.rename(tmp_path / ".ck.old-deadbeef")
    assert torch.equal(load_checkpoint(d)[0]["w"], torch.ones(2))
    (tmp_path / ".ck.old-deadbeef").rename(d)
    (d / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="unreadable"):
        load_checkpoint(d)


def test_dual_view_policy_accepts_in_hand_image_written_by_another_module():
    """av_gtih and av_synih are the same policy: whoever writes keys.IH_IMAGE, it just runs."""
    cfg = tiny_config("av_gtih")
    batch = make_batch(cfg, 2)
    policy = fitted_policy(cfg, batch).eval()
    actor = PolicyActor(policy, seed=0)
    rendered = batch.exclude(keys.ACTION)
    real = actor(rendered.clone())[ACTION_CHUNK]
    # a stand-in synthesizer (any TensorDictModule writing the same key: here a flipped AV image)
    synth = TensorDictModule(lambda av: av.flip(-1), in_keys=[keys.AV_IMAGE], out_keys=[keys.IH_IMAGE])
    pipeline = TensorDictSequential(synth, actor)
    actor.set_seed(0)
    synthesized = pipeline(rendered.exclude(keys.IH_IMAGE))
    assert synthesized[ACTION_CHUNK].shape == real.shape
    assert torch.equal(synthesized[keys.IH_IMAGE], rendered[keys.AV_IMAGE].flip(-1))
    assert not torch.equal(synthesized[ACTION_CHUNK], real)  # the IH input is really used


class _CountingEnv(EnvBase):
    """A tiny env with the policy's observation keys; counts base steps (CPU, no simulator)."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__(batch_size=[])
        h, w = cfg.image_size
        obs = {k: Bounded(0, 255, shape=(3, h, w), dtype=torch.uint8) for k in cfg.image_keys}
        obs.update({k: Unbounded(shape=(d,)) for k, d in ((keys.EEF_POS, 3), (keys.EEF_QUAT, 4), (keys.GRIPPER_QPOS, 2))})
        self.observation_spec = Composite(obs)
        self.action_spec = Bounded(-1, 1, shape=(cfg.action_dim,))
        self.reward_spec = Unbounded(shape=(1,))
        self.steps = 0

    def _obs(self):
        td = self.observation_spec.rand()
        td[keys.EEF_POS] = torch.full((3,), float(self.steps))  # frame index, to check the history
        return td

    def _reset(self, td):
        self.steps = 0
        return self._obs().update({"done": torch.tensor([False]), "terminated": torch.tensor([False])})

    def _step(self, td):
        assert td[keys.ACTION].shape == self.action_spec.shape
        self.steps += 1
        out = self._obs()
        return out.update({"reward": torch.ones(1), "done": torch.tensor([False]), "terminated": torch.tensor([False])})

    def _set_seed(self, seed):
        return seed


def test_env_runs_n_action_steps_per_query_with_catframes_history():
    cfg = tiny_config("av_gtih")
    policy = fitted_policy(cfg, make_batch(cfg, 4)).eval()
    base = _CountingEnv(cfg)
    env = TransformedEnv(base, Compose(obs_history_transforms(cfg), chunk_executor()))
    check_env_specs(env, seed=0)
    td = env.reset()
    assert td[keys.AV_IMAGE].shape == (cfg.obs_horizon, 3, *cfg.image_size)
    assert torch.equal(td[keys.EEF_POS][:, 0], torch.zeros(cfg.obs_horizon))  # padded with the first frame
    rollout = env.rollout(3, PolicyActor(policy))
    assert base.steps == 3 * cfg.n_action_steps
    assert rollout[ACTION_CHUNK].shape == (3, cfg.n_action_steps, cfg.action_dim)
    last = rollout[-1]["next", keys.EEF_POS][:, 0]
    assert torch.equal(last, torch.tensor([base.steps - 1.0, base.steps]))  # newest frames, oldest first
    assert torch.equal(rollout["next", "reward"][:, 0], torch.full((3,), float(cfg.n_action_steps)))


# --- the trainer -------------------------------------------------------------------------------


def _trainer_setup(tmp_path, name, num_steps=6):
    torch.manual_seed(0)
    cfg = tiny_config("av_gtih")
    batches = [make_batch(cfg, 4, seed=i) for i in range(num_steps)]
    policy = fitted_policy(cfg, batches[0])
    tcfg = TrainerConfig(num_steps=num_steps, lr=1e-3, warmup_steps=2, checkpoint_every=3, val_every=3, log_every=1)
    return cfg, batches, policy, tcfg, tmp_path / name


class _Killed(Exception):
    pass


def _killed_after(batches, n):
    for i, b in enumerate(batches):
        if i == n:
            raise _Killed
        yield b


def test_trainer_resumes_after_kill_with_identical_result(tmp_path):
    cfg, batches, policy, tcfg, run = _trainer_setup(tmp_path, "straight")
    logs = []
    straight = PolicyTrainer(policy, tcfg, run, logger=lambda s, step: logs.append((step, s)))
    ema_policy = straight.fit(iter(batches), val_batches=batches[:1])
    assert straight.step == 6 and not ema_policy.training
    assert {"train/loss", "train/lr", "train/samples_per_s"} <= set(logs[0][1]) and any("val/loss" in s for _, s in logs)
    assert [p.name for p in straight.checkpoints()] == ["step_00000003", "step_00000006"]

    _, _, policy2, _, run2 = _trainer_setup(tmp_path, "killed")
    with pytest.raises(_Killed):  # dies during step 5, after the step-3 checkpoint
        PolicyTrainer(policy2, tcfg, run2).fit(_killed_after(batches, 4))
    _, _, fresh, _, _ = _trainer_setup(tmp_path, "unused")
    resumed = PolicyTrainer(fresh, tcfg, run2)
    assert resumed.step == 3 and resumed.scheduler.last_epoch == 3 and resumed.ema.optimization_step == 3
    resumed.fit(iter(batches[resumed.step :]))
    assert resumed.step == 6
    for (k, a), b in zip(straight.policy.state_dict().items(), resumed.policy.state_dict().values()):
        assert torch.equal(a, b), k
    for a, b in zip(straight.ema.shadow_params, resumed.ema.shadow_params):
        assert torch.equal(a, b)
    # the evaluation artifact holds the EMA weights and loads on its own
    loaded = load_policy(run2 / "policy")
    assert all(torch.equal(a, b) for a, b in zip(loaded.parameters(), resumed.ema.shadow_params))


def test_resume_skips_a_damaged_newest_checkpoint(tmp_path, caplog):
    cfg, batches, policy, tcfg, run = _trainer_setup(tmp_path, "run")
    PolicyTrainer(policy, tcfg, run).fit(iter(batches))
    newest = run / "checkpoints" / "step_00000006" / "model.safetensors"
    newest.write_bytes(b"")  # weights lost in a crash, config.json intact
    _, _, fresh, _, _ = _trainer_setup(tmp_path, "unused")
    with caplog.at_level("WARNING"):
        resumed = PolicyTrainer(fresh, tcfg, run)
    assert resumed.step == 3  # one checkpoint interval lost, not the run
    assert "skipping damaged checkpoint" in caplog.text and "step_00000006" in caplog.text


def test_checkpoint_policy_is_the_ema_policy_of_that_step(tmp_path):
    cfg, batches, policy, tcfg, run = _trainer_setup(tmp_path, "run")
    tcfg.keep_checkpoints = 5
    trainer = PolicyTrainer(policy, tcfg, run)
    with pytest.raises(_Killed):  # stop after step 3 (and its checkpoint)
        trainer.fit(_killed_after(batches, 3))
    at_3 = trainer.eval_policy()
    trainer.fit(iter(batches[3:]))
    steps = [p.name for p in trainer.checkpoints()]
    assert steps == ["step_00000003", "step_00000006"]
    first, last = (checkpoint_policy(p) for p in trainer.checkpoints())
    assert not first.training and not last.training
    for name, a in at_3.state_dict().items():  # weights and normalizers of step 3, EMA applied
        assert torch.equal(a, first.state_dict()[name]), name
    published = load_policy(run / "policy")  # what the last step published
    for name, a in published.state_dict().items():
        assert torch.equal(a, last.state_dict()[name]), name
    assert not all(torch.equal(a, b) for a, b in zip(first.parameters(), last.parameters()))


def test_trainer_refuses_unfitted_policy(tmp_path):
    with pytest.raises(ValueError, match="fit_normalizers"):
        PolicyTrainer(VisuomotorPolicy(tiny_config()), TrainerConfig(num_steps=1), tmp_path)


def test_policy_config_validates():
    with pytest.raises(ValueError, match="pred_horizon"):
        tiny_config(pred_horizon=6, down_dims=(16, 32, 64))
    with pytest.raises(ValueError, match="objective"):
        tiny_config(objective="gan")
    with pytest.raises(ValueError, match="cameras"):
        tiny_config(cameras=("wrist",))
    assert math.isclose(PolicyConfig.from_dict(tiny_config().to_dict()).crop_ratio, 0.9)


def _ddp_worker(rank: int, world: int, tmp: str) -> None:
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{tmp}/rendezvous", rank=rank, world_size=world)
    torch.manual_seed(0)  # same init on every rank (DDP also broadcasts rank 0's weights)
    cfg = tiny_config("av_gtih")
    policy = fitted_policy(cfg, make_batch(cfg, 4))
    batches = [make_batch(cfg, 2, seed=100 * rank + i) for i in range(2)]  # each rank its own data
    tcfg = TrainerConfig(num_steps=2, lr=1e-3, warmup_steps=0, checkpoint_every=2, log_every=1)
    trainer = PolicyTrainer(policy, tcfg, f"{tmp}/run")
    trainer.fit(iter(batches))
    flat = torch.cat([p.detach().flatten() for p in trainer.policy.parameters()])
    gathered = [torch.zeros_like(flat) for _ in range(world)]
    dist.all_gather(gathered, flat)
    result = {"same": all(torch.equal(gathered[0], g) for g in gathered), "step": trainer.step}
    Path(f"{tmp}/rank{rank}.json").write_text(json.dumps(result))
    dist.barrier()
    # Leave without tearing down gloo: its teardown at interpreter exit can hang a rank (seen on
    # this 2-core machine); both ranks are past the barrier, so nothing is lost.
    os._exit(0)


@pytest.mark.slow  # two spawned processes importing torch: ~45 s on the shared 2-core machine
def test_trainer_ddp_gloo_two_processes_keeps_ranks_in_sync(tmp_path):
    import torch.multiprocessing as mp

    mp.spawn(_ddp_worker, args=(2, str(tmp_path)), nprocs=2, join=True)
    for rank in range(2):
        out = json.loads((tmp_path / f"rank{rank}.json").read_text())
        assert out["same"] and out["step"] == 2
    assert [p.name for p in (tmp_path / "run" / "checkpoints").iterdir()] == ["step_00000002"]
    assert (tmp_path / "run" / "policy" / "model.safetensors").is_file()
