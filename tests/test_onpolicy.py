"""On-policy frames for the synthesizer: the policy acts on the synthesized view on the real Lift
env at 32 px, and every env step's agent view, real in-hand image and poses are written in the
buffer's layout, the same frames the env renders for that trial's states."""

from __future__ import annotations

import json

import pytest
import torch
from conftest import tiny_policy, tiny_synthesis

from synih import keys
from synih.data import schema
from synih.data.buffer import NVS_KEYS
from synih.envs import EnvConfig, make_env
from synih.onpolicy import collect_onpolicy_frames, load_onpolicy_frames, trial_frames


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    out = tmp_path_factory.mktemp("onpolicy")
    cfg = EnvConfig("Lift", image_size=32, render_cameras=(keys.AGENTVIEW,), horizon=8, seed=0)
    record = collect_onpolicy_frames(tiny_policy("av_synih"), cfg, [5, 6], out, max_steps=8,
                                     in_hand_transform_factory=tiny_synthesis, workers=2, progress=None)
    return out, cfg, record


def test_every_env_step_of_every_trial_is_a_frame_with_the_real_in_hand_view(collected):
    out, cfg, record = collected
    frames = load_onpolicy_frames(out)
    assert set(frames.keys(True, True)) == set(NVS_KEYS)
    assert record["frames"] == frames.batch_size[0] == 2 * (8 + 1)  # no success: each trial runs all 8 steps + reset
    assert [t["seed"] for t in record["trials"]] == [5, 6] and record["success_rate"] == 0.0
    assert all(t["frames"] == 9 and t["psnr"] > 0 for t in record["trials"])  # the synthesized view was scored
    assert json.loads((out / "trials.json").read_text()) == record
    assert sorted(p.name for p in (out / "videos").iterdir()) == ["seed5_repeat0.mp4", "seed6_repeat0.mp4"]
    assert frames.get(schema.EPISODE).tolist() == [0] * 9 + [1] * 9
    assert frames.get(schema.STEP).tolist() == list(range(9)) * 2
    # each trial's first frame is its seed's reset, rendered with both cameras (the real in-hand image,
    # not the synthesized one the policy read)
    env = make_env(EnvConfig("Lift", image_size=32, horizon=8, seed=0))
    try:
        for row, seed in ((0, 5), (9, 6)):
            env.set_seed(seed)
            reset = env.reset()
            for k in (keys.AV_IMAGE, keys.IH_IMAGE, keys.T_AV_IH, keys.fovy_key(keys.EYE_IN_HAND)):
                assert torch.equal(frames[row].get(k), reset.get(k)), (seed, k)
    finally:
        env.close()
    # the rows are the steps of one trial each: the gripper moves along them, the two trials differ
    pose = frames.get(keys.T_AV_IH)
    assert not torch.equal(pose[0], pose[8]) and not torch.equal(frames[0].get(keys.AV_IMAGE), frames[9].get(keys.AV_IMAGE))


def test_trial_frames_names_what_the_recorded_steps_lack():
    from tensordict import TensorDict

    steps = TensorDict({keys.AV_IMAGE: torch.zeros(3, 3, 8, 8, dtype=torch.uint8)}, batch_size=[3])
    with pytest.raises(KeyError, match="lack"):
        trial_frames(steps, 0)


def test_a_directory_without_frames_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="no on-policy frames"):
        load_onpolicy_frames(tmp_path)
