"""Rollout videos: mp4 round trip, per-row recording, and the recorded evaluation trials (agent view |
real in-hand | synthesized in-hand) on the real Lift env at 32 px, with the in-hand camera
rendered for the recorded trial only."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import tiny_policy, tiny_synthesis
from tensordict import TensorDict

from synih import keys
from synih.video import FrameRecorder, read_mp4, side_by_side, write_mp4


def _frames(t=6, h=32, w=96):
    y, x = np.meshgrid(np.linspace(0, 1, h), np.linspace(0, 1, w), indexing="ij")
    return np.stack([np.stack([x * 255, y * 255, np.full_like(x, 40 * i)], -1) for i in range(t)]).astype(np.uint8)


def test_mp4_round_trip_is_atomic_and_pads_odd_sizes(tmp_path):
    frames = _frames()
    path = write_mp4(tmp_path / "v" / "a.mp4", frames, fps=20)
    back = read_mp4(path)
    assert back.shape == frames.shape and np.abs(back.astype(int) - frames).mean() < 4
    assert [p.name for p in path.parent.iterdir()] == ["a.mp4"]  # no temp file left behind
    odd = read_mp4(write_mp4(tmp_path / "odd.mp4", _frames(3, 31, 45)))
    assert odd.shape == (3, 32, 46, 3)
    with pytest.raises(ValueError, match="bad.mp4.*uint8"):
        write_mp4(tmp_path / "bad.mp4", frames.astype(np.float32))
    assert not (tmp_path / "bad.mp4").exists()


def test_side_by_side_resizes_panels_to_the_first_height():
    a = torch.zeros(3, 8, 8, dtype=torch.uint8)
    b = torch.full((3, 4, 6), 200, dtype=torch.uint8)
    out = side_by_side([a, b])
    assert out.shape == (8, 20, 3) and (out[:, 8:] == 200).all() and (out[:, :8] == 0).all()
    with pytest.raises(ValueError, match="uint8"):
        side_by_side([a.float()])


def test_recorder_keeps_each_rows_first_episode_only():
    rec = FrameRecorder([keys.AV_IMAGE])

    def obs(value, done):
        return TensorDict({keys.AV_IMAGE: torch.full((2, 3, 4, 4), value, dtype=torch.uint8),
                           "done": torch.tensor(done)[:, None]}, batch_size=[2])

    rec._reset(None, obs(0, [False, False]))
    rec._call(obs(1, [True, False]))  # row 0 ends here
    rec._call(obs(2, [True, False]))
    rec._reset(TensorDict({"_reset": torch.tensor([[True], [False]])}, [2]), obs(3, [False, False]))  # auto-reset: ignored
    rec._call(obs(4, [False, True]))
    assert [[int(f[0, 0, 0]) for f in row] for row in rec.frames] == [[0, 1], [0, 1, 2, 4]]
    rec._reset(None, obs(5, [False, False]))  # a full reset starts new recordings
    assert [len(row) for row in rec.frames] == [1, 1]


# --- recorded evaluation trials ------------------------------------------------------------------


def test_recorded_trial_frames_are_the_env_steps_and_the_policy_never_sees_the_real_in_hand():
    from synih.envs import EnvConfig, make_env
    from synih.modules.policy_module import PolicyActor
    from synih.rollout import make_eval_env, real_in_hand_env, run_trial

    policy, cfg = tiny_policy("av_synih"), EnvConfig("Lift", image_size=32, render_cameras=(keys.AGENTVIEW,), horizon=8)
    panels = [keys.AV_IMAGE, keys.IH_IMAGE_GT, keys.IH_IMAGE]
    rec = FrameRecorder(panels, keep=[keys.T_AV_IH, keys.IH_IMAGE_GT])
    env = make_eval_env(policy, real_in_hand_env(make_env, cfg), tiny_synthesis, rec)
    plain = make_eval_env(policy, make_env(cfg), tiny_synthesis)
    try:
        recorded = run_trial(env, PolicyActor(policy), seed=3, repeat=0, queries=2)
        unrecorded = run_trial(plain, PolicyActor(policy), seed=3, repeat=0, queries=2)
    finally:
        env.close()
        plain.close()
    assert torch.equal(recorded[keys.ACTION_CHUNK], unrecorded[keys.ACTION_CHUNK])  # same policy inputs
    frames = rec.frames[0]
    assert len(frames) == 8 + 1 and frames[0].shape == (32, 96, 3)  # every env step + the reset
    for t, td in ((0, recorded[0]), (4, recorded[0]["next"])):  # reset; after the first 4-step chunk
        assert np.array_equal(frames[t], side_by_side([td[k][-1] if k in policy.config.image_keys else td[k]
                                                       for k in panels]))
    real, synthesized = frames[0][:, 32:64], frames[0][:, 64:]
    assert not np.array_equal(real, synthesized)
    # between queries the synthesized panel is the view the policy last read (synthesis runs per query)
    assert np.array_equal(frames[3][:, 64:], synthesized) and not np.array_equal(frames[3][:, :32], frames[0][:, :32])
    # closed-loop synthesis quality: at each of the 2 queries (reset, after the first chunk) the view read vs the real one
    (scores,) = rec.query_psnr(keys.IH_IMAGE_GT, keys.IH_IMAGE)
    by_hand = [10 * np.log10(255.0**2 / ((frames[t][:, 32:64].astype(float) - frames[t][:, 64:]) ** 2).mean())
               for t in (0, 4)]
    np.testing.assert_allclose(scores, by_hand, rtol=1e-6)  # torchmetrics rounds its log differently
    with pytest.raises(KeyError, match="query_psnr"):
        rec.query_psnr(keys.IH_IMAGE, keys.IH_IMAGE_GT)  # the real view is not held
    # kept keys: the same env steps as the frames (a panel kept too is kept once, as recorded)
    kept = rec.kept(0)
    assert kept.batch_size == (9,) and set(kept.keys(True, True)) == {keys.T_AV_IH, keys.IH_IMAGE_GT}
    assert all(np.array_equal(kept[t][keys.IH_IMAGE_GT].permute(1, 2, 0).numpy(), frames[t][:, 32:64]) for t in range(9))
    assert torch.equal(kept[4][keys.T_AV_IH], recorded[0]["next"][keys.T_AV_IH][-1])  # stacked for the synthesizer
    assert not torch.equal(kept[0][keys.T_AV_IH], kept[8][keys.T_AV_IH])  # the gripper moved


def test_evaluate_policy_renders_the_in_hand_camera_for_the_recorded_trials_only(tmp_path, monkeypatch):
    from synih.envs import EnvConfig, RobosuiteEnv
    from synih.rollout import evaluate_policy

    renders = []
    original = RobosuiteEnv._render
    monkeypatch.setattr(RobosuiteEnv, "_render", lambda self, cam: renders.append(cam) or original(self, cam))
    cfg = EnvConfig("Lift", image_size=32, render_cameras=(keys.AGENTVIEW,), horizon=8)
    out = evaluate_policy(tiny_policy("av_synih"), cfg, seeds=[0, 1], repeats=2, max_steps=8,
                          in_hand_transform_factory=tiny_synthesis, videos=1, video_dir=tmp_path / "videos")
    assert out.videos == [tmp_path / "videos" / "seed0_repeat0.mp4"] and out.success.count() == 4
    video = read_mp4(out.videos[0])
    assert video.shape == (8 + 1, 32, 96, 3)  # agent view | real in-hand | synthesized, every env step
    assert renders.count(keys.EYE_IN_HAND) == len(video)  # the 3 other trials never render it
    assert renders.count(keys.AGENTVIEW) == 4 * len(video)
    assert list(out.synthesis_psnr) == [(0, 0)] and len(out.synthesis_psnr[(0, 0)]) == 2  # one per query
    assert all(np.isfinite(v) and v > 0 for v in out.synthesis_psnr[(0, 0)])


def test_every_recorded_trial_on_one_worker_has_a_frame_per_env_step(tmp_path):
    from synih.envs import EnvConfig
    from synih.rollout import evaluate_policy

    cfg = EnvConfig("Lift", image_size=32, render_cameras=(keys.AGENTVIEW, keys.EYE_IN_HAND), horizon=16)
    out = evaluate_policy(tiny_policy("av_gtih"), cfg, seeds=[0], repeats=3, max_steps=16, videos=3,
                          video_dir=tmp_path, progress=None)
    assert out.success.sum() == 0  # every trial runs to the step limit
    assert [len(read_mp4(p)) for p in out.videos] == [16 + 1] * 3  # not one frame per query after the first trial
    assert out.synthesis_psnr == {}  # the real in-hand view: nothing synthesized to score
