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
