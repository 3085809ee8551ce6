"""The ablation machinery: the calibration-error transform (exact sizes, per-episode
constancy, seeding, identity, specs on the real Lift env, the pipeline hook), the RGB-D camera's
depth noise (its model on the real Lift depth, its hook before the reprojection), the frozen-base
synthesizer, every sweep's jobs composing into valid configs, and the sweep report (table, CSV,
plots, NVS image grid) from results files written by the real results builder."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
import yaml
from conftest import TINY_NVS
from omegaconf import DictConfig, OmegaConf
from PIL import Image
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import Compose, RenameTransform
from torchrl.envs.utils import check_env_specs

from synih import keys
from synih.ablate import (
    Ablation,
    Job,
    available,
    compose_config,
    is_done,
    load_ablation,
    main,
    nvs_grid,
    report,
)
from synih.envs import EnvConfig, make_env
from synih.evaluate import build_results, write_results
from synih.geometry import check_se3, invert_se3
from synih.modules.nvs import NVSConfig, NVSModel, save_nvs
from synih.sweep_report import sweep_bars
from synih.transforms import PerturbPose, SynthesizeInHand

EXACT = ("camera", "T_av_ih_exact")  # the pose before the perturbation, copied by the test's env
TINY = TINY_NVS
JOBS = {"calibration": 11, "depth_noise": 5, "nvs_objective": 2, "nvs_inputs": 3, "nvs_resolution": 2, "nvs_pose_map": 3, "nvs_hidden_gripper": 3,
        "nvs_gripper_crop": 2, "nvs_steps": 3, "nvs_source_size": 2, "nvs_onpolicy": 4, "nvs_warp": 2,
        "crop": 9, "backbone": 6, "pretrained_vs_finetuned": 4}


def angle_deg(E: torch.Tensor) -> torch.Tensor:
    """Rotation angle of [..., 4, 4] from the trace of its rotation block."""
    cos = (E[..., :3, :3].diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return torch.rad2deg(torch.arccos(cos.clamp(-1, 1)))


def rel_error(td) -> torch.Tensor:
    """inv(exact T_AV->IH) @ perturbed T_AV->IH in float64: the error E the transform applied."""
    return invert_se3(td[EXACT].double()) @ td[keys.T_AV_IH].double()


@pytest.fixture(scope="module")
def lift():
    env = make_env(EnvConfig("Lift", image_size=32, render_cameras=(keys.AGENTVIEW,), horizon=50, seed=0))
    yield env
    env.close()


def perturbed(base, rot_deg, trans_mm, seed=0) -> TransformedEnv:
    copy = RenameTransform([keys.T_AV_IH], [EXACT], create_copy=True)
    return TransformedEnv(base, Compose(copy, PerturbPose(rot_deg, trans_mm, seed=seed)))


def tiny_nvs_dir(path, seed=0):
    torch.manual_seed(seed)
    save_nvs(path, NVSModel(NVSConfig(**TINY)))
    return path


# ------------------------------------------------------------------------------------ PerturbPose
@pytest.mark.parametrize("rot_deg, trans_mm", [(0.5, 2.0), (5.0, 20.0), (180.0, 0.1)])
def test_errors_have_exactly_the_requested_angle_and_translation_norm(rot_deg, trans_mm):
    E = PerturbPose(rot_deg, trans_mm, seed=3).sample_errors(64)
    check_se3(E, "E", atol=1e-12)
    assert torch.allclose(angle_deg(E), torch.full((64,), rot_deg, dtype=torch.float64), atol=1e-6)
    assert torch.allclose(E[:, :3, 3].norm(dim=-1) * 1000, torch.full((64,), trans_mm, dtype=torch.float64), atol=1e-9)
    directions = E[:, :3, 3] / E[:, :3, 3].norm(dim=-1, keepdim=True)
    assert directions.mean(0).norm() < 0.4  # random directions, not one axis


def test_zero_error_is_the_identity_and_bad_sizes_fail_naming_the_value():
    assert torch.equal(PerturbPose(0, 0).sample_errors(3), torch.eye(4, dtype=torch.float64).expand(3, 4, 4))
    for kwargs, match in (({"rot_deg": -1, "trans_mm": 0}, "rot_deg=-1"), ({"rot_deg": 200, "trans_mm": 0}, "rot_deg=200"),
                          ({"rot_deg": 1, "trans_mm": float("nan")}, "trans_mm=nan")):
        with pytest.raises(ValueError, match=match):
            PerturbPose(**kwargs)


def test_on_lift_the_error_has_the_exact_size_stays_within_an_episode_and_is_redrawn_at_reset(lift):
    env = perturbed(lift, 2.0, 10.0, seed=7)
    ep1, ep2 = env.rollout(4), env.rollout(2)
    E1 = torch.cat([rel_error(ep1), rel_error(ep1["next"])])
    assert (ep1[EXACT][0] - ep1["next", EXACT][-1]).abs().max() > 1e-3  # the arm moved, the error did not
    assert torch.allclose(E1, E1[:1].expand_as(E1), atol=1e-5)
    assert abs(angle_deg(E1[0]).item() - 2.0) < 5e-3 and abs(E1[0, :3, 3].norm().item() * 1000 - 10.0) < 1e-3
    E2 = rel_error(ep2)
    assert (E2[0] - E1[0]).abs().max() > 1e-3 and abs(angle_deg(E2[0]).item() - 2.0) < 5e-3
    same, other = perturbed(lift, 2.0, 10.0, seed=7).rollout(1), perturbed(lift, 2.0, 10.0, seed=8).rollout(1)
    assert torch.allclose(rel_error(same)[0], E1[0], atol=1e-6)
    assert (rel_error(other)[0] - E1[0]).abs().max() > 1e-3
    exact = perturbed(lift, 0.0, 0.0).rollout(2)
    assert torch.equal(exact[keys.T_AV_IH], exact[EXACT]) and torch.equal(exact["next", keys.T_AV_IH], exact["next", EXACT])


def test_partial_reset_redraws_only_the_rows_starting_an_episode():
    t = PerturbPose(1.0, 5.0, seed=0)
    t.new_episodes(torch.Size([3]))
    before = t.error.clone()
    pose = torch.eye(4).expand(3, 4, 4).clone()
    out = t._reset(TensorDict({"_reset": torch.tensor([[False], [True], [False]])}, [3]),
                   TensorDict({keys.T_AV_IH: pose}, [3]))
    assert torch.equal(t.error[[0, 2]], before[[0, 2]]) and (t.error[1] - before[1]).abs().max() > 1e-3
    assert torch.allclose(out[keys.T_AV_IH].double(), t.error, atol=1e-7)
    assert abs(angle_deg(t.error[1]).item() - 1.0) < 1e-9
    with pytest.raises(ValueError, match="shape"):
        t._apply_transform(torch.eye(4))


def test_pipeline_hook_puts_the_error_before_synthesis_and_the_env_specs_check(lift, tmp_path):
    from synih.stages.evaluation import pose_noise_fields, with_pose_noise
    from synih.transforms import PoseNoiseFactory, SynthesisFactory

    nvs_dir = tiny_nvs_dir(tmp_path / "nvs")
    cfg = eval_settings(["views=av_synih", "eval.pose_noise.rot_deg=1", "eval.pose_noise.trans_mm=5"])
    factory = with_pose_noise(cfg, SynthesisFactory(str(nvs_dir), {"num_steps": 1}, "cpu"))
    assert isinstance(factory, PoseNoiseFactory)
    transform = factory()
    assert [type(t) for t in transform] == [PerturbPose, SynthesizeInHand]
    assert (transform[0].rot_deg, transform[0].trans_mm) == (1.0, 5.0)
    env = TransformedEnv(lift, transform)
    check_env_specs(env, seed=0)
    assert env.reset()[keys.IH_IMAGE].shape == (3, 32, 32) and factory.ms_per_frame() > 0
    assert pose_noise_fields(cfg) == {"pose_noise": {"rot_deg": 1.0, "trans_mm": 5.0, "seed": 0}}
    exact = SynthesisFactory(str(nvs_dir), {}, "cpu")
    assert with_pose_noise(eval_settings(["views=av_synih"]), exact) is exact
    with pytest.raises(ValueError, match="views=av "):
        with_pose_noise(eval_settings(["views=av", "eval.pose_noise.rot_deg=1"]), None)
    assert pose_noise_fields(eval_settings(["views=av"])) == {}


# ------------------------------------------------------------------------------------ CorruptDepth
@pytest.fixture(scope="module")
def lift_depth():
    env = make_env(EnvConfig("Lift", image_size=32, render_cameras=(keys.AGENTVIEW,), horizon=50, seed=0,
                             nvs_depth=True))
    yield env
    env.close()


def test_depth_noise_is_a_cameras_and_depends_on_the_frame_alone(lift_depth):
    """On the real Lift depth: the error grows with z^2 at the asked size, the asked share of
    pixels reads 0, and a frame gets the same noise whatever it is batched with; 0, 0 is exact."""
    from synih.transforms import CorruptDepth

    td = lift_depth.reset()
    exact = td[keys.AV_DEPTH]
    assert exact.shape == (1, 32, 32) and (exact > 0).all()
    noisy = CorruptDepth(20.0, 0.0, seed=1)._apply_transform(exact)
    rel = (noisy - exact) / exact.square()  # N(0, 1) * sigma at 1 m
    assert abs(rel.std().item() - 0.020) < 0.002 and not torch.equal(noisy, exact)
    holed = CorruptDepth(0.0, 0.25, seed=1)._apply_transform(exact)
    assert abs((holed == 0).float().mean().item() - 0.25) < 0.05 and torch.equal(holed[holed > 0], exact[holed > 0])
    other = lift_depth.rand_step(td)["next", keys.AV_DEPTH]
    t = CorruptDepth(5.0, 0.1, seed=1)
    alone = t._apply_transform(exact)
    batch = t._apply_transform(torch.stack([other, exact, exact]))  # a window: the same frame twice
    assert torch.equal(batch[1], alone) and torch.equal(batch[2], alone) and not torch.equal(batch[0], alone)
    assert not torch.equal(CorruptDepth(5.0, 0.1, seed=2)._apply_transform(exact), alone)
    assert torch.equal(CorruptDepth(0.0, 0.0)._apply_transform(exact), exact)
    for kwargs in ({"sigma_mm": -1.0}, {"sigma_mm": float("nan")}, {"sigma_mm": 1.0, "holes": 1.0}):
        with pytest.raises(ValueError, match="CorruptDepth"):
            CorruptDepth(**kwargs)


def test_depth_noise_hook_reaches_the_reprojection_and_the_results(lift, lift_depth, tmp_path):
    from torchrl.envs.transforms import Compose

    from synih.stages.evaluation import depth_noise_fields, with_depth_noise
    from synih.transforms import CorruptDepth, DepthNoiseFactory, ReprojectAgentView, SynthesisFactory

    torch.manual_seed(0)
    nvs_dir = tmp_path / "nvs"
    save_nvs(nvs_dir, NVSModel(NVSConfig(**{**TINY, "image_size": 16, "av_warp": True})))
    cfg = eval_settings(["views=av_synih", "eval.depth_noise.sigma_mm=5", "eval.depth_noise.holes=0.1"])
    factory = with_depth_noise(cfg, SynthesisFactory(str(nvs_dir), {"num_steps": 1}, "cpu", out_hw=(32, 32)))
    assert isinstance(factory, DepthNoiseFactory)
    transform = factory()
    assert type(transform[0]) is CorruptDepth and (transform[0].sigma_mm, transform[0].holes) == (5.0, 0.1)
    assert type(transform[1]) is Compose and [type(t) for t in transform[1]] == [ReprojectAgentView, SynthesizeInHand]
    env = TransformedEnv(lift_depth, transform)
    check_env_specs(env, seed=0)
    td = env.reset()
    assert td[keys.IH_IMAGE].shape == (3, 32, 32) and factory.ms_per_frame() > 0
    exact = ReprojectAgentView(16)(lift_depth.reset().select(*ReprojectAgentView(16).in_keys)).get(keys.AV_WARP)
    assert td[keys.AV_WARP].shape == exact.shape and not torch.equal(td[keys.AV_WARP], exact)  # drawn from noisy depth
    assert depth_noise_fields(cfg) == {"depth_noise": {"sigma_mm": 5.0, "holes": 0.1, "seed": 0}}
    assert depth_noise_fields(eval_settings(["views=av_synih"])) == {"depth_noise": {"sigma_mm": 0.0, "holes": 0.0,
                                                                                      "seed": 0}}
    plain = SynthesisFactory(str(nvs_dir), {}, "cpu")
    assert with_depth_noise(eval_settings(["views=av_synih"]), plain) is plain
    with pytest.raises(ValueError, match="views=av with nvs.model.av_warp=True reads no depth"):
        with_depth_noise(eval_settings(["views=av", "eval.depth_noise.sigma_mm=5"]), None)
    with pytest.raises(ValueError, match="av_warp=False reads no depth"):
        with_depth_noise(eval_settings(["views=av_synih", "nvs.model.av_warp=false", "eval.depth_noise.holes=0.2"]),
                         plain)
    with pytest.raises(KeyError, match="CorruptDepth: the env's observation spec has no agent-view depth"):
        TransformedEnv(lift, CorruptDepth(5.0)).observation_spec  # noqa: B018


def test_frozen_synthesizer_is_the_base_as_it_is(tmp_path):
    from synih.stages.synthesizer import stage_nvs

    base = tiny_nvs_dir(tmp_path / "base")
    synth = lambda overrides: eval_settings(overrides).synth  # noqa: E731
    assert stage_nvs(synth([f"++nvs.base={base}", "++nvs.frozen=true", f"data.root={tmp_path}"])) == base
    with pytest.raises(ValueError, match="nvs.base"):
        stage_nvs(synth(["++nvs.frozen=true"]))
    with pytest.raises(FileNotFoundError, match="missing"):
        stage_nvs(synth([f"++nvs.base={tmp_path / 'missing'}", "++nvs.frozen=true"]))


def eval_settings(overrides: list[str]):
    """The evaluation stage's settings of the config ``overrides`` compose."""
    from synih.stages.settings import settings_from

    return settings_from(compose_config(overrides)).eval


# ------------------------------------------------------------------------------------ sweeps
def assert_applied(cfg: DictConfig, override: str) -> None:
    key, value = override.split("=", 1)
    got = OmegaConf.select(cfg, key.lstrip("+"))
    got = got.name if isinstance(got, DictConfig) else got  # a config group's choice
    assert got == yaml.safe_load(value), f"{override}: composed {got!r}"


@pytest.mark.parametrize("name", sorted(JOBS))
def test_every_sweep_job_composes_a_valid_config(name, tmp_path):
    from synih.stages.evaluation import pose_noise
    from synih.stages.inputs import nvs_model_settings
    from synih.stages.settings import settings_from

    assert set(available()) == set(JOBS)
    ablation = load_ablation(name)
    jobs = ablation.jobs(["profile=smoke"], base_dir=str(tmp_path))
    assert len(jobs) == JOBS[name] and len({j.name for j in jobs}) == len(jobs)
    for job in jobs:
        cfg = compose_config(job.overrides)
        assert cfg.views.name == job.views and cfg.threads == 1 and cfg.eval.num_seeds == 2  # the smoke profile
        for override in ablation.variants[job.variant]:
            assert_applied(cfg, override.replace("<base>", str(tmp_path)))
        if job.views == "av_synih":
            settings = settings_from(cfg)
            NVSConfig.preset(cfg.nvs.preset, **nvs_model_settings(settings.synth))  # e.g. condition=pose_only
            noise = pose_noise(settings.eval)
            PerturbPose(noise["rot_deg"], noise["trans_mm"], noise["seed"])
    if ablation.base is not None:
        cfg = compose_config(ablation.base_overrides(["profile=smoke"]))
        assert cfg.stage == "nvs" and cfg.task.name not in cfg.nvs.pretrain.tasks  # a prior that never saw the target


def test_dry_run_lists_the_jobs_and_bad_requests_fail_clearly(capsys):
    main(["pretrained_vs_finetuned", "profile=smoke", "--dry-run"])
    out = capsys.readouterr().out
    assert ("profile=smoke nvs.model.av_warp=false nvs.model.av_source_size=0 nvs.model.av_crop=0 "
            "'nvs.pretrain.tasks=[can,square,stack,coffee,mug_cleanup]' ++nvs.frozen=true stage=nvs") in out
    assert out.count("hydra.run.dir=") == 4
    main(["calibration", "--dry-run", "--only", "exact,rot5deg"])
    assert capsys.readouterr().out.count("hydra.run.dir=") == 2
    with pytest.raises(ValueError, match="views"):
        main(["crop", "views=av", "--dry-run"])
    with pytest.raises(ValueError, match="crop0.7"):
        main(["crop", "--only", "crop0.7", "--dry-run"])
    with pytest.raises(FileNotFoundError, match="calibration"):
        load_ablation("nope")


def test_sweeps_are_read_from_the_checkout_they_run_in(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # not a checkout: one line saying what is missing
    assert available() == []
    with pytest.raises(FileNotFoundError, match="no train.py and conf/config.yaml here"):
        load_ablation("calibration")
    (tmp_path / "conf" / "ablation").mkdir(parents=True)
    (tmp_path / "train.py").write_text("")
    (tmp_path / "conf" / "config.yaml").write_text("")
    (tmp_path / "conf" / "ablation" / "mine.yaml").write_text("title: mine\nviews: [av]\nvariants: {a: [seed=1], b: [seed=2]}\n")
    assert available() == ["mine"]
    job = load_ablation("mine").jobs()[0]
    assert job.command(tmp_path / "run")[1] == str(tmp_path / "train.py")


def test_a_job_counts_as_done_only_with_results_and_the_same_overrides(tmp_path):
    job = Job("a-av", "a", "av", ("threads=1", "views=av"))
    (tmp_path / ".hydra").mkdir()
    (tmp_path / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(list(job.overrides)))
    assert not is_done(job, tmp_path)
    write_results(tmp_path, {"views": "av"})
    assert is_done(job, tmp_path)
    assert not is_done(Job("a-av", "a", "av", ("threads=1", "views=av", "profile=smoke")), tmp_path)


def test_a_job_with_the_config_of_another_sweeps_finished_job_reuses_its_results(tmp_path, monkeypatch):
    from omegaconf import OmegaConf

    import synih.ablate as ablate

    ran = []
    monkeypatch.setattr(ablate, "_train", lambda cmd, what: ran.append(what))
    finished = tmp_path / "nvs_objective" / "diffusion-av_synih"  # `nvs=small` is the default: same config
    (finished / ".hydra").mkdir(parents=True)
    OmegaConf.save(compose_config(["threads=1", "nvs=small", "views=av_synih"]), finished / ".hydra" / "config.yaml")
    write_results(finished, {"views": "av_synih", "success_rate_mean": 0.5})
    same = Job("full-av_synih", "full", "av_synih", ("threads=1", "views=av_synih"))
    run_dir = tmp_path / "nvs_inputs" / same.name
    ablate.run_job(same, run_dir, out_root=tmp_path)
    assert ran == [] and json.loads((run_dir / "results.json").read_text())["success_rate_mean"] == 0.5
    assert (run_dir / "reused_from").read_text().strip() == str(finished.resolve()) and is_done(same, run_dir)
    other = Job("pose_only-av_synih", "pose_only", "av_synih",
                ("threads=1", "++nvs.model.condition=pose_only", "views=av_synih"))
    with pytest.raises(RuntimeError, match="wrote no"):  # a different config runs train.py (here: a no-op)
        ablate.run_job(other, tmp_path / "nvs_inputs" / other.name, out_root=tmp_path)
    with pytest.raises(RuntimeError, match="wrote no"):
        ablate.run_job(same, tmp_path / "nvs_inputs" / "forced", force=True, out_root=tmp_path)
    assert ran == ["pose_only-av_synih", "full-av_synih"]


# ------------------------------------------------------------------------------------ reports
VIEW_CONFIGS = {"av": ("none", "AV"), "av_gtih": ("render", "AV+GT-IH"), "av_synih": ("nvs", "AV+Syn-IH")}  # conf/views/


def write_job(root, job: str, views: str, direct, av_only=None, nvs=None, **extra) -> None:
    seeds = list(range(len(direct)))
    source, label = VIEW_CONFIGS[views]
    r = build_results("lift", views, "fmp", seeds, np.array(direct), av_only=None if av_only is None else np.array(av_only),
                      nvs=nvs, in_hand_source=source, label=label, **extra)
    write_results(root / job, r)


def assert_png(path, min_size=(200, 150)):
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with Image.open(path) as im:
        assert im.size[0] >= min_size[0] and im.size[1] >= min_size[1]


def test_calibration_report_table_csv_and_line_plot(tmp_path):
    ablation = load_ablation("calibration")
    jobs = ablation.jobs()
    nvs = {"psnr": 20.0, "ssim": 0.8, "ms_per_frame": 5.0}
    for job, noise, direct in (("exact-av_synih", (0, 0), [[1, 0], [0, 1]]), ("rot1deg-av_synih", (1, 0), [[1, 1], [1, 1]]),
                               ("trans5mm-av_synih", (0, 5), [[0, 0], [0, 1]])):
        write_job(tmp_path, job, "av_synih", direct, av_only=[[0, 1], [0, 0]], nvs=nvs,
                  pose_noise={"rot_deg": float(noise[0]), "trans_mm": float(noise[1]), "seed": 0})
    paths = report(ablation, jobs, tmp_path)
    table = (tmp_path / "results.md").read_text()
    assert "| exact | AV+Syn-IH | 0 | 0 | 0.50 ± 0.00 | 0.75 ± 0.25 | 20.00 dB / 0.800 | 5.0 |" in table
    assert "| rot1deg | AV+Syn-IH | 1 | 0 | 1.00 ± 0.00 | 1.00 ± 0.00 |" in table
    assert "| trans5mm | AV+Syn-IH | 0 | 5 | 0.25 ± 0.25 | 0.50 ± 0.50 |" in table
    assert "rot2deg" not in table and "2 seeds x 2 repeats" in table and "other overrides" not in table
    rows = list(csv.DictReader(open(tmp_path / "results.csv")))
    assert [r["job"] for r in rows] == ["exact-av_synih", "rot1deg-av_synih", "trans5mm-av_synih"]
    assert float(rows[2]["success_mean"]) == 0.25 and float(rows[2]["trans_mm"]) == 5.0 and float(rows[0]["psnr"]) == 20.0
    assert_png(paths[2])


def test_view_sweep_report_has_grouped_bars_per_view_config(tmp_path):
    ablation = load_ablation("crop")
    write_job(tmp_path, "crop0.8-av", "av", [[1, 0]])
    write_job(tmp_path, "crop1.0-av", "av", [[1, 1]])
    write_job(tmp_path, "crop1.0-av_synih", "av_synih", [[0, 0]], av_only=[[1, 0]],
              nvs={"psnr": 19.0, "ssim": 0.7, "ms_per_frame": 3.0})
    report(ablation, ablation.jobs(), tmp_path)
    table = (tmp_path / "results.md").read_text()
    assert "| crop0.8 | AV | 0.50 ± 0.50 | – | – | – |" in table
    assert "| crop1.0 | AV+Syn-IH | 0.00 ± 0.00 | 0.50 ± 0.50 | 19.00 dB / 0.700 | 3.0 |" in table
    groups, series, values = sweep_bars(_rows(ablation, tmp_path))
    assert groups == ["AV", "AV+Syn-IH", "AV+Syn-IH (two-stage)"] and series == ["crop0.8", "crop1.0"]
    assert values[("AV", "crop1.0")] == (1.0, 0.0) and ("AV+Syn-IH", "crop0.8") not in values
    assert_png(tmp_path / "results.png")
    assert not (tmp_path / "nvs_metrics.png").exists()  # one synthesizer: nothing to compare
    with pytest.raises(FileNotFoundError, match="no results.json"):
        report(ablation, ablation.jobs(), tmp_path / "empty")


def test_the_table_names_the_overrides_a_job_ran_with_beyond_its_variants(tmp_path):
    ablation = load_ablation("nvs_inputs")
    ran = {"full-av_synih": ["eval.num_seeds=10"],
           "pose_only-av_synih": ["++nvs.model.condition=pose_only", "eval.num_seeds=10", "nvs.train.num_steps=2000"]}
    for (job, overrides), psnr in zip(ran.items(), (19.0, 17.0)):
        write_job(tmp_path, job, "av_synih", [[1, 0]], av_only=[[0, 0]], nvs={"psnr": psnr, "ssim": 0.7, "ms_per_frame": 3.0,
                  "psnr_mask": psnr - 3, "baselines": {"mean_train_ih": {"psnr": 17.5, "psnr_mask": 14.0}}})
        (tmp_path / job / ".hydra").mkdir()
        (tmp_path / job / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(["threads=1", *overrides, "views=av_synih"]))
    report(ablation, ablation.jobs(), tmp_path)
    table = (tmp_path / "results.md").read_text()
    assert "| full | AV+Syn-IH | 0.50 ± 0.50 | 0.50 ± 0.50 | 19.00 dB / 0.700 | 3.0 | – |" in table
    assert "| pose_only | AV+Syn-IH | 0.50 ± 0.50 | 0.50 ± 0.50 | 17.00 dB / 0.700 | 3.0 | `nvs.train.num_steps=2000` |" in table
    assert_png(tmp_path / "nvs_metrics.png")  # the synthesizers differ: their PSNR next to the mean-image baseline
    assert "every job ran with `eval.num_seeds=10`" in table
    rows = list(csv.DictReader(open(tmp_path / "results.csv")))
    assert rows[1]["overrides"] == "++nvs.model.condition=pose_only eval.num_seeds=10 nvs.train.num_steps=2000"


def _rows(ablation, root):
    from synih.ablate import result_rows

    return result_rows(ablation.jobs(), root)


@pytest.fixture(scope="module")
def lift_demos(tmp_path_factory):
    from synih.data.collect import collect_demos

    root = tmp_path_factory.mktemp("data")
    collect_demos("Lift", root / "lift" / "demos.hdf5", num_demos=2, image_size=32, workers=0, horizon=80, val_ratio=0.5,
                  progress=False)
    return root


def test_nvs_grid_shows_av_gt_and_each_variants_synthesizer(lift_demos, tmp_path):
    from synih.data.buffer import load_buffer

    a, b = tiny_nvs_dir(tmp_path / "a", seed=0), tiny_nvs_dir(tmp_path / "b", seed=1)
    ablation = Ablation("grid_test", "t", ("av_synih",), {"a": (f"++nvs.base={a}", "++nvs.frozen=true"),
                                                          "b": (f"++nvs.base={b}", "++nvs.frozen=true")}, grid=("a", "b"))
    path = nvs_grid(ablation, ablation.jobs([f"data.root={lift_demos}"]), tmp_path / "grid.png", rows_shown=4)
    grid = np.asarray(Image.open(path))
    assert grid.shape == (4 * (32 + 2) + 2, 4 * 32 + 5 * 2, 3)
    first_av = load_buffer(lift_demos / "lift" / "demos.hdf5").frames("valid")[0].get(keys.AV_IMAGE)
    assert np.array_equal(grid[2:34, 2:34], first_av.permute(1, 2, 0).numpy())
    assert not np.array_equal(grid[2:34, 70:102], grid[2:34, 104:136])  # two synthesizers, two images
