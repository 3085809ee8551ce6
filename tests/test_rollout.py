"""Closed-loop evaluation: a tiny untrained policy through the real Lift env at 32 px."""

from __future__ import annotations

import dataclasses
import functools
import os
import signal
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import VIEW_CAMERAS, tiny_policy
from tensordict import TensorDict

from synih import keys
from synih.envs import EnvConfig, RobosuiteEnv, make_env
from synih.modules.policy import PolicyConfig
from synih.modules.policy_module import ACTION_CHUNK, PolicyActor
from synih.rollout import evaluate_policy, first_episode_success, make_eval_env, run_trial, trial_seed


def env_config(views: str = "av_gtih") -> EnvConfig:
    cams = keys.CAMERAS if views != "av" else (keys.AGENTVIEW,)
    return EnvConfig("Lift", image_size=32, render_cameras=cams, horizon=400, seed=0)


def tiny_diffusion():
    """A stochastic synthesizer (2 DDIM steps, eta 1): its output depends on its sampling noise."""
    from zeronvs_fixture import tiny_config

    from synih.modules.nvs import NVSConfig, NVSModel, NVSModule
    from synih.transforms import SynthesizeInHand

    torch.manual_seed(0)
    cfg = NVSConfig(**{**tiny_config().to_dict(), "latent": "pixel", "image_size": 16, "unet_channels": (32, 64),
                       "unet_attention": (False, True)})
    return SynthesizeInHand(NVSModule(NVSModel(cfg), num_steps=2, guidance_scale=1.0, eta=1.0))


def tiny_regressor():
    """A deterministic synthesizer (objective regression): its output is a function of its input."""
    from zeronvs_fixture import tiny_config

    from synih.modules.nvs import NVSConfig, NVSModel, NVSModule
    from synih.transforms import SynthesizeInHand

    torch.manual_seed(0)
    cfg = NVSConfig(**{**tiny_config().to_dict(), "latent": "pixel", "image_size": 16, "unet_channels": (32, 64),
                       "unet_attention": (False, True), "objective": "regression"})
    return SynthesizeInHand(NVSModule(NVSModel(cfg)))


def test_synthesis_runs_once_per_query_on_the_window_and_reuses_repeated_frames():
    policy, synth = tiny_policy("av_synih"), tiny_regressor()  # obs_horizon 2, 4 env steps per query
    env = make_eval_env(policy, make_env(EnvConfig("Lift", image_size=32, render_cameras=(keys.AGENTVIEW,), horizon=8)),
                        lambda: synth)
    try:
        rollout = run_trial(env, PolicyActor(policy), seed=3, repeat=0, queries=2)
    finally:
        env.close()
    # reset + 2 queries, 2 frames each; the reset window repeats its one frame: 1 + 2 + 2 synthesized
    assert (synth.frames, synth.served) == (5, 6)
    inputs = [keys.AV_IMAGE, keys.T_AV_IH, keys.fovy_key(keys.AGENTVIEW)]
    for td in (rollout[0], rollout[1], rollout[1]["next"]):  # the windows the queries (and the last step) read
        assert td[keys.T_AV_IH].shape == (2, 4, 4) and td[keys.IH_IMAGE].shape == (2, 3, 32, 32)
        alone = synth.module(td.select(*inputs).clone()).get(keys.IH_IMAGE)  # synthesized on its own
        assert (td[keys.IH_IMAGE].int() - alone.int()).abs().max() <= 1
    assert not torch.equal(rollout[1][keys.IH_IMAGE][0], rollout[1][keys.IH_IMAGE][1])  # two env steps, two views


def test_a_reprojecting_synthesizer_reads_the_window_of_the_agent_view_drawn_in_the_wrist_camera():
    """Compose(PerturbPose, ReprojectAgentView, SynthesizeInHand): the pose is perturbed at every
    env step, the agent view is reprojected and synthesized once per query on the stacked window
    ([obs_horizon, ...], what the policy reads), from the depth the env renders."""
    from torchrl.envs.transforms import Compose
    from zeronvs_fixture import tiny_config

    from synih.modules.nvs import NVSConfig, NVSModel, NVSModule
    from synih.transforms import PerturbPose, ReprojectAgentView, SynthesizeInHand

    torch.manual_seed(0)
    cfg = NVSConfig(**{**tiny_config().to_dict(), "latent": "pixel", "image_size": 16, "unet_channels": (32, 64),
                       "unet_attention": (False, True), "objective": "regression", "av_warp": True})
    module = NVSModule(NVSModel(cfg), in_keys=(keys.AV_WARP, keys.T_AV_IH, keys.fovy_key(keys.AGENTVIEW)), out_hw=(32, 32))
    synth, policy = SynthesizeInHand(module), tiny_policy("av_synih")
    source = Compose(PerturbPose(0.0, 0.0), Compose(ReprojectAgentView(16), synth))
    base = make_env(EnvConfig("Lift", image_size=32, render_cameras=(keys.AGENTVIEW,), horizon=8, nvs_depth=True))
    env = make_eval_env(policy, base, lambda: source)
    try:
        rollout = run_trial(env, PolicyActor(policy), seed=3, repeat=0, queries=2)
    finally:
        env.close()
    assert synth.frames == 5  # as without the reprojection: reset + 2 queries x 2 frames, the reset's repeated
    for td in (rollout[0], rollout[1]):
        assert td[keys.AV_WARP].shape == (2, 3, 16, 16) and td[keys.IH_IMAGE].shape == (2, 3, 32, 32)
        assert td[keys.AV_WARP].float().mean() > 10  # the scene, not an empty image
        alone = synth.module(td.select(keys.AV_WARP, keys.T_AV_IH, keys.fovy_key(keys.AGENTVIEW)).clone())
        assert (td[keys.IH_IMAGE].int() - alone.get(keys.IH_IMAGE).int()).abs().max() <= 1


def test_evaluate_policy_returns_a_seed_by_repeat_array_of_outcomes():
    out = evaluate_policy(tiny_policy(), env_config(), seeds=[0, 3], repeats=2, max_steps=6)
    assert out.success.shape == (2, 2) and out.success.dtype == np.int64
    assert not np.ma.getmaskarray(out.success).any() and out.errors == [] and out.videos == []
    assert set(np.unique(out.success.filled(-1))) <= {0, 1}
    with pytest.raises(ValueError, match="image_size"):
        evaluate_policy(tiny_policy(), EnvConfig("Lift", image_size=48), seeds=[0], max_steps=4)
    with pytest.raises(ValueError, match="seeds"):
        evaluate_policy(tiny_policy(), env_config(), seeds=[1, 1], max_steps=4)


def test_trial_is_reproducible_and_repeats_differ_only_in_policy_noise():
    policy = tiny_policy()
    env = make_eval_env(policy, make_env(env_config()))
    try:
        actor = PolicyActor(policy)
        a = run_trial(env, actor, seed=5, repeat=0, queries=3)
        run_trial(env, actor, seed=9, repeat=0, queries=2)  # something else in between
        b = run_trial(env, actor, seed=5, repeat=0, queries=3)
        c = run_trial(env, actor, seed=5, repeat=1, queries=3)
        other = run_trial(env, actor, seed=6, repeat=0, queries=1)
    finally:
        env.close()
    assert a.batch_size == (3,) and a[ACTION_CHUNK].shape == (3, 4, 7)
    assert torch.equal(a[ACTION_CHUNK], b[ACTION_CHUNK])
    assert torch.equal(a["next", keys.AV_IMAGE], b["next", keys.AV_IMAGE])  # same closed-loop trajectory
    assert torch.equal(a[0][keys.AV_IMAGE], c[0][keys.AV_IMAGE])  # same initial state ...
    assert not torch.equal(a[ACTION_CHUNK][0], c[ACTION_CHUNK][0])  # ... other noise
    assert not torch.equal(a[0][keys.AV_IMAGE], other[0][keys.AV_IMAGE])  # another seed: another state
    assert len({trial_seed(s, r) for s in range(50) for r in range(5)}) == 250


def test_dual_view_policy_on_agentview_only_env_fails_naming_the_in_hand_key():
    env = make_env(env_config("av"))
    try:
        with pytest.raises(ValueError, match="robot0_eye_in_hand"):
            make_eval_env(tiny_policy("av_gtih"), env)
        make_eval_env(tiny_policy("av"), env)  # the AV-only policy runs without it
    finally:
        env.close()


def test_success_is_read_from_the_first_episode_only():
    # env 0: success at step 1; env 1: truncated at step 1, then a later (auto-reset) success;
    # env 2: never done
    done = torch.tensor([[0, 1, 0], [0, 1, 1], [0, 0, 0]], dtype=torch.bool)[..., None]
    term = torch.tensor([[0, 1, 0], [0, 0, 1], [0, 0, 0]], dtype=torch.bool)[..., None]
    td = TensorDict({"next": {"done": done, "terminated": term}}, batch_size=[3, 3])
    assert first_episode_success(td).tolist() == [True, False, False]
    assert bool(first_episode_success(td[0])) is True


# --- training from a demo buffer ----------------------------------------------------------------


@pytest.fixture(scope="module")
def lift_buffer(tmp_path_factory):
    from synih.data import load_buffer
    from synih.data.collect import collect_demos

    path = tmp_path_factory.mktemp("data") / "lift" / "demos.hdf5"
    collect_demos("Lift", path, num_demos=2, image_size=32, workers=0, horizon=80, val_ratio=0.5, progress=False)
    return load_buffer(path)


def test_train_policy_fits_stats_trains_resumes_and_returns_the_ema_policy(lift_buffer, tmp_path):
    from synih.modules.policy import load_policy
    from synih.training.policy_run import train_policy
    from synih.training.policy_trainer import TrainerConfig

    cfg = dataclasses.replace(tiny_policy().config, cameras=VIEW_CAMERAS["av"])
    tcfg = TrainerConfig(num_steps=4, warmup_steps=1, checkpoint_every=2, val_every=2, log_every=1)
    logs = []
    out = train_policy(lift_buffer, cfg, tcfg, tmp_path / "run", logger=lambda s, step: logs.append(step), batch_size=4)
    policy = load_policy(out)
    assert out == tmp_path / "run" / "policy" and policy.config.cameras == (keys.AGENTVIEW,)
    stats = lift_buffer.stats()
    ends = policy.action_normalizer.unnormalize(torch.tensor([[-1.0] * 7, [1.0] * 7]))
    span = stats["max"][keys.ACTION] - stats["min"][keys.ACTION]
    moving = span > 1e-3  # a constant action dim (the gripper is only centered) has no range to match
    assert torch.allclose(ends[0][moving], stats["min"][keys.ACTION][moving], atol=1e-5)
    assert torch.allclose(ends[1][moving], stats["max"][keys.ACTION][moving], atol=1e-5)
    assert logs and max(logs) == 4
    logs.clear()
    assert train_policy(lift_buffer, cfg, tcfg, tmp_path / "run", logger=lambda s, step: logs.append(step)) == out
    assert logs == []  # finished run: resumed at step 4, nothing retrained
    with pytest.raises(ValueError, match="image_size"):
        bad = PolicyConfig(**{**cfg.to_dict(), "image_size": (48, 48)})
        train_policy(lift_buffer, bad, tcfg, tmp_path / "bad")


@pytest.mark.slow
def test_one_parallel_env_reseeded_per_worker_matches_sequential_trials_exactly():
    """workers > 1: one ParallelEnv for every batch, each worker reseeded per trial, one noise
    generator per row = workers = 1, whatever the workers ran before (here: the swapped batch)."""
    import dataclasses
    import functools

    from torchrl.envs import ParallelEnv

    from synih.rollout import run_batch

    policy, cfg, trials = tiny_policy(), dataclasses.replace(env_config(), horizon=8), [(4, 0), (7, 1)]
    env = make_eval_env(policy, make_env(cfg))
    try:
        actor = PolicyActor(policy)
        sequential = [run_trial(env, actor, s, r, queries=2) for s, r in trials]
    finally:
        env.close()
    penv = make_eval_env(policy, ParallelEnv(2, functools.partial(make_env, cfg), mp_start_method="spawn"))
    try:
        first = run_batch(penv, policy, trials, queries=2)
        swapped = run_batch(penv, policy, trials[::-1], queries=2)
    finally:
        penv.close()
    for i in range(2):
        for parallel in (first[i], swapped[1 - i]):
            assert torch.equal(parallel[ACTION_CHUNK], sequential[i][ACTION_CHUNK])
            assert torch.equal(parallel["next", keys.AV_IMAGE], sequential[i]["next", keys.AV_IMAGE])
    assert not torch.equal(first[0][keys.AV_IMAGE], first[1][keys.AV_IMAGE])


# --- crashed eval workers -------------------------------------------------------------------------
# A Lift env whose outcome is known from its seed (odd seeds succeed at their 3rd env step), and
# whose worker process kills itself (SIGKILL, as the OOM killer would) at the 2nd step of the
# seeds in `crash_seeds`: every time, or only the first time (`once`, remembered in `marker_dir`).


class ScriptedOutcomeLift(RobosuiteEnv):
    def __init__(self, config, crash_seeds=(), marker_dir=None, once=True):
        super().__init__(config)
        self.crash_seeds, self.marker_dir, self.once, self.trial = set(crash_seeds), marker_dir, once, None

    def _set_seed(self, seed):
        self.trial = seed
        super()._set_seed(seed)

    def _step(self, tensordict):
        out = super()._step(tensordict)
        if self.trial in self.crash_seeds and self._elapsed == 2:
            marker = Path(self.marker_dir) / f"crashed_{self.trial}"
            if not (self.once and marker.exists()):
                marker.touch()
                os.kill(os.getpid(), signal.SIGKILL)
        if self.trial % 2 == 1 and self._elapsed >= 3:
            for key in ("terminated", "done"):
                out[key] = torch.ones_like(out[key])
        return out


def scripted_lift(config, **kw):
    return ScriptedOutcomeLift(config, **kw)


class NoiseOutcomeLift(RobosuiteEnv):
    """Succeeds at its 3rd env step when the trial's first action has a positive x command: the
    outcome depends on the seed's initial state and the trial's policy noise, and trials end at
    different times (3 steps or the step limit), so a trial queue interleaves them."""

    def _reset(self, tensordict=None, **kwargs):
        self.first = None
        return super()._reset(tensordict, **kwargs)

    def _step(self, tensordict):
        out = super()._step(tensordict)
        if self.first is None:
            self.first = float(tensordict[keys.ACTION][0])
        if self._elapsed >= 3 and self.first > 0:
            for key in ("terminated", "done"):
                out[key] = torch.ones_like(out[key])
        return out


def noise_outcome_lift(config):
    return NoiseOutcomeLift(config)


@pytest.mark.slow
@pytest.mark.parametrize("views", ["av_gtih", "av_synih"])
def test_trial_queue_gives_every_trial_the_outcome_it_has_alone(views):
    """workers=2 runs a trial queue (a worker whose trial ends takes the next at once): each of the
    10 trials, of different lengths, ends as it does with workers=1; with synthesis, the rows of
    finished or idle workers are not synthesized."""
    policy = tiny_policy(views)
    cfg = env_config() if views == "av_gtih" else EnvConfig("Lift", image_size=32, render_cameras=(keys.AGENTVIEW,))
    factory = tiny_diffusion if views == "av_synih" else None  # stochastic: its noise must not depend on batching
    seeds = [0, 1, 2, 3, 4]
    threads = torch.get_num_threads()
    torch.set_num_threads(2)  # not torchrl's import-time count, which its ParallelEnv restores on close
    try:
        queued = evaluate_policy(policy, cfg, seeds, repeats=2, max_steps=8, workers=2, env_fn=noise_outcome_lift,
                                 in_hand_transform_factory=factory)
        assert torch.get_num_threads() == 2  # the ParallelEnv left this process's thread count alone
    finally:
        torch.set_num_threads(threads)
    serial = evaluate_policy(policy, cfg, seeds, repeats=2, max_steps=8, workers=1, env_fn=noise_outcome_lift,
                             in_hand_transform_factory=factory)
    assert queued.errors == [] and serial.errors == []
    assert queued.success.tolist() == serial.success.tolist()
    assert 0 < int(serial.success.sum()) < 10  # both outcomes occur: the comparison can fail


@pytest.mark.slow
def test_a_killed_worker_is_replaced_and_its_trials_rerun(tmp_path):
    policy, cfg, seeds = tiny_policy(), env_config(), [0, 1, 2]
    fn = functools.partial(scripted_lift, crash_seeds={1}, marker_dir=str(tmp_path))
    # seeds 0, 1 are recorded (on a ParallelEnv of 2 workers), seed 2 runs alone (in-process)
    out = evaluate_policy(policy, cfg, seeds, max_steps=8, workers=2, env_fn=fn, videos=2, video_dir=tmp_path / "v")
    assert (tmp_path / "crashed_1").exists()  # the worker running seed 1 was killed mid-trial
    assert out.errors == [] and not np.ma.getmaskarray(out.success).any()  # every trial present
    assert out.success.tolist() == [[0], [1], [0]]  # the outcomes of complete rollouts
    from synih.video import read_mp4

    lengths = [len(read_mp4(p)) for p in out.videos]  # the re-run's frames only, from reset to done
    assert [p.name for p in out.videos] == ["seed0_repeat0.mp4", "seed1_repeat0.mp4"] and lengths == [8 + 1, 3 + 1]
    serial = evaluate_policy(policy, cfg, seeds, max_steps=8, env_fn=functools.partial(scripted_lift))
    assert serial.success.tolist() == out.success.tolist()


@pytest.mark.slow
def test_a_worker_that_keeps_dying_turns_its_trials_into_errors_not_failures(tmp_path):
    from synih.evaluate import build_results

    fn = functools.partial(scripted_lift, crash_seeds={3}, marker_dir=str(tmp_path), once=False)
    out = evaluate_policy(tiny_policy(), env_config(), [0, 1, 2, 3], max_steps=8, workers=2, retries=1, env_fn=fn)
    assert [(e.seed, e.repeat) for e in out.errors] == [(2, 0), (3, 0)]  # the batch of seeds 2, 3
    assert all("worker died" in e.message and "attempt 2 of 2" in e.message for e in out.errors)
    assert out.success.tolist() == [[0], [1], [None], [None]]
    res = build_results("lift", "av_gtih", "fmp", [0, 1, 2, 3], out.success, errors=out.errors)
    assert res["success"] == [[0], [1], [None], [None]] and res["success_rate_mean"] == 0.5  # over seeds 0, 1
    assert [(e["seed"], e["repeat"]) for e in res["errors"]] == [(2, 0), (3, 0)]


@pytest.mark.slow
def test_synthesis_on_query_with_workers_survives_a_success_inside_a_chunk(tmp_path):
    """av_synih on a ParallelEnv where one row succeeds mid-chunk (odd seeds at their 3rd step):
    the finished row's zero observations pass the per-query synthesis, outcomes match workers=1."""
    policy, cfg, seeds = tiny_policy("av_synih"), EnvConfig("Lift", image_size=32, render_cameras=(keys.AGENTVIEW,)), [0, 1]
    made = []

    def factory():
        made.append(tiny_regressor())
        return made[-1]

    out = evaluate_policy(policy, cfg, seeds, max_steps=8, workers=2, env_fn=scripted_lift, in_hand_transform_factory=factory,
                          videos=1, video_dir=tmp_path / "v")
    assert out.errors == [] and out.success.tolist() == [[0], [1]]
    serial = evaluate_policy(policy, cfg, seeds, max_steps=8, env_fn=scripted_lift, in_hand_transform_factory=factory)
    assert serial.success.tolist() == out.success.tolist()
    assert sum(t.frames for t in made) > 0 and all(t.frames <= t.served for t in made)
