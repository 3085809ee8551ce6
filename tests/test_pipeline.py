"""End to end: `python train.py profile=smoke` collects, trains NVS and both policies, evaluates,
and writes a valid results.json; a second run reuses every cached artifact; another view config
evaluates on the same seeds. The session's smoke run (``smoke_run``) is the first run; the other
tests start from a copy of its data root, so each trains only what it is about."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, train_cli

# nvs=small reading the agent view itself (and its crop) instead of its reprojection: what a prior,
# on-policy rounds and a finer agent view train on
AGENT_VIEW = ("nvs.model.av_warp=false", "nvs.model.av_source_size=0", "nvs.model.av_crop=0.36")


def _synthesizer(run_dir) -> str:
    """The artifact name of the synthesizer a ``stage=nvs`` run trained or reused."""
    return Path(json.loads((run_dir / "nvs_metrics.json").read_text())["model"]).parent.name


NOISE = ("robosuite_models", "mink-based", "gymnasium is not installed", "gym is installed", "private macro file",
         "Loading controller configuration", "OpenGL_accelerate")


def test_demonstrations_are_extended_to_the_configured_number_and_a_larger_file_is_refused(tmp_path):
    """The models must be those the config names: a file with fewer demonstrations than
    collect.num_demos is extended (the first ones kept), one with more is a one-line error."""
    from hydra import compose, initialize_config_dir

    from synih.data.hdf5 import open_dataset
    from synih.stages.collect import demo_count, ensure_demos
    from synih.stages.settings import settings_from

    def cfg(n):
        with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
            return settings_from(compose("config", overrides=["profile=smoke", f"data.root={tmp_path}",
                                                              f"collect.num_demos={n}", "collect.workers=0"])).demos

    path = ensure_demos(cfg(1))
    with open_dataset(path) as r:
        first = r.episode(r.demos[0]).arrays()["actions"].copy()
    assert ensure_demos(cfg(2)) == path and demo_count(path) == 2
    with open_dataset(path) as r:
        assert (r.episode(r.demos[0]).arrays()["actions"] == first).all()
    with pytest.raises(ValueError, match=r"demos.hdf5: holds 2 demonstrations but collect.num_demos=1"):
        ensure_demos(cfg(1))


def test_the_synthesizers_of_the_agent_view_keep_the_artifact_keys_they_had_before_the_reprojection():
    """nvs=small reads the agent view reprojected into the wrist camera by default; the agent view
    with its gripper crop (av_warp false, av_source_size 0, av_crop 0.36, the default before) and
    the full agent view alone (av_crop 0) hash as configs without those keys do, so their models
    are reused, not retrained."""
    from hydra import compose, initialize_config_dir

    from synih.artifacts import config_hash
    from synih.stages.synthesizer import nvs_spec

    def spec(*overrides):
        with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
            return config_hash(nvs_spec(compose("config", overrides=list(overrides)), {"demos": "fp"}))

    view = ("nvs.model.av_warp=false", "nvs.model.av_source_size=0")
    default, crop, full_frame = spec(), spec(*view, "nvs.model.av_crop=0.36"), spec(*view, "nvs.model.av_crop=0")
    assert len({default, crop, full_frame}) == 3
    assert full_frame == spec("~nvs.model.av_warp", "~nvs.model.av_source_size", "~nvs.model.av_crop")
    assert crop == spec("~nvs.model.av_warp", "~nvs.model.av_source_size", "nvs.model.av_crop=0.36")
    assert spec(*view[:1], "nvs.model.av_crop=0.36", "nvs.model.av_source_size=128") not in (crop, default)
    assert spec("~nvs.model.av_crop") == default and spec("nvs.model.av_source_size=64") != default


@pytest.mark.slow
def test_smoke_pipeline_results_cache_and_shared_seeds(smoke_run, tmp_path):
    first, first_err = smoke_run.stdout, smoke_run.stderr
    assert not [n for n in NOISE if n in first + first_err]  # a quiet start: no library announcements
    for bar in ("eval lift av_synih", "eval lift AV-only"):  # a progress bar for each evaluation
        assert f"{bar}: 100%" in first_err, first_err[-2000:]
    for stage in ("[collect] 3 demos", "[nvs] trained", "[policy] trained agentview+robot0_eye_in_hand fmp",
                  "[policy] trained agentview fmp"):
        assert stage in first, first
    res = smoke_run.results
    assert res["task"] == "lift" and res["views"] == "av_synih" and res["backbone"] == "fmp"
    assert res["protocol"] == "direct" and set(res["protocols"]) == {"direct", "two_stage"}
    assert res["seeds"] == [0, 1] and len(res["success"]) == 2 and all(len(r) == 2 for r in res["success"])
    assert all(v in (0, 1) for r in res["success"] for v in r)
    assert 0.0 <= res["success_rate_mean"] <= 1.0 and res["success_rate_std"] >= 0.0
    assert {"psnr", "ssim", "ms_per_frame"} <= set(res["nvs"]) and res["nvs"]["ms_per_frame"] > 0
    assert res["nvs"]["model"]["av_warp"] is True  # the default synthesizer reads the reprojected agent view
    assert (smoke_run.data / "artifacts" / "nvs" / res["nvs"]["artifact"] / "nvs").is_dir()
    two = res["protocols"]["two_stage"]
    assert two["recoveries"] == sum(a == 0 and d == 1 for ra, rd in zip(two["av_only"]["success"], res["success"])
                                    for a, d in zip(ra, rd))

    data = smoke_run.copy_data(tmp_path / "data")
    second = train_cli(data, f"hydra.run.dir={tmp_path / 'run2'}")
    assert "trained" not in second, second
    assert second.count("reusing") >= 4

    assert "[eval] reusing" in second  # the two-stage protocol's AV-only evaluation ran once

    third = train_cli(data, "views=av", f"hydra.run.dir={tmp_path / 'run3'}")
    assert "trained" not in third  # the AV-only policy was built for the two-stage protocol
    assert "[eval] reusing" in third  # and evaluated on these seeds (no videos on smoke)
    av = json.loads((tmp_path / "run3" / "results.json").read_text())
    assert av["views"] == "av" and av["seeds"] == res["seeds"]
    assert av["success"] == two["av_only"]["success"]
    evals = list((tmp_path / "data").glob("artifacts/eval/*/trials.json"))
    assert len(evals) == 1 and json.loads(evals[0].read_text())["success"] == av["success"]
    spec = json.loads((evals[0].parent / "spec.json").read_text())
    assert spec["seeds"] == av["seeds"] and (tmp_path / "data" / "artifacts" / "policy" / spec["policy"]).is_dir()


@pytest.mark.slow
def test_multirun_over_views_shares_models_across_jobs_and_gathers_one_table(smoke_run, tmp_path):
    """`--multirun views=av,av_gtih,av_synih`: the jobs run one after the other in one process and
    train each policy once (the AV policy, the dual-view policy av_gtih and av_synih share; here on
    the smoke run's demonstrations and synthesizer), evaluate the same seeds, record a video each;
    `python -m synih.report` gathers them into one table and chart."""
    sweep = tmp_path / "sweep"
    data = smoke_run.copy_data(tmp_path / "data", without=("policy", "eval"))
    out = subprocess.run([sys.executable, "train.py", "--multirun", "profile=smoke", "logger=none", "threads=1",
                          "views=av,av_gtih,av_synih", "eval.videos=1", data, f"hydra.sweep.dir={sweep}"],
                         cwd=ROOT, capture_output=True, text=True, timeout=1500)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    log = out.stdout
    assert "[collect] reusing" in log and "[nvs] trained" not in log, log
    assert log.count("[policy] trained") == 2, log  # av, then the dual view shared by av_gtih and av_synih
    assert "job 1/3 eval lift av" in out.stderr and "job 3/3 eval lift av_synih" in out.stderr  # the sweep's position
    runs = {r["views"]: r for r in (json.loads(p.read_text()) for p in sorted(sweep.glob("*/results.json")))}
    assert set(runs) == {"av", "av_gtih", "av_synih"}
    assert len({tuple(r["seeds"]) for r in runs.values()}) == 1
    assert runs["av_synih"]["protocols"]["two_stage"]["av_only"]["success"] == runs["av"]["success"]
    assert all(r["errors"] == [] for r in runs.values())
    assert len(list(sweep.glob("*/videos/seed0_repeat0.mp4"))) == 3
    report = subprocess.run([sys.executable, "-m", "synih.report", str(sweep)], cwd=ROOT, capture_output=True,
                            text=True, timeout=300)
    assert report.returncode == 0, report.stderr[-3000:]
    header = (sweep / "results.md").read_text().splitlines()[0]
    assert header == ("| task | AV | AV+GT-IH | AV+Syn-IH | AV+Syn-IH (two-stage) | AV retry | two-stage GT-IH "
                      "| direct recovery | synthesizer | NVS PSNR / SSIM | NVS ms/frame |")
    assert (sweep / "results.png").stat().st_size > 1000


@pytest.mark.slow
def test_two_stage_reads_the_committed_av_trials_on_a_machine_without_the_av_policy(smoke_run, tmp_path):
    """`eval.av_only=results`: the two-stage protocol takes its AV-only trials from the AV run's
    committed results (same setup, same AV policy by its recorded artifact hash) instead of
    training and evaluating the AV policy again; they are the trials running it gives, the file
    is named in results.json, and a file of another setup is a one-line error naming it."""
    import shutil

    from synih.artifacts import find

    data, results = smoke_run.copy_data(tmp_path / "data"), f"results.dir={tmp_path / 'results'}"
    train_cli(data, results, "views=av", f"hydra.run.dir={tmp_path / 'av'}")  # reuses the AV policy and its trials
    committed = tmp_path / "results" / "smoke" / "lift" / "av.json"
    av = json.loads(committed.read_text())
    (av_policy,) = find(tmp_path / "data" / "artifacts", "policy", cameras=["agentview"])
    assert av["artifacts"] == {"policy": av_policy.name}
    shutil.rmtree(av_policy)  # a machine with the synthesizer and the dual-view policy only
    shutil.rmtree(tmp_path / "data" / "artifacts" / "eval")

    out = train_cli(data, results, "views=av_synih", "eval.av_only=results", f"hydra.run.dir={tmp_path / 'synih'}")
    assert "trained" not in out and f"[eval] AV-only trials read from {committed}" in out, out
    assert not (av_policy / "DONE").exists()  # nor was it trained again
    res = json.loads((tmp_path / "synih" / "results.json").read_text())
    two = res["protocols"]["two_stage"]
    assert two["av_only"]["from"] == str(committed) and two["av_only"]["success"] == av["success"]
    assert two["av_only"]["success"] == smoke_run.results["protocols"]["two_stage"]["av_only"]["success"]
    assert res["artifacts"] == {"policy": smoke_run.results["artifacts"]["policy"], "av_only": av_policy.name}
    assert res["trained_on"]["av_only"] == av["trained_on"]["policy"]

    committed.write_text(json.dumps({**av, "max_steps": av["max_steps"] + 1}))
    other = subprocess.run([sys.executable, "train.py", "profile=smoke", "logger=none", "threads=1", data, results,
                            "views=av_synih", "eval.av_only=results", f"hydra.run.dir={tmp_path / 'other'}"],
                           cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert other.returncode != 0 and "Traceback" not in other.stdout + other.stderr
    assert f"{committed} has max_steps={av['max_steps'] + 1}, this run's is {av['max_steps']}" in other.stderr


@pytest.mark.slow
def test_joblib_launcher_runs_jobs_concurrently_with_the_results_they_get_alone(smoke_run, tmp_path):
    """Two smoke jobs at once on one data root (collection and models shared under locks), each
    with the trials it gets when it runs alone on a root of its own (the session's smoke run,
    which trained and evaluated the same AV policy)."""
    sweep = tmp_path / "sweep"
    out = subprocess.run([sys.executable, "train.py", "--multirun", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2",
                          "profile=smoke", "logger=none", "task=lift", "views=av,av_gtih",
                          f"data.root={tmp_path / 'shared'}", f"hydra.sweep.dir={sweep}"],
                         cwd=ROOT, capture_output=True, text=True, timeout=1500)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert out.stdout.count("[collect] 3 demos") == 1  # one job collected, the other waited for it
    started = [(sweep / str(i) / ".hydra" / "config.yaml").stat().st_mtime for i in (0, 1)]
    finished = [(sweep / str(i) / "results.json").stat().st_mtime for i in (0, 1)]
    assert max(started) < min(finished)  # both ran at the same time
    shared = [json.loads((sweep / str(i) / "results.json").read_text()) for i in (0, 1)]
    assert [r["views"] for r in shared] == ["av", "av_gtih"]
    alone = smoke_run.results["protocols"]["two_stage"]["av_only"]
    assert shared[0]["success"] == alone["success"]  # the same trials as on a machine of its own
    from safetensors.torch import load_file

    from synih.artifacts import find

    weights = [load_file(find(root / "artifacts", "policy", cameras=["agentview"])[0] / "policy" / "model.safetensors")
               for root in (tmp_path / "shared", smoke_run.data)]
    assert weights[0].keys() == weights[1].keys() and all((weights[0][k] == weights[1][k]).all() for k in weights[0])
    record = json.loads((find(smoke_run.data / "artifacts", "policy")[0] / "policy" / "task.json").read_text())
    assert record == {"task": "lift", "env_name": "Lift", "robot": "Panda"}  # where deployment runs it


@pytest.mark.slow
def test_policy_trained_on_synthesized_in_hand_views_is_an_artifact_of_its_own(smoke_run, tmp_path):
    """policy.train.synth_ih_prob > 0: the synthesizer renders every training frame once (cached
    beside the buffer), the dual-view policy trains on them and gets its own hash; the AV-only
    policy and the synthesizer are shared with the paper's run; 0 leaves hashes unchanged."""
    data = smoke_run.copy_data(tmp_path / "data")
    out = train_cli(data, "views=av_synih", "policy.train.synth_ih_prob=1.0", "results.arm=cotrain",
                 f"hydra.run.dir={tmp_path / 'run1'}")
    assert "synthesized in-hand training frames" in out and "[policy] trained agentview+robot0_eye_in_hand-synth1 fmp" in out
    synth = list((tmp_path / "data").glob("lift/demos.buffer/synth/*/train/meta.json"))
    assert len(synth) == 1
    from synih.artifacts import find

    policies = find(tmp_path / "data" / "artifacts", "policy", cameras=["agentview", "robot0_eye_in_hand"])
    assert len(policies) == 2  # the paper's dual-view policy and the co-trained one
    again = train_cli(data, "views=av_gtih", "policy.train.synth_ih_prob=0.0", f"hydra.run.dir={tmp_path / 'run2'}")
    assert "[policy] trained" not in again and "[nvs] trained" not in again  # 0 is the default: the paper's policy
    res = json.loads((tmp_path / "run1" / "results.json").read_text())
    assert res["views"] == "av_synih" and res["errors"] == []


@pytest.mark.slow
def test_stage_curve_evaluates_each_kept_checkpoint_and_its_last_point_is_the_trained_policy(smoke_run, tmp_path):
    """`stage=curve` keeps the checkpoints it is told to, without changing the policy's cache key
    (the smoke run's dual-view policy is reused), and evaluates each one's EMA weights on the
    evaluation's seeds; the last point is the policy that `stage=eval` evaluates (same trials), and
    the report tables and plots the curve."""
    data, results = smoke_run.copy_data(tmp_path / "data"), f"results.dir={tmp_path / 'results'}"
    out = train_cli(data, results, "views=av_gtih", "stage=curve", "policy.train.keep_checkpoints=5",
                 f"hydra.run.dir={tmp_path / 'curve'}")
    curve = json.loads((tmp_path / "curve" / "curve.json").read_text())
    assert curve["kind"] == "learning_curve" and (curve["task"], curve["views"]) == ("lift", "av_gtih")
    assert [p["step"] for p in curve["points"]] == [10, 20]  # smoke: checkpoint_every 10, 20 steps
    assert curve["seeds"] == [0, 1] and all(len(p["success"]) == 2 and len(p["success"][0]) == 2 for p in curve["points"])
    assert "[policy] reusing" in out and "trained" not in out  # keep_checkpoints is not in the key
    assert "[curve] step 10:" in out and (tmp_path / "curve" / "curve.png").stat().st_size > 0
    assert json.loads((tmp_path / "results" / "curves" / "smoke" / "lift" / "av_gtih.json").read_text()) == curve
    assert curve["setting"] == {"num_demos": 3, "image_size": [32, 32], "obs_horizon": 2, "width": 8,
                                "batch_size": 8} and curve["arm"] is None
    # a setting beyond the task's defaults is kept apart under its arm, beside the default curve
    train_cli(data, results, "views=av_gtih", "stage=curve", "policy.train.keep_checkpoints=5", "results.arm=wide",
              f"hydra.run.dir={tmp_path / 'curve_arm'}")
    arm = json.loads((tmp_path / "results" / "curves" / "smoke-wide" / "lift" / "av_gtih.json").read_text())
    assert arm["arm"] == "wide" and arm["points"] == curve["points"]

    evaluated = train_cli(data, "views=av_gtih", "stage=eval", f"hydra.run.dir={tmp_path / 'eval'}")
    assert "[policy] reusing" in evaluated and "trained" not in evaluated
    res = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert res["success"] == curve["points"][-1]["success"]

    report = subprocess.run([sys.executable, "-m", "synih.report", str(tmp_path / "results" / "curves")], cwd=ROOT,
                            capture_output=True, text=True, timeout=300)
    assert report.returncode == 0, report.stderr[-2000:]
    table = (tmp_path / "results" / "curves" / "curves.md").read_text()
    assert "| lift | " in table and "step 10" in table and "step 20" in table
    assert "| 3 demos, 32 px, obs 2, width 8, batch 8 | " in table
    assert "| 3 demos, 32 px, obs 2, width 8, batch 8 (wide) | " in table


@pytest.mark.slow
def test_multi_task_prior_is_trained_once_and_adapted_to_each_target(smoke_run, tmp_path):
    """`nvs.pretrain.tasks`: a synthesizer trained on other tasks' demonstrations (its own cached
    artifact), then adapted to the target task by LoRA or full fine-tuning; a second adaptation
    reuses the prior; each stage=nvs run records its held-out metrics, which the report tables;
    a missing prior task is a one-line error before any work."""
    import torch

    from synih.artifacts import find
    from synih.modules.nvs import load_nvs

    data = smoke_run.copy_data(tmp_path / "data")  # its Lift demonstrations are the target's
    assert "[collect] 3 demos" in train_cli(data, "stage=collect", "task=can", f"hydra.run.dir={tmp_path / 'can'}")
    prior = ["stage=nvs", "nvs.pretrain.tasks=[can]", "nvs.pretrain.num_steps=10", *AGENT_VIEW]
    lora = train_cli(data, *prior, "nvs.train.finetune=lora", "nvs.train.lora_rank=4", "nvs.train.lora_alpha=8",
                  f"hydra.run.dir={tmp_path / 'lora'}")
    assert "[nvs] trained the small prior on can" in lora and "[nvs] trained small on lift" in lora
    full = train_cli(data, *prior, "nvs.train.num_demos=1", f"hydra.run.dir={tmp_path / 'full'}")
    assert "[nvs] reusing the prior" in full and "[nvs] trained small on lift" in full
    as_is = train_cli(data, *prior, "++nvs.frozen=true", f"hydra.run.dir={tmp_path / 'as_is'}")
    assert "[nvs] reusing the prior" in as_is and "trained" not in as_is

    root = tmp_path / "data" / "artifacts"
    (prior_entry,) = [p.parent for p in root.glob("nvs_prior/*/spec.json")]
    spec = json.loads((prior_entry / "spec.json").read_text())
    assert spec["tasks"] == ["can"] and spec["train"]["num_steps"] == 10 and spec["train"]["finetune"] == "full"
    targets = find(root, "nvs", prior=prior_entry.name)
    assert len(targets) == 2  # LoRA and full fine-tuning of the one prior
    base = load_nvs(prior_entry / "nvs").state_dict()
    for target in targets:
        tuned = load_nvs(target / "nvs").state_dict()
        assert tuned.keys() == base.keys() and any(not torch.equal(tuned[k], base[k]) for k in base)

    records = {name: json.loads((tmp_path / name / "nvs_metrics.json").read_text()) for name in ("lora", "full", "as_is")}
    assert [records[n]["adaptation"] for n in ("lora", "full", "as_is")] == ["prior + lora", "prior + full", "prior as is"]
    assert records["full"]["num_demos"] == 1 and records["lora"]["num_demos"] is None and records["lora"]["train_demos"] == 2
    assert all(r["prior_tasks"] == ["can"] and r["task"] == "lift" and r["psnr"] > 0 for r in records.values())
    assert "[nvs] held out" in as_is
    report = subprocess.run([sys.executable, "-m", "synih.report", str(tmp_path)], cwd=ROOT, capture_output=True,
                            text=True, timeout=300)
    assert report.returncode == 0, report.stderr[-2000:]
    table = (tmp_path / "nvs_metrics.md").read_text()
    assert "| lift | prior + full (can) | 1 |" in table and "| lift | prior as is (can) | 0 |" in table  # no target demos
    assert (tmp_path / "nvs_metrics.png").stat().st_size > 0

    missing = subprocess.run([sys.executable, "train.py", "profile=smoke", "logger=none", data, "stage=nvs",
                              "nvs.pretrain.tasks=[stack]", f"hydra.run.dir={tmp_path / 'missing'}"],
                             cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert missing.returncode != 0 and "Traceback" not in missing.stdout + missing.stderr
    assert "no demonstrations of stack at" in missing.stderr and "stage=collect task=stack" in missing.stderr


@pytest.mark.slow
def test_a_synthesizer_reading_a_finer_agent_view_trains_on_rerendered_demos_and_acts_through_the_env(smoke_run,
                                                                                                     tmp_path):
    """nvs.model.av_source_size: the demonstrations are re-rendered once at that size for the
    synthesizer's training; at evaluation the env renders the agent view a second time at it; the
    policies are the paper's own (shared, not retrained) and the synthesized image the policy's
    size (that 0 keeps the default synthesizer's key is the hash test's above)."""
    data = smoke_run.copy_data(tmp_path / "data")
    base = train_cli(data, *AGENT_VIEW, "stage=nvs", f"hydra.run.dir={tmp_path / 'base'}")
    out = train_cli(data, *AGENT_VIEW, "nvs.model.av_source_size=64", f"hydra.run.dir={tmp_path / 'fine'}")
    assert "[nvs] rendered 3 demonstrations at 64 px" in out and "[nvs] trained small on lift" in out
    assert "[policy] trained" not in out and out.count("[policy] reusing") == 2
    res = json.loads((tmp_path / "fine" / "results.json").read_text())
    assert res["nvs"]["model"]["av_source_size"] == 64 and res["errors"] == []
    assert res["nvs"]["artifact"] != _synthesizer(tmp_path / "base")
    assert res["nvs"]["psnr"] > 0 and res["nvs"]["ms_per_frame"] > 0
    rendered = tmp_path / "data" / "lift" / "demos.64px.hdf5"
    from synih.data.hdf5 import open_dataset

    with open_dataset(rendered) as r:
        assert r.episode(r.demos[0]).obs["obs/agentview_image"].shape[1:] == (64, 64, 3)
    again = train_cli(data, *AGENT_VIEW, "nvs.model.av_source_size=64", "stage=nvs", f"hydra.run.dir={tmp_path / 'again'}")
    assert "[nvs] reusing" in again and "rendered" not in again
    assert "[nvs] trained" in base
    warp = ["nvs.model.av_source_size=64", "nvs.model.av_warp=true", "nvs.model.av_crop=0"]
    out = train_cli(data, *warp, f"hydra.run.dir={tmp_path / 'warp'}")  # reprojected from the env's depth at evaluation
    assert "[nvs] reprojected" in out and "[nvs] trained small on lift" in out and "[policy] trained" not in out
    res = json.loads((tmp_path / "warp" / "results.json").read_text())
    assert res["nvs"]["model"]["av_warp"] is True and res["errors"] == [] and res["nvs"]["psnr"] > 0
    assert (tmp_path / "data" / "lift" / "demos.warp16.from64px" / "train" / "meta.json").exists()


@pytest.mark.slow
def test_an_onpolicy_round_trains_the_synthesizer_further_on_the_trials_the_policy_drives(smoke_run, tmp_path):
    """nvs.onpolicy.rounds=1: the paper's dual-view policy acts on round 0's synthesized view on
    fresh seeds with the real in-hand camera rendered; round 0's synthesizer then trains further
    on the demonstrations plus those frames and is the one evaluated; the policies are shared and
    a second run reuses the frames and the synthesizer."""
    data = smoke_run.copy_data(tmp_path / "data")
    base = train_cli(data, *AGENT_VIEW, "stage=nvs", f"hydra.run.dir={tmp_path / 'base'}")
    rounds = (*AGENT_VIEW, "nvs.onpolicy.rounds=1", "nvs.onpolicy.trials=2", "nvs.onpolicy.num_steps=4")
    out = train_cli(data, *rounds, "eval.videos=1", f"hydra.run.dir={tmp_path / 'round1'}")
    assert "[nvs] on-policy round 1: 2 trials" in out and "[nvs] round 1: trained" in out
    assert "[policy] trained" not in out and out.count("[policy] reusing") >= 2
    from synih.artifacts import find

    (collected,) = find(tmp_path / "data" / "artifacts", "nvs_onpolicy")
    spec = json.loads((collected / "spec.json").read_text())
    first = _synthesizer(tmp_path / "base")
    assert spec["synthesizer"] == first and spec["seeds"] == [1_000_000, 1_000_001]
    assert spec["env"]["seed"] == 1_000_000  # not the evaluation's scene
    trials = json.loads((collected / "trials.json").read_text())
    res = json.loads((tmp_path / "round1" / "results.json").read_text())
    (trained,) = find(tmp_path / "data" / "artifacts", "nvs", base=first)
    assert res["nvs"]["artifact"] == trained.name != first
    assert json.loads((trained / "spec.json").read_text())["onpolicy_frames"] == [collected.name]
    assert trials["frames"] == sum(t["frames"] for t in trials["trials"]) > 2
    assert res["errors"] == [] and res["nvs"]["closed_loop"]["psnr"] > 0
    again = train_cli(data, *rounds, "stage=nvs", f"hydra.run.dir={tmp_path / 'again'}")
    assert "[nvs] reusing" in again and "on-policy round" not in again and "trained" not in again
    assert "[nvs] trained" in base
