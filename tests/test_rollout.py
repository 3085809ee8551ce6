"""Closed-loop evaluation: a tiny untrained policy through the real Lift env at 32 px."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from synih import keys
from synih.envs import EnvConfig, make_env
from synih.modules.policy import PROPRIO_DIMS, PolicyConfig, VisuomotorPolicy, cameras_for_views
from synih.modules.policy_module import ACTION_CHUNK, PolicyActor
from synih.rollout import evaluate_policy, first_episode_success, make_eval_env, run_trial, trial_seed


def tiny_policy(views: str = "av_gtih") -> VisuomotorPolicy:
    cfg = PolicyConfig(
        cameras=cameras_for_views(views), image_size=(32, 32), action_dim=7, obs_horizon=2, pred_horizon=8,
        n_action_steps=4, width=8, stem_pool=False, feature_dim=16, num_keypoints=8, down_dims=(16, 32),
        time_embed_dim=16, num_inference_steps=2,
    )  # fmt: skip
    torch.manual_seed(0)
    # normalizer ranges of the right order of magnitude for Lift (two rows: min, max)
    ranges = {keys.ACTION: (-1.0, 1.0), keys.EEF_POS: (-0.3, 1.2), keys.EEF_QUAT: (-1.0, 1.0), keys.GRIPPER_QPOS: (-0.05, 0.05)}
    dims = {keys.ACTION: 7, **PROPRIO_DIMS}
    data = TensorDict({k: torch.tensor([[lo] * dims[k], [hi] * dims[k]]) for k, (lo, hi) in ranges.items()}, batch_size=[2])
    return VisuomotorPolicy(cfg).fit_normalizers(data).eval()


def env_config(views: str = "av_gtih") -> EnvConfig:
    cams = keys.CAMERAS if views != "av" else (keys.AGENTVIEW,)
    return EnvConfig("Lift", image_size=32, render_cameras=cams, horizon=400, seed=0)


def test_evaluate_policy_returns_a_seed_by_repeat_array_of_outcomes():
    out = evaluate_policy(tiny_policy(), env_config(), seeds=[0, 3], repeats=2, max_steps=6)
    assert out.shape == (2, 2) and out.dtype == np.int64
    assert set(np.unique(out)) <= {0, 1}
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

    cfg = tiny_policy().config  # cameras are replaced by those of `views`
    tcfg = TrainerConfig(num_steps=4, warmup_steps=1, checkpoint_every=2, val_every=2, log_every=1)
    logs = []
    out = train_policy(lift_buffer, cfg, tcfg, tmp_path / "run", "av", logger=lambda s, step: logs.append(step), batch_size=4)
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
    assert train_policy(lift_buffer, cfg, tcfg, tmp_path / "run", "av", logger=lambda s, step: logs.append(step)) == out
    assert logs == []  # finished run: resumed at step 4, nothing retrained
    with pytest.raises(ValueError, match="image_size"):
        bad = PolicyConfig(**{**cfg.to_dict(), "image_size": (48, 48)})
        train_policy(lift_buffer, bad, tcfg, tmp_path / "bad", "av")


@pytest.mark.slow
def test_parallel_trials_match_sequential_trials_exactly():
    """workers > 1 (ParallelEnv, one seeded env per trial, one generator per row) = workers = 1."""
    import dataclasses
    import functools

    from torchrl.envs import ParallelEnv

    from synih.rollout import RowActors, seeded_env

    policy, cfg, seeds = tiny_policy(), dataclasses.replace(env_config(), horizon=8), [4, 7]
    env = make_eval_env(policy, make_env(cfg))
    try:
        actor = PolicyActor(policy)
        sequential = [run_trial(env, actor, s, 0, queries=2) for s in seeds]
    finally:
        env.close()
    penv = make_eval_env(policy, ParallelEnv(2, [functools.partial(seeded_env, cfg, s) for s in seeds], mp_start_method="spawn"))
    try:
        parallel = penv.rollout(2, RowActors(policy, [trial_seed(s, 0) for s in seeds]), break_when_any_done=False)
    finally:
        penv.close()
    for i in range(2):
        assert torch.equal(parallel[i][ACTION_CHUNK], sequential[i][ACTION_CHUNK])
        assert torch.equal(parallel[i]["next", keys.AV_IMAGE], sequential[i]["next", keys.AV_IMAGE])
    assert evaluate_policy(policy, env_config(), seeds=[0, 1, 2], max_steps=4, workers=2).shape == (3, 1)
