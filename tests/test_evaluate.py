"""The evaluation protocol on constructed examples: seeds, summary statistics, two-stage counting."""

import json

import numpy as np
import pytest

from synih.evaluate import build_results, eval_seeds, success_summary, two_stage, write_results


def test_eval_seeds_are_small_and_shared():
    assert eval_seeds(50) == list(range(50))
    assert eval_seeds(3, seed_start=7) == [7, 8, 9]
    with pytest.raises(ValueError, match="10_000_000"):
        eval_seeds(10, seed_start=9_999_995)


def test_summary_mean_and_std_are_over_repeats():
    s = np.array([[1, 0, 1], [1, 1, 0], [0, 0, 1], [1, 0, 1]])  # 4 seeds x 3 repeats
    out = success_summary(s)
    rates = [3 / 4, 1 / 4, 3 / 4]
    assert out["success"] == s.tolist()
    assert out["success_rate_mean"] == pytest.approx(np.mean(rates))
    assert out["success_rate_std"] == pytest.approx(np.std(rates))
    with pytest.raises(ValueError, match="0/1"):
        success_summary(np.array([[2]]))


def test_two_stage_counts_recoveries_only_on_av_failures():
    av = np.array([[1, 0], [0, 0], [1, 1]])
    dual = np.array([[0, 1], [1, 0], [0, 0]])  # dual fails where AV succeeded: must not matter
    combined, recoveries = two_stage(av, dual)
    assert combined.tolist() == [[1, 1], [1, 0], [1, 1]]
    assert recoveries == 2


def test_results_schema_for_av_synih(tmp_path):
    direct = np.array([[1, 1, 0], [0, 1, 1]])
    av = np.array([[1, 0, 0], [0, 0, 1]])
    res = build_results("lift", "av_synih", "fmp", [0, 1], direct, av_only=av,
                        nvs={"psnr": 22.5, "ssim": 0.9, "ms_per_frame": 12.0})
    path = write_results(tmp_path, res)
    back = json.loads(path.read_text())
    for key in ("task", "views", "backbone", "protocol", "seeds", "success", "success_rate_mean",
                "success_rate_std", "nvs"):
        assert key in back
    assert back["protocol"] == "direct" and set(back["protocols"]) == {"direct", "two_stage"}
    assert back["protocols"]["two_stage"]["recoveries"] == 2
    assert back["protocols"]["two_stage"]["success"] == [[1, 1, 0], [0, 1, 1]]
    with pytest.raises(ValueError, match="AV-only"):
        build_results("lift", "av_synih", "fmp", [0, 1], direct)
    with pytest.raises(ValueError, match="nvs metrics"):
        build_results("lift", "av_synih", "fmp", [0, 1], direct, av_only=av)


def test_report_table_csv_and_chart_from_a_sweep(tmp_path):
    from synih.report import main

    seeds = [0, 1]
    runs = {"av": np.array([[1, 0], [0, 0]]), "av_gtih": np.array([[1, 1], [1, 0]]),
            "av_synih": np.array([[1, 1], [0, 1]])}
    for i, (views, s) in enumerate(runs.items()):
        kw = dict(av_only=runs["av"], nvs={"psnr": 21.0, "ssim": 0.8, "ms_per_frame": 5.0}) if views == "av_synih" else {}
        write_results(tmp_path / str(i), build_results("lift", views, "fmp", seeds, s, **kw))
    main([str(tmp_path)])
    table = (tmp_path / "results.md").read_text()
    assert "| lift | 0.25 ± 0.25 | 0.75 ± 0.25 | 0.75 ± 0.25 | 0.75 ± 0.25 | 21.00 dB / 0.800 | 5.0 |" in table
    rows = (tmp_path / "results.csv").read_text().splitlines()
    assert rows[0].startswith("task,config") and len(rows) == 5
    assert (tmp_path / "results.png").stat().st_size > 1000
