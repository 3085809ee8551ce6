"""train.py beyond one process: a sweep of Slurm jobs on a real one-node cluster
(scripts/slurm_local.sh) sharing one data root, a cancelled job resubmitted and resumed, and one
policy trained data-parallel by torchrun and by a Slurm job of two tasks (gloo on the CPU)."""

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import ROOT
from omegaconf import OmegaConf

from synih import keys

SCRIPT = ROOT / "scripts" / "slurm_local.sh"
SMOKE = ("profile=smoke", "logger=none", "threads=1")


@pytest.fixture(scope="module")
def slurm(tmp_path_factory):
    """A running one-node cluster for this module; yields the environment its clients need."""
    missing = [exe for exe in ("munged", "slurmctld", "slurmd", "sbatch") if shutil.which(exe) is None]
    if missing:
        pytest.skip(f"no {', '.join(missing)}: the Debian packages slurm-wlm and munge are not installed (scripts/install.sh installs them as root)")
    if os.geteuid() != 0:
        pytest.skip("scripts/slurm_local.sh runs the Slurm daemons as root")
    folder = tmp_path_factory.mktemp("slurm")
    out = subprocess.run(["bash", str(SCRIPT), "start", str(folder)], capture_output=True, text=True, timeout=120)
    if out.returncode != 0:
        pytest.skip(f"the local Slurm cluster does not start here: {(out.stderr.strip().splitlines() or ['no output'])[-1]}")
    env = {**os.environ, "SLURM_CONF": out.stdout.strip().removeprefix("export SLURM_CONF=")}
    try:
        yield env
    finally:
        subprocess.run(["bash", str(SCRIPT), "stop", str(folder)], capture_output=True, timeout=120)


def sweep_cmd(*overrides) -> list[str]:
    return [sys.executable, "train.py", "--multirun", "hydra/launcher=slurm_local", *SMOKE, *overrides]


def submit(env, *overrides, timeout=900) -> str:
    """Run a sweep through the cluster to its end (asserted to exit 0); its output."""
    out = subprocess.run(sweep_cmd(*overrides), cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out.stdout + out.stderr


def job_states(env, job_id: str) -> dict[str, str]:
    """{job id: Slurm state} of a job or of every task of a job array (``N_K`` ids)."""
    out = subprocess.run(["scontrol", "-o", "show", "job", job_id], env=env, capture_output=True, text=True, timeout=30)
    states = {}
    for line in out.stdout.splitlines():
        f = dict(re.findall(r"(\w+)=(\S*)", line))
        jid = f"{f['ArrayJobId']}_{f['ArrayTaskId']}" if f.get("ArrayTaskId", "N/A") != "N/A" else f["JobId"]
        states[jid] = f["JobState"]
    return states


def settled_states(env, job_id: str, timeout: float = 120) -> dict[str, str]:
    """:func:`job_states` once no task is pending or running any more (a task's process still
    exits after its result is written, which is when the launcher returns)."""
    deadline = time.monotonic() + timeout
    while True:
        states = job_states(env, job_id)
        if not {"PENDING", "RUNNING", "COMPLETING"} & set(states.values()) or time.monotonic() > deadline:
            return states
        time.sleep(0.5)


def jobs(sweep: Path) -> set[str]:
    """The ids of the Slurm jobs a sweep submitted (submitit's folder per job)."""
    return {p.name for p in (sweep / ".submitit").iterdir() if p.is_dir()}


def job_log(sweep: Path, job_id: str, task: int = 0) -> str:
    """What task ``task`` of Slurm job ``job_id`` printed (submitit's log in the sweep dir)."""
    return (sweep / ".submitit" / job_id / f"{job_id}_{task}_log.out").read_text()


def policies(data: Path) -> dict[tuple[str, ...], Path]:
    """The built policy artifacts under a data root, by the cameras they read."""
    built = [d for d in (data / "artifacts" / "policy").iterdir() if (d / "DONE").exists()]
    return {tuple(json.loads((d / "spec.json").read_text())["cameras"]): d for d in built}


@pytest.mark.slow  # two smoke pipelines as the Slurm jobs of one array on one data root: ~2 min
def test_a_sweep_runs_as_slurm_jobs_that_share_one_data_root(slurm, smoke_run, tmp_path):
    """views=av,av_synih: two Slurm jobs of one array on one data root without its demonstrations and
    policies. One collects while the other waits on the file's lock (or, when Slurm starts it after
    the collection ended, reuses the file); the synthesizer (copied) is
    reused; each policy key is trained once though both jobs need the AV-only one; each job writes
    its results.json."""
    from synih.data.buffer import fingerprint

    data, sweep = tmp_path / "data", tmp_path / "sweep"
    smoke_run.copy_data(data, without=("policy", "eval"))
    (data / "lift" / "demos.hdf5").unlink()
    submit(slurm, "task=lift", "views=av,av_synih", f"data.root={data}", f"hydra.sweep.dir={sweep}")

    job_ids = [str(OmegaConf.load(sweep / str(n) / ".hydra" / "hydra.yaml").hydra.job.id) for n in (0, 1)]
    assert all(re.fullmatch(r"\d+_[01]", j) for j in job_ids), job_ids  # the tasks of one Slurm job array
    assert settled_states(slurm, job_ids[0].split("_")[0]) == dict.fromkeys(job_ids, "COMPLETED")
    logs = [job_log(sweep, j) for j in job_ids]

    collected = ["[collect] 3 demos of lift" in log for log in logs]
    assert sum(collected) == 1  # one collection; the other job waited on its lock, or (started later) reused it
    other = logs[collected.index(False)]
    assert "waiting for the collection of" in other or "[collect] reusing" in other, other[-2000:]
    assert fingerprint(data / "lift" / "demos.hdf5") == fingerprint(smoke_run.data / "lift" / "demos.hdf5")
    assert not any("[nvs] trained" in log for log in logs) and len(list((data / "artifacts" / "nvs").glob("*/DONE"))) == 1
    built = policies(data)
    assert sorted(built) == [(keys.AGENTVIEW,), (keys.AGENTVIEW, keys.EYE_IN_HAND)]
    assert sum(log.count("[policy] trained agentview fmp") for log in logs) == 1  # needed by both jobs, trained once
    assert {d.name for d in built.values()} == {d.name for d in policies(smoke_run.data).values()}  # the keys of one process
    assert len(list((data / "artifacts" / "eval").glob("*/DONE"))) == 1  # the AV-only trials: evaluated once

    for n, views in enumerate(("av", "av_synih")):
        results = json.loads((sweep / str(n) / "results.json").read_text())
        assert (results["task"], results["views"]) == ("lift", views)
        assert len(results["success"]) == len(results["seeds"]) == 2
    assert "two_stage" in json.loads((sweep / "1" / "results.json").read_text())["protocols"]


@pytest.mark.slow  # a Slurm job of two training tasks, cancelled, then resubmitted: ~2.5 min
def test_a_cancelled_data_parallel_job_resubmitted_resumes_from_its_checkpoint(slurm, smoke_run, tmp_path):
    """hydra.launcher.tasks_per_node=2: one Slurm job whose two tasks train one policy (gloo).
    scancel after its first checkpoint; the same command again starts a new job that resumes from
    the newest checkpoint and finishes the artifact, which records the two processes."""
    data, sweep = tmp_path / "data", tmp_path / "sweep"
    smoke_run.copy_data(data, without=("policy", "eval"))
    # a smoke step takes milliseconds: 390 steps after the first checkpoint outlast the scancel
    args = ("hydra.launcher.tasks_per_node=2", "stage=policy", "views=av", "policy.train.num_steps=400",
            "policy.train.checkpoint_every=10", f"data.root={data}", f"hydra.sweep.dir={sweep}")
    launcher_log = tmp_path / "launcher.log"
    with open(launcher_log, "w") as log:
        first = subprocess.Popen(sweep_cmd(*args), cwd=ROOT, env=slurm, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 600
        while not list((data / "artifacts" / "policy").glob("*/checkpoints/step_*")):
            assert time.monotonic() < deadline and first.poll() is None, launcher_log.read_text()[-3000:]
            time.sleep(0.05)
        (job,) = jobs(sweep)
        subprocess.run(["scancel", job], env=slurm, check=True, timeout=30)
        assert settled_states(slurm, job) == {job: "CANCELLED"}
    finally:
        first.terminate()  # without accounting (no sacct) the launcher cannot see a cancelled job end
        first.wait(timeout=60)
    (art,) = [d for d in (data / "artifacts" / "policy").iterdir() if d.is_dir()]
    assert not (art / "DONE").exists()
    saved = sorted(p.name for p in (art / "checkpoints").glob("step_*"))  # complete ones (a killed write leaves a .tmp)
    assert saved and saved[-1] < "step_00000400", saved

    submit(slurm, *args)
    (new_job,) = jobs(sweep) - {job}
    assert settled_states(slurm, new_job) == {new_job: "COMPLETED"}
    log0, log1 = job_log(sweep, new_job, 0), job_log(sweep, new_job, 1)
    assert "rank 0 of 2: data-parallel (gloo)" in log0 and "rank 1 of 2: data-parallel (gloo)" in log1
    resumed = re.search(r"\[policy\] resuming from (\S+)", log0)
    assert resumed and Path(resumed.group(1)).name == saved[-1] and "[policy] trained agentview fmp" in log0
    assert (art / "DONE").exists()
    last = art / "checkpoints" / "step_00000400"
    assert json.loads((last / "config.json").read_text())["world_size"] == 2


@pytest.mark.slow  # two torchrun workers importing the pipeline and training 20 steps: ~45 s
def test_torchrun_trains_the_policy_artifact_one_process_would(smoke_run, tmp_path):
    """torchrun --nproc_per_node=2 train.py stage=policy (gloo): the artifact has the key of the
    smoke run's single-process AV-only policy, rank 0 alone wrote it, and it loads like that one."""
    from synih.data import load_buffer
    from synih.modules.policy import load_policy

    data = tmp_path / "data"
    smoke_run.copy_data(data, without=("policy", "eval"))
    out = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                          "train.py", "stage=policy", "views=av", *SMOKE, f"data.root={data}",
                          f"hydra.run.dir={tmp_path / 'run'}"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "rank 0 of 2: data-parallel (gloo)" in out.stdout and "rank 1 of 2: data-parallel (gloo)" in out.stdout
    assert out.stdout.count("[policy] trained agentview fmp") == 1  # rank 0 reports, the others wait

    (art,) = policies(data).values()
    single = policies(smoke_run.data)[(keys.AGENTVIEW,)]
    assert art.name == single.name and (art / "spec.json").read_text() == (single / "spec.json").read_text()
    assert json.loads((art / "checkpoints" / "step_00000020" / "config.json").read_text())["world_size"] == 2
    ours, theirs = load_policy(art / "policy"), load_policy(single / "policy")
    assert ours.config == theirs.config
    mine, ref = ours.state_dict(), theirs.state_dict()
    assert {k: v.shape for k, v in mine.items()} == {k: v.shape for k, v in ref.items()}
    for name in ("action_normalizer", "proprio_normalizer"):  # both fitted to the same demonstrations
        assert all(torch.equal(v, ref[k]) for k, v in mine.items() if k.startswith(name))
    assert not all(torch.equal(v, ref[k]) for k, v in mine.items())  # trained on other batches: other weights
    cfg = ours.config
    windows = load_buffer(data / "lift" / "demos.hdf5").policy_windows(
        "train", batch_size=2, obs_horizon=cfg.obs_horizon, pred_horizon=cfg.pred_horizon,
        action_horizon=cfg.n_action_steps, obs_keys=(*cfg.image_keys, *keys.PROPRIO_KEYS),
        generator=torch.Generator().manual_seed(0))
    chunk = ours.predict_action(windows.sample(), generator=torch.Generator().manual_seed(0))
    assert chunk.shape == (2, cfg.pred_horizon, cfg.action_dim) and torch.isfinite(chunk).all()


def test_several_processes_train_the_policy_stage_only(monkeypatch, tmp_path):
    """WORLD_SIZE > 1 (torchrun's variable) with another stage: a one-line error before any work."""
    from hydra import compose, initialize_config_dir

    from synih.pipeline import run

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=["stage=all", *SMOKE, f"data.root={tmp_path}"])
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(ValueError, match=r"^config stage=all: 2 processes .* in stage=policy only; run the other stages in one process$"):
        run(cfg)
    assert not any(tmp_path.iterdir())
