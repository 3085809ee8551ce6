"""The Hydra app composes for every task x views x backbone, and bad values fail clearly."""

import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]
TASKS = {"lift": 400, "can": 400, "square": 400, "stack": 400, "coffee": 400, "mug_cleanup": 500}
PRED = {"lift": 64, "can": 64, "square": 64, "stack": 32, "coffee": 32, "mug_cleanup": 32}


def _compose(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


@pytest.mark.parametrize("task", sorted(TASKS))
@pytest.mark.parametrize("views", ["av", "av_gtih", "av_synih"])
def test_every_task_and_view_composes(task, views):
    cfg = _compose(f"task={task}", f"views={views}", "profile=paper")
    assert cfg.task.name == task and cfg.views.name == views
    assert cfg.task.horizon == TASKS[task] and cfg.task.pred_horizon == PRED[task]
    assert _compose(f"task={task}").task.pred_horizon == 16  # the CPU profile shortens the chunk
    assert ("robot0_eye_in_hand" in cfg.views.render_cameras) == (views == "av_gtih")
    assert ("robot0_eye_in_hand" in cfg.views.policy_cameras) == (views != "av")


@pytest.mark.parametrize("group", ["backbone=dp", "backbone=fmp", "profile=smoke", "profile=paper", "nvs=zeronvs"])
def test_other_groups_compose(group):
    key, value = group.split("=")
    assert _compose(group)[key if key != "profile" else "stage"] is not None


def test_cli_prints_composed_config_and_rejects_unknown_values():
    ok = subprocess.run([sys.executable, "train.py", "--cfg", "job", "task=square", "views=av_synih"],
                        cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert "env_name: NutAssemblySquare" in ok.stdout and "in_hand_source: nvs" in ok.stdout
    bad = subprocess.run([sys.executable, "train.py", "--cfg", "job", "task=lfit"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0
    assert "Could not find 'task/lfit'" in bad.stderr and "mug_cleanup" in bad.stderr
    assert "Traceback" not in bad.stderr


# --- the whole config is checked before any work ----------------------------------------------------
BAD_SETTINGS = [  # override -> the one line that names it
    ("collect.num_demos=abc", "config collect.num_demos='abc': expected an integer >= 1"),
    ("collect.num_demos=0", "config collect.num_demos=0: expected an integer >= 1"),
    ("threads=0", "config threads=0: expected an integer >= 1 (or null)"),
    ("policy.train.synth_ih_prob=1.5", "config policy.train.synth_ih_prob=1.5: expected a number >= 0.0 and <= 1.0"),
    ("threads=-1", "config threads=-1: expected an integer >= 1 (or null)"),
    ("device=cuda:7", "config device='cuda:7': no such CUDA device on this machine"),
    ("device=tpu", "config device='tpu': expected auto, cpu, cuda or cuda:N"),
    ("data.root=null", "config data.root=None: expected a directory path"),
    ("eval.workers=0", "config eval.workers=0: expected an integer >= 1"),
    ("eval.repeats=1.5", "config eval.repeats=1.5: expected an integer >= 1"),
    ("eval.pose_noise.rot_deg=500", "config eval.pose_noise.rot_deg=500: expected a number >= 0.0 and <= 180.0"),
    ("eval.pose_noise.trans_mm=-1", "config eval.pose_noise.trans_mm=-1: expected a number >= 0.0"),
    ("collect.val_ratio=1.0", "config collect.val_ratio=1.0: expected a number >= 0.0 and <= 0.9"),
    ("nvs.sampler.name=ddpm", "config nvs.sampler.name='ddpm': expected one of ('ddim', 'dpm', 'student')"),
    ("nvs.sampler.num_steps=0", "config nvs.sampler.num_steps=0: expected an integer >= 1 (or null)"),
    ("task.pred_horizon=4", "PolicyConfig.n_action_steps=8: expected in [1, pred_horizon - obs_horizon + 1 = 4]"),
    ("nvs.model.image_size=17", "NVSConfig 'small': image_size 17 must be a multiple of 4"),
    ("+policy.train.nmu_steps=3", "config policy.train: unknown key(s) ['nmu_steps']"),
    ("+nvs.train.budget=3", "config nvs.train: unknown key(s) ['budget']"),
    ("stage=bogus", "stage='bogus': expected one of collect, nvs, distill, policy, eval, curve, all"),
    ("nvs.train.finetune=lora", "config nvs.train.finetune=lora adapts a base synthesizer; give nvs.pretrain.tasks"),
    ("nvs.train.num_demos=0", "NVSTrainerConfig.num_demos=0: expected >= 1 or None (all)"),
    ("++nvs.model.pose_map=rays", "NVSConfig 'small': pose_map='rays', expected one of ('none', 'plucker')"),
    ("nvs.pretrain.num_steps=0", "config nvs.pretrain.num_steps=0: expected an integer >= 1 (or null)"),
    ("nvs.train.hide_gripper_prob=1.5", "config nvs.train.hide_gripper_prob=1.5: expected a number >= 0.0 and <= 1.0"),
    ("eval.nvs_hide_gripper=0", "config eval.nvs_hide_gripper=0: expected a number >= 0.01 and <= 1.0 (or null)"),
    ("eval.av_only=cache", "config eval.av_only='cache': expected one of ('run', 'results')"),
    ("eval.av_only=results", "config eval.av_only=results reads the AV run's committed results: set results.dir"),
]


@pytest.mark.parametrize("override,message", BAD_SETTINGS, ids=[o for o, _ in BAD_SETTINGS])
def test_check_config_names_the_bad_key(override, message):
    from synih.stages.checks import check_config

    with pytest.raises(ValueError) as err:
        check_config(_compose(override))
    assert str(err.value).startswith(message), str(err.value)


def test_a_recording_is_reprojected_from_its_recorded_depth_at_its_recorded_size():
    from synih.stages.checks import check_config

    check_config(_compose("views=av_synih", "task=strawberry", "nvs.model.av_source_size=0"))


def test_av_only_from_results_is_the_two_stage_protocols_and_other_view_configs_ignore_it():
    from synih.stages.checks import check_config

    for views in ("av", "av_gtih", "av_synih"):  # one sweep over the view configs can set it
        settings = check_config(_compose(f"views={views}", "eval.av_only=results", "results.dir=results"))
        assert settings.eval.av_only == "results"
    assert check_config(_compose()).eval.av_only == "run"


ONPOLICY = [
    (["nvs.onpolicy.rounds=-1"], "config nvs.onpolicy.rounds=-1: expected an integer >= 0"),
    (["nvs.onpolicy.rounds=1", "nvs.onpolicy.trials=0"], "config nvs.onpolicy.trials=0: expected an integer >= 1"),
    (["nvs.onpolicy.rounds=1", "nvs.onpolicy.seed_start=10000000"],
     "config nvs.onpolicy.seed_start=10000000: expected an integer >= 0 and <= 9000000"),
    (["nvs.onpolicy.rounds=1", "nvs.onpolicy.share=1.5"],
     "config nvs.onpolicy.share=1.5: expected a number >= 0.01 and <= 0.99 (or null)"),
    (["nvs.onpolicy.rounds=1", "views=av_gtih"], "config nvs.onpolicy.rounds=1: views=av_gtih does not act on a synthesized"),
    (["nvs.onpolicy.rounds=1", "views=av_synih", "nvs.model.av_source_size=128"],
     "config nvs.onpolicy.rounds=1: nvs.model.av_source_size > 0 or av_warp"),
    (["nvs.onpolicy.rounds=1", "views=av_synih"], "config nvs.onpolicy.rounds=1: nvs.model.av_source_size > 0 or av_warp"),
    (["nvs.onpolicy.rounds=1", "views=av_synih", "nvs.model.av_warp=false", "nvs.model.av_source_size=0",
      "policy.train.synth_ih_prob=0.5"],
     "config nvs.onpolicy.rounds=1: policy.train.synth_ih_prob > 0"),
]


AV_WARP = [
    (["nvs.train.hide_gripper_prob=0.5"],
     "config nvs.model.av_warp=true: nvs.train.hide_gripper_prob > 0"),
    (["task=strawberry"],  # a recording has no finer render: it is reprojected at its recorded size
     "config nvs.model.av_warp=true: task=strawberry is a recording, reprojected from its recorded agent view"),
    (["nvs.model.av_crop=0.36"], "NVSConfig 'small': av_warp with av_crop=0.36"),
]


@pytest.mark.parametrize("overrides,message", AV_WARP, ids=[" ".join(o) for o, _ in AV_WARP])
def test_the_reprojected_agent_view_is_refused_where_it_cannot_be_rendered_or_read(overrides, message):
    from synih.stages.checks import check_config

    with pytest.raises(ValueError) as err:
        check_config(_compose("views=av_synih", *overrides))
    assert str(err.value).startswith(message), str(err.value)


@pytest.mark.parametrize("overrides,message", ONPOLICY, ids=[" ".join(o) for o, _ in ONPOLICY])
def test_onpolicy_rounds_are_refused_where_they_cannot_run(overrides, message):
    from synih.stages.checks import check_config

    with pytest.raises(ValueError) as err:
        check_config(_compose("stage=nvs", *overrides))
    assert str(err.value).startswith(message), str(err.value)
    check_config(_compose("views=av_synih", "nvs.model.av_warp=false", "nvs.model.av_source_size=0", "nvs.onpolicy.rounds=2"))  # where they can


def test_check_config_accepts_every_default_and_profile():
    from synih.stages.checks import check_config

    for task in TASKS:
        for profile in ("smoke", "cpu", "paper"):
            check_config(_compose(f"task={task}", f"profile={profile}", "device=cpu"))


@pytest.mark.parametrize("override", ["collect.num_demos=abc", "eval.pose_noise.rot_deg=500"])
def test_cli_prints_a_fixable_mistake_as_one_line_before_any_work(override, tmp_path):
    out = subprocess.run([sys.executable, "train.py", override, "logger=none", f"data.root={tmp_path}",
                          f"hydra.run.dir={tmp_path / 'run'}"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr + out.stdout and "Error executing job" not in out.stderr
    assert out.stderr.strip().splitlines()[-1].startswith(f"error: config {override.split('=')[0]}=")
    assert list(tmp_path.iterdir()) == [tmp_path / "run"]  # nothing collected or trained


def test_cli_refuses_demonstrations_of_another_task(tmp_path):
    """Lift demos under data.root/can: one line naming the file and both envs; nothing written."""
    from synih.data.collect import collect_demos

    demos = tmp_path / "can" / "demos.hdf5"
    collect_demos("Lift", demos, num_demos=1, image_size=32, workers=0, horizon=80, progress=False)
    before = demos.read_bytes()
    out = subprocess.run([sys.executable, "train.py", "task=can", "profile=smoke", "stage=policy", "logger=none",
                          f"data.root={tmp_path}", f"hydra.run.dir={tmp_path / 'run'}"], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 2 and "Traceback" not in out.stderr + out.stdout
    last = out.stderr.strip().splitlines()[-1]
    assert last == (f"error: {demos}: holds Lift demonstrations (data.attrs['env_args'].env_name), but task=can runs"
                    " PickPlaceCan; move the file away or point data.root elsewhere")
    assert demos.read_bytes() == before and sorted(p.name for p in (tmp_path / "can").iterdir()) == ["demos.hdf5"]


def test_cli_refuses_demonstrations_rendered_at_another_size(tmp_path):
    """32 px Lift demos under a config asking 48 px: one line naming the file and both sizes,
    before the policy trains on images the evaluation's env would not render; nothing written."""
    from synih.data.collect import collect_demos

    demos = tmp_path / "lift" / "demos.hdf5"
    collect_demos("Lift", demos, num_demos=1, image_size=32, workers=0, horizon=80, progress=False)
    before = demos.read_bytes()
    out = subprocess.run([sys.executable, "train.py", "task=lift", "profile=smoke", "stage=policy", "env.image_size=48",
                          "logger=none", f"data.root={tmp_path}", f"hydra.run.dir={tmp_path / 'run'}"], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 2 and "Traceback" not in out.stderr + out.stdout
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: {demos}: holds 32x32 px demonstrations, but env.image_size=48 ")
    assert demos.read_bytes() == before and sorted(p.name for p in (tmp_path / "lift").iterdir()) == ["demos.hdf5"]


def test_default_threads_split_the_cores_between_concurrent_jobs():
    from synih.stages.threads import default_threads

    assert [default_threads(1, 2), default_threads(1, 16), default_threads(2, 16), default_threads(4, 2)] == [2, 16, 8, 1]


def test_the_check_returns_each_stages_settings_with_the_config_subtrees_as_they_are():
    """The stages read frozen settings built once; the subtrees artifact keys hash are the config's
    plain values, and an earlier on-policy round differs in ``nvs.onpolicy.rounds`` alone."""
    import dataclasses

    from omegaconf import OmegaConf

    from synih.stages.checks import check_config
    from synih.stages.onpolicy import at_round

    cfg = _compose("views=av_synih", "nvs.onpolicy.rounds=2", "nvs.model.av_warp=false", "nvs.model.av_source_size=0")
    settings = check_config(cfg)
    plain = lambda node: OmegaConf.to_container(node, resolve=True)  # noqa: E731
    assert settings.synth.values == plain(cfg.nvs) and settings.policy.values == plain(cfg.policy)
    assert settings.policy.synth is settings.synth is settings.eval.synth and settings.eval.policy is settings.policy
    assert settings.demos.path == Path(cfg.data.root) / "lift" / "demos.hdf5" and settings.demos.image_hw == (cfg.env.image_size,) * 2
    with pytest.raises(dataclasses.FrozenInstanceError):
        settings.synth.nvs_frames = 1  # type: ignore[misc]
    earlier = at_round(settings.synth, 1)
    assert earlier.values["onpolicy"] == {**plain(cfg.nvs.onpolicy), "rounds": 1}
    assert {k: v for k, v in earlier.values.items() if k != "onpolicy"} == \
        {k: v for k, v in settings.synth.values.items() if k != "onpolicy"}
    assert settings.synth.values["onpolicy"]["rounds"] == 2 and earlier.artifacts.log.config["nvs"]["onpolicy"]["rounds"] == 1
