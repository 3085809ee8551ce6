"""End to end: `python train.py profile=smoke` collects, trains NVS and both policies, evaluates,
and writes a valid results.json; a second run reuses every cached artifact; another view config
evaluates on the same seeds."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _train(*overrides, cwd=ROOT):
    out = subprocess.run([sys.executable, "train.py", "profile=smoke", "logger=none", "threads=1", *overrides],
                         cwd=cwd, capture_output=True, text=True, timeout=1500)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out.stdout


@pytest.mark.slow
def test_smoke_pipeline_results_cache_and_shared_seeds(tmp_path):
    data = f"data.root={tmp_path / 'data'}"
    first = _train(data, f"hydra.run.dir={tmp_path / 'run1'}")
    for stage in ("[collect] 3 demos", "[nvs] trained", "[policy] trained av_synih", "[policy] trained av fmp"):
        assert stage in first, first
    res = json.loads((tmp_path / "run1" / "results.json").read_text())
    assert res["task"] == "lift" and res["views"] == "av_synih" and res["backbone"] == "fmp"
    assert res["protocol"] == "direct" and set(res["protocols"]) == {"direct", "two_stage"}
    assert res["seeds"] == [0, 1] and len(res["success"]) == 2 and all(len(r) == 2 for r in res["success"])
    assert all(v in (0, 1) for r in res["success"] for v in r)
    assert 0.0 <= res["success_rate_mean"] <= 1.0 and res["success_rate_std"] >= 0.0
    assert {"psnr", "ssim", "ms_per_frame"} <= set(res["nvs"]) and res["nvs"]["ms_per_frame"] > 0
    two = res["protocols"]["two_stage"]
    assert two["recoveries"] == sum(a == 0 and d == 1 for ra, rd in zip(two["av_only"]["success"], res["success"])
                                    for a, d in zip(ra, rd))

    second = _train(data, f"hydra.run.dir={tmp_path / 'run2'}")
    assert "trained" not in second, second
    assert second.count("reusing") >= 4

    third = _train(data, "views=av", f"hydra.run.dir={tmp_path / 'run3'}")
    assert "trained" not in third  # the AV-only policy was built for the two-stage protocol
    av = json.loads((tmp_path / "run3" / "results.json").read_text())
    assert av["views"] == "av" and av["seeds"] == res["seeds"]
    assert av["success"] == two["av_only"]["success"]  # same seeds, same noise: same trials
