"""bench/gpu_check.py in its reduced CPU mode: the same sections a GPU run measures, one JSON and
one table naming the machine. No test asserts a time."""

from __future__ import annotations

import json

import bench_scripts
import pytest


def _gpu_check():
    return bench_scripts.load("gpu_check")


@pytest.mark.slow
def test_reduced_check_measures_every_section_and_names_the_card(smoke_run, tmp_path, capsys):
    out, pipeline = tmp_path / "gpu_check.json", tmp_path / "pipeline"
    smoke_run.copy_data(pipeline / "data")  # the pipeline section runs end to end on the session's smoke models
    # the smoke pipeline's ceiling is for a hung run, not a time limit: a busy machine takes minutes
    result = _gpu_check().main(["--reduced", "--device", "cpu", "--out", str(out), "--pipeline-timeout", "1800",
                                "--pipeline-dir", str(pipeline)])
    printed = capsys.readouterr().out
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    assert result["card"].startswith("CPU") and f"GPU check on {result['card']}" in printed
    names = [r["name"] for r in result["synthesis"]]
    assert names[0] == "ddim50_cfg fp32" and "ddim1 bf16" in names and not any("compile" in n for n in names)
    rows = {r["name"]: r for r in result["synthesis"]}
    assert rows["ddim50_cfg fp32"]["unet_calls"] == 100 and rows["ddim1 bf16"]["unet_calls"] == 1
    assert rows["ddim50_cfg fp32"]["speedup"] == pytest.approx(1.0)
    assert all(r["ms_per_frame"] > 0 for r in result["synthesis"])
    control = {(r["views"], r["setting"]): r for r in result["control"]}
    assert set(control) == {("av_gtih", "-"), ("av_synih", "ddim1 bf16"), ("av_synih", "ddim4_cfg bf16")}
    assert control[("av_synih", "ddim1 bf16")]["synth_frames"] > 0 and control[("av_gtih", "-")]["synth_frames"] == 0
    assert all(r["queries"] == 2 and r["control_hz"] > 0 for r in control.values())
    assert result["policy_train"]["batch"] == 8 and result["policy_train"]["steps_per_s"] > 0
    pipe = result["pipeline"]
    assert pipe["ok"], pipe["tail"]
    assert "profile=smoke" in pipe["command"] and "views=av_synih" in pipe["command"]
    assert "| pipeline smoke | profile=smoke views=av_synih | ok |" in printed
    assert json.loads((pipeline / "run" / "results.json").read_text())["success"] == pipe["success"]


def test_unknown_section_is_refused(capsys):
    with pytest.raises(SystemExit):
        _gpu_check().main(["--sections", "synthesis,warp_drive"])
    assert "--sections: unknown ['warp_drive']" in capsys.readouterr().err
