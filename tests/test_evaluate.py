"""The evaluation protocol on constructed examples: seeds, summary statistics, two-stage counting,
errored trials; the sweep report; the Slurm launcher config."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from synih.evaluate import build_results, closed_loop_synthesis, eval_seeds, success_summary, two_stage, write_results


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
    res = build_results("lift", "av_synih", "fmp", [0, 1], direct, av_only=av, in_hand_source="nvs",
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
        build_results("lift", "av_synih", "fmp", [0, 1], direct, in_hand_source="nvs")
    with pytest.raises(ValueError, match="nvs metrics"):
        build_results("lift", "av_synih", "fmp", [0, 1], direct, av_only=av, in_hand_source="nvs")


def test_closed_loop_synthesis_scores_each_recorded_trial_and_all_their_queries():
    success = np.array([[1, 0], [0, 0]])
    out = closed_loop_synthesis([5, 6], success, {(6, 0): [10.0], (5, 1): [14.0, 18.0, 16.0]})
    assert out["psnr"] == 14.5  # every query counts once
    assert out["trials"] == [{"seed": 5, "repeat": 1, "success": 0, "queries": 3, "psnr": 16.0},
                             {"seed": 6, "repeat": 0, "success": 0, "queries": 1, "psnr": 10.0}]
    assert closed_loop_synthesis([5, 6], success, {}) is None


def test_errored_trials_are_left_out_of_every_rate_and_listed():
    ma = np.ma.array
    direct = ma([[1, 0], [1, 1], [0, 1]], mask=[[0, 0], [0, 1], [0, 0]])  # (seed 5, repeat 1) errored
    av = ma([[0, 1], [0, 0], [1, 0]], mask=[[0, 0], [0, 0], [1, 0]])  # (seed 6, repeat 0) errored
    s = success_summary(direct)
    assert s["success"] == [[1, 0], [1, None], [0, 1]] and s["trials"] == 5
    assert s["success_rate_mean"] == pytest.approx(np.mean([2 / 3, 1 / 2]))  # repeat 1: seeds 4 and 6 only
    combined, recoveries = two_stage(av, direct)
    # recoveries at (4, 0), (5, 0), (6, 1); (5, 1): AV fails, the re-run errored -> error;
    # (6, 0): the AV trial errored -> error, whatever the dual-view trial did
    assert combined.tolist() == [[1, 1], [1, None], [None, 1]] and recoveries == 3
    errors = [(5, 1, "worker died")]
    res = build_results("lift", "av_synih", "fmp", [4, 5, 6], direct, av_only=av, errors=errors, in_hand_source="nvs",
                        av_only_errors=[(6, 0, "worker died")], nvs={"psnr": 20.0, "ssim": 0.8, "ms_per_frame": 3.0})
    assert res["errors"] == [{"seed": 5, "repeat": 1, "message": "worker died"}]
    assert res["protocols"]["two_stage"]["av_only"]["errors"][0]["seed"] == 6
    assert res["protocols"]["two_stage"]["trials"] == 4
    json.dumps(res)  # the None entries serialise as null
    with pytest.raises(ValueError, match="1 errored trials but 0 error records"):
        build_results("lift", "av", "fmp", [4, 5, 6], direct)
    with pytest.raises(ValueError, match="seed 4 repeat 0 names no errored trial"):
        build_results("lift", "av", "fmp", [4, 5, 6], direct, errors=[*errors, (4, 0, "x")])
    with pytest.raises(ValueError, match="every trial errored"):
        success_summary(ma([[1]], mask=[[1]]))


def test_report_counts_errored_trials_apart_from_the_rate(tmp_path):
    from synih.report import format_results

    s = np.ma.array([[1, 0], [1, 1]], mask=[[0, 0], [1, 0]])
    res = build_results("lift", "av", "fmp", [0, 1], s, errors=[(1, 0, "worker died")])
    table = format_results([res])
    assert "| lift | 0.75 ± 0.25 (1 err) |" in table and "left out of the rate" in table


def test_report_table_csv_and_chart_from_a_sweep(tmp_path):
    from synih.report import main

    seeds = [0, 1]
    runs = {"av": np.array([[1, 0], [0, 0]]), "av_gtih": np.array([[1, 1], [1, 0]]),
            "av_synih": np.array([[1, 1], [0, 1]])}
    sources = {"av": ("none", "AV"), "av_gtih": ("render", "AV+GT-IH"), "av_synih": ("nvs", "AV+Syn-IH")}
    for i, (views, s) in enumerate(reversed(runs.items())):  # any order: columns follow the in-hand source
        kw = dict(av_only=runs["av"], nvs={"psnr": 21.0, "ssim": 0.8, "ms_per_frame": 5.0,
                                                         "model": {"av_warp": True}}) if views == "av_synih" else {}
        source, label = sources[views]
        write_results(tmp_path / str(i), build_results("lift", views, "fmp", seeds, s, in_hand_source=source,
                                                       label=label, **kw))
    main([str(tmp_path)])
    table = (tmp_path / "results.md").read_text()
    assert ("| task | AV | AV+GT-IH | AV+Syn-IH | AV+Syn-IH (two-stage) | AV retry | two-stage GT-IH | direct recovery "
            "| synthesizer | NVS PSNR / SSIM | NVS ms/frame |") in table
    # AV retry: seed 0's failed repeat 1 retried by its repeat 0 (a success); two-stage GT-IH: AV or AV+GT-IH
    assert ("| lift | 0.25 ± 0.25 | 0.75 ± 0.25 | 0.75 ± 0.25 | 0.75 ± 0.25 | 0.50 ± 0.00 | 0.75 ± 0.25 | 100% [100%, 100%] "
            "| reprojected | 21.00 dB / 0.800 | 5.0 |") in table
    rows = (tmp_path / "results.csv").read_text().splitlines()
    assert rows[0].startswith("task,config,training_seed") and len(rows) == 1 + 6 * 2  # per seed, then over seeds
    assert (tmp_path / "results.png").stat().st_size > 1000


def _sweep_results(av_only_from_av: bool = True) -> list[dict]:
    seeds = [0, 1]
    av, dual = np.array([[1, 0], [0, 0]]), np.array([[1, 1], [0, 1]])
    av_only = av if av_only_from_av else np.array([[0, 0], [0, 0]])
    return [build_results("can", "av", "fmp", seeds, av, in_hand_source="none"),
            build_results("can", "av_gtih", "fmp", seeds, np.array([[1, 1], [1, 0]]), in_hand_source="render"),
            build_results("can", "av_synih", "fmp", seeds, dual, av_only=av_only, in_hand_source="nvs",
                          nvs={"psnr": 21.0, "ssim": 0.8, "ms_per_frame": 5.0, "model": {"av_warp": True}})]


def test_published_results_regenerate_the_table_from_the_committed_layout(tmp_path):
    from synih.report import check_consistency, load_results, main, publish

    paths = [publish(r, tmp_path, "cpu") for r in _sweep_results()]
    assert [p.relative_to(tmp_path).as_posix() for p in paths] == ["cpu/can/av.json", "cpu/can/av_gtih.json",
                                                                  "cpu/can/av_synih.json"]
    assert publish(_sweep_results()[0], tmp_path, "cpu", arm="cotrain") == tmp_path / "cpu-cotrain/can/av.json"
    (tmp_path / "cpu" / "can" / "notes.json").write_text('{"not": "a result"}')  # other JSON is skipped
    loaded = load_results(tmp_path / "cpu")
    assert len(loaded) == 3 and check_consistency(loaded) == []
    main([str(tmp_path / "cpu"), "--out", str(tmp_path / "report")])
    table = (tmp_path / "report" / "results.md").read_text()
    assert "| can | 0.25 ± 0.25 | 0.75 ± 0.25 | 0.75 ± 0.25 | 0.75 ± 0.25 | 0.50 ± 0.00 | 0.75 ± 0.25 | 100% [100%, 100%] |" in table
    with pytest.raises(FileNotFoundError, match="no results.json"):
        load_results(tmp_path / "report")


def test_direct_recovery_is_the_share_of_the_in_hand_gain_kept_and_blank_for_small_gains():
    from synih.report import direct_recovery, format_results

    seeds = [0, 1]

    def task(name, av, gtih, synih):
        return [build_results(name, "av", "fmp", seeds, np.array(av), in_hand_source="none"),
                build_results(name, "av_gtih", "fmp", seeds, np.array(gtih), in_hand_source="render"),
                build_results(name, "av_synih", "fmp", seeds, np.array(synih), av_only=np.array(av), in_hand_source="nvs",
                              nvs={"psnr": 20.0, "ssim": 0.8, "ms_per_frame": 5.0})]

    results = (task("can", [[1, 0], [0, 0]], [[1, 1], [1, 1]], [[0, 0], [0, 0]])  # 0.25 -> 1.00, direct 0.00
               + task("lift", [[1, 1], [1, 0]], [[1, 1], [1, 1]], [[1, 1], [1, 1]])  # gain 0.25: 100%
               + task("stack", [[1, 1], [1, 1]], [[1, 1], [1, 1]], [[0, 0], [0, 0]]))  # no gain: no share
    shares = direct_recovery(results)
    assert shares["can"] == pytest.approx(-1 / 3) and shares["lift"] == pytest.approx(1.0) and shares["stack"] is None
    table = format_results(results)
    assert "| can | 0.25 ± 0.25 | 1.00 ± 0.00 | 0.00 ± 0.00 | 0.25 ± 0.25 | 0.50 ± 0.00 | 1.00 ± 0.00 | -33% [-100%, 0%] |" in table
    assert "| lift | 0.75 ± 0.25 | 1.00 ± 0.00 | 1.00 ± 0.00 | 1.00 ± 0.00 | 1.00 ± 0.00 | 1.00 ± 0.00 | 100% [100%, ∞] |" in table
    assert "| stack | 1.00 ± 0.00 | 1.00 ± 0.00 | 0.00 ± 0.00 | 1.00 ± 0.00 | 1.00 ± 0.00 | 1.00 ± 0.00 | – |" in table
    # can's evaluation seeds keep -1 and 0 of the gain, lift's seed 0 has no gain (an unbounded share)
    assert direct_recovery(results[:2]) == {}  # no synthesized view: no column
    more_av = build_results("can", "av", "fmp", seeds, np.array([[1, 1], [1, 1]]), in_hand_source="none", training_seed=1)
    assert direct_recovery([*results[:3], more_av])["can"] == pytest.approx(-1 / 3)  # seed 1 ran AV alone: left out
    assert "direct recovery" not in format_results(results[:2])


def test_recovery_interval_redraws_the_evaluation_seeds_alike_in_every_arm_and_training_seed():
    from synih.report import direct_recovery, recovery_interval

    seeds = [0, 1]

    def one_seed(k, av, gtih, synih):
        return [build_results("can", "av", "fmp", seeds, np.array(av), in_hand_source="none", training_seed=k),
                build_results("can", "av_gtih", "fmp", seeds, np.array(gtih), in_hand_source="render", training_seed=k),
                build_results("can", "av_synih", "fmp", seeds, np.array(synih), av_only=np.array(av),
                              in_hand_source="nvs", nvs={"psnr": 20.0, "ssim": 0.8, "ms_per_frame": 5.0},
                              training_seed=k)]

    # evaluation seed 0 keeps all of the gain at both training seeds, seed 1 none of it: a draw of
    # seeds (0, 0) keeps 100 %, (1, 1) 0 %, a mixed one 50 %; a draw that redrew the seeds apart per
    # arm or training seed would give other shares (e.g. 1/3 or 2/3)
    results = one_seed(0, [[0, 0], [0, 0]], [[1, 1], [1, 1]], [[1, 1], [0, 0]]) \
        + one_seed(1, [[0, 0], [0, 0]], [[1, 1], [1, 1]], [[1, 1], [0, 0]])
    assert direct_recovery(results)["can"] == pytest.approx(0.5)
    assert recovery_interval(results) == {"can": (0.0, 1.0)}
    assert recovery_interval(results, level=0.2) == {"can": (0.5, 0.5)}  # the middle 20 %: the mixed draws
    assert recovery_interval(results) == recovery_interval(results)  # a fixed draw: the same table every time
    # every evaluation seed alike: no spread
    same = one_seed(0, [[0, 0], [0, 0]], [[1, 1], [1, 1]], [[1, 0], [1, 0]])
    assert recovery_interval(same) == {"can": (0.5, 0.5)}
    # a draw without gain (evaluation seed 1 here) makes the share unbounded above
    flat = one_seed(0, [[0, 0], [1, 1]], [[1, 1], [1, 1]], [[1, 1], [1, 1]])
    lo, hi = recovery_interval(flat)["can"]
    assert lo == pytest.approx(1.0) and hi == np.inf
    # arms on other repeats cannot be redrawn in pairs: no interval, the share stays
    fewer = [*same[:2], build_results("can", "av_synih", "fmp", seeds, np.array([[1], [1]]), av_only=np.array([[0], [0]]),
                                      in_hand_source="nvs", nvs={"psnr": 20.0, "ssim": 0.8, "ms_per_frame": 5.0})]
    assert direct_recovery(fewer)["can"] == pytest.approx(1.0) and recovery_interval(fewer) == {}


def test_training_seeds_are_published_apart_and_the_table_shows_their_mean_and_spread(tmp_path):
    from synih.report import check_consistency, format_results, in_hand_gain, load_results, main, publish

    seeds = [0, 1]

    def one_seed(k, av, gtih, synih, psnr=20.0, ssim=0.8):
        # seed 0 as the files written before seeds and the training record were kept
        extra = {"training_seed": k, "trained_on": {"policy": {"precision": "fp32", "processor": "CPU X"}}} if k else {}
        return [build_results("can", "av", "fmp", seeds, np.array(av), in_hand_source="none", **extra),
                build_results("can", "av_gtih", "fmp", seeds, np.array(gtih), in_hand_source="render", **extra),
                build_results("can", "av_synih", "fmp", seeds, np.array(synih), av_only=np.array(av),
                              in_hand_source="nvs", nvs={"psnr": psnr, "ssim": ssim, "ms_per_frame": 5.0}, **extra)]

    runs = (one_seed(0, [[0, 0], [0, 0]], [[1, 1], [1, 1]], [[1, 1], [1, 0]])     # AV 0.00, GT-IH 1.00, direct 0.75
            + one_seed(1, [[1, 0], [0, 0]], [[1, 1], [1, 0]], [[1, 1], [0, 0]])   # 0.25, 0.75, 0.50
            + one_seed(2, [[1, 1], [0, 0]], [[1, 1], [1, 1]], [[1, 1], [1, 1]], 21.0, 0.7))  # 0.50, 1.00, 1.00; retrained synthesizer
    paths = [publish(r, tmp_path, "cpu") for r in runs]
    assert sorted(p.name for p in paths if p.name.startswith("av.")) == ["av.json", "av.seed1.json", "av.seed2.json"]
    loaded = load_results(tmp_path / "cpu")
    assert len(loaded) == 9 and check_consistency(loaded) == []
    gain = in_hand_gain(loaded)["can"]
    assert gain[0] == pytest.approx(2 / 3) and gain[1] == pytest.approx(np.std([1.0, 0.5, 0.5]))
    main([str(tmp_path / "cpu"), "--out", str(tmp_path / "report")])
    table = (tmp_path / "report" / "results.md").read_text()
    av, gt, direct = np.array([0, 0.25, 0.5]), np.array([1, 0.75, 1]), np.array([0.75, 0.5, 1])
    recovery = (direct.mean() - av.mean()) / (gt.mean() - av.mean())
    assert (f"| can | {av.mean():.2f} ± {av.std():.2f} | {gt.mean():.2f} ± {gt.std():.2f} | "
            f"{direct.mean():.2f} ± {direct.std():.2f} |") in table
    assert f"| {recovery:.0%} [" in table and "mean ± std over policy training seeds (3 per cell)" in table
    assert "policy training: fp32 on CPU X (training seed 1, 2); unrecorded (training seed 0)" in table
    assert "| 20.00–21.00 dB / 0.700–0.800 |" in table  # the seeds' synthesizers differ: their range
    partial = format_results([r for r in loaded if (r["views"], r.get("training_seed")) != ("av_synih", 2)])
    assert f"| {direct[:2].mean():.2f} ± {direct[:2].std():.2f}² |" in partial  # two seeds of three: marked
    assert f"| {av.mean():.2f} ± {av.std():.2f} |" in partial and "(2/3 per cell)" in partial
    assert partial.count("²") == 5 and "; ² 2 training seeds" in partial  # direct, two-stage, both controls, the key
    rows = [r.split(",") for r in (tmp_path / "report" / "results.csv").read_text().splitlines()]
    assert [r[2] for r in rows if r[1] == "av"] == ["0", "1", "2", "all"]
    bad = dict(runs[5], protocols={**runs[5]["protocols"], "two_stage": runs[2]["protocols"]["two_stage"]})
    assert check_consistency([*runs[3:5], bad]) == [
        "can/av_synih (training seed 1): two-stage trials are not 'AV-only or direct' trial by trial",
        "can/av_synih (training seed 1): two-stage AV-only trials differ from the av run's"]


def test_arms_table_compares_each_arm_to_the_default_arms_gap(tmp_path):
    from synih.arms_report import arm_rows, arms_bars, load_arms
    from synih.report import main, publish

    seeds = [0, 1]
    av = np.array([[1, 0], [0, 0]])  # 0.25; the default arm's AV+GT-IH 0.75: a gain of 0.50
    for r in _sweep_results():
        publish(r, tmp_path, "cpu")
    cotrain = [build_results("can", "av_gtih", "fmp", seeds, np.array([[1, 1], [1, 1]]), in_hand_source="render"),
               build_results("can", "av_synih", "fmp", seeds, np.array([[1, 1], [1, 0]]), av_only=av,
                             in_hand_source="nvs", nvs={"psnr": 22.0, "psnr_mask": 19.5, "ssim": 0.8, "ms_per_frame": 5.0,
                                                        "closed_loop": {"psnr": 15.25, "trials": []}})]
    for r in cotrain:
        publish(r, tmp_path, "cpu", arm="cotrain")
    publish(build_results("can", "av_gtih", "fmp", seeds, av, in_hand_source="render"), tmp_path, "cpu", arm="long")
    main([str(tmp_path), "--arms", "cpu"])
    table = (tmp_path / "arms_cpu.md").read_text()
    assert "| can | default | 0.25 | 0.75 | – | 0.75 ± 0.25 | 0.75 | 100% | 21.00 | – | – |" in table
    assert "| can | cotrain | 0.25 | 0.75 | 1.00 | 0.75 ± 0.25 | 0.75 | 100% | 22.00 | 19.50 | 15.25 |" in table
    assert "long" not in table  # no synthesized-view result: not an arm of this comparison
    retrained = build_results("can", "av_synih", "fmp", seeds, np.array([[1, 1], [1, 0]]), av_only=np.ones((2, 2), int),
                              in_hand_source="nvs", nvs={"psnr": 22.0, "ssim": 0.8, "ms_per_frame": 5.0})
    publish(retrained, tmp_path, "cpu", arm="retrained")  # its own AV-only policy: 1.00 in its row only
    tasks, series, values = arms_bars(arm_rows(load_arms(tmp_path, "cpu")))
    assert tasks == ["can"] and series[:2] == ["AV", "AV+GT-IH"] and "direct: retrained" in series
    assert values[("can", "AV")] == (0.25, 0.25) and values[("can", "AV+GT-IH")][0] == 0.75
    assert (tmp_path / "arms_cpu.png").stat().st_size > 1000
    with pytest.raises(FileNotFoundError, match="default arm"):
        main([str(tmp_path), "--arms", "paper"])


def test_series_colors_stay_distinct_past_the_default_cycle():
    """An arms chart has a bar series per arm; past matplotlib's 10 colours each keeps its own."""
    from synih.report import series_colors

    assert series_colors(3) == [None, None, None]  # the default cycle, as every smaller chart draws
    for n in (11, 23, 40):
        assert len(set(series_colors(n))) == n
    assert len(series_colors(41)) == 41


def test_consistency_names_each_way_a_sweep_is_not_one_experiment():
    from synih.report import check_consistency

    assert check_consistency(_sweep_results(av_only_from_av=False)) == [
        "can/av_synih: two-stage AV-only trials differ from the av run's"]
    runs = _sweep_results()
    runs[2]["protocols"]["two_stage"]["success"][0][1] = 0  # AV failed, direct succeeded: two-stage must be 1
    assert check_consistency(runs) == ["can/av_synih: two-stage trials are not 'AV-only or direct' trial by trial"]
    runs = _sweep_results()
    runs[1] = build_results("can", "av_gtih", "fmp", [0, 2], np.array([[1, 1], [1, 0]]), in_hand_source="render")
    assert check_consistency(runs)[0].startswith("can: view configs differ in seeds or repeats")


# --- sweeps on a cluster ----------------------------------------------------------------------------
ROOT = Path(__file__).resolve().parents[1]


def test_slurm_launcher_composes_with_one_gpu_per_job_and_overridable_keys():
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=["hydra/launcher=slurm", "hydra.launcher.partition=gpu",
                                                       "hydra.launcher.timeout_min=90"], return_hydra_config=True)
    launcher = cfg.hydra.launcher
    assert launcher._target_ == "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
    assert launcher.gpus_per_node == 1 and launcher.tasks_per_node == 1 and launcher.nodes == 1
    assert launcher.partition == "gpu" and launcher.timeout_min == 90
    assert launcher.cpus_per_task >= 1 and launcher.mem_gb >= 1


def test_cli_selects_the_slurm_launcher():
    # (Hydra refuses --cfg together with --multirun; the launcher config is the same either way)
    out = subprocess.run([sys.executable, "train.py", "hydra/launcher=slurm", "--cfg", "hydra"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "SlurmLauncher" in out.stdout and "gpus_per_node: 1" in out.stdout


def test_committed_av_only_trials_are_read_from_the_av_run_of_the_same_setup_and_nothing_else(tmp_path):
    """``eval.av_only=results``: the AV-only trials (errored ones masked) come from the committed
    ``av.seed<K>.json`` of the same setup; another policy, other seeds or a malformed file is a
    one-line error naming the file."""
    import dataclasses

    from hydra import compose, initialize_config_dir

    from synih.report import publish
    from synih.stages.evaluation import committed_av_only
    from synih.stages.settings import settings_from

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=["profile=smoke", "views=av_synih", "seed=1",
                                                       f"results.dir={tmp_path}", "eval.av_only=results"])
    e = dataclasses.replace(settings_from(cfg).eval, profile="smoke")  # the profile's name is Hydra's runtime choice
    seeds, reps, limit = list(range(e.trials.num_seeds)), e.trials.repeats, e.trials.max_steps
    with pytest.raises(FileNotFoundError, match="av.seed1.json not found; expected the AV run's results"):
        committed_av_only(e, "abc")
    av = np.ma.array(np.ones((len(seeds), reps), dtype=int), mask=np.zeros((len(seeds), reps)))
    av[0, 0], av.mask[-1, -1] = 0, True
    res = build_results("lift", "av", "fmp", seeds, av, errors=[(seeds[-1], reps - 1, "worker died")], max_steps=limit,
                        profile="smoke", training_seed=1, artifacts={"policy": "abc"}, trained_on={"policy": {"precision": "fp32"}})
    path = publish(res, tmp_path, "smoke")
    assert path == tmp_path / "smoke" / "lift" / "av.seed1.json"
    found, ev, trained = committed_av_only(e, "abc")
    assert found == path and trained == {"precision": "fp32"}
    assert ev.success.tolist() == av.tolist() and ev.errors == [(seeds[-1], reps - 1, "worker died")]
    with pytest.raises(ValueError, match="was run by the AV policy abc, this config's is xyz"):
        committed_av_only(e, "xyz")
    for change, message in [({"seeds": seeds[1:]}, "has seeds="), ({"training_seed": 2}, "has training_seed=2"),
                            ({"success": [[1]]}, "success is not per seed a list of"),
                            ({"success": [[0.5] * reps] * len(seeds)}, "success is not per seed a list of")]:
        path.write_text(json.dumps({**res, **change}))
        with pytest.raises(ValueError, match=message):
            committed_av_only(e, "abc")
    path.write_text("{")
    with pytest.raises(ValueError, match="is not a results.json"):
        committed_av_only(e, "abc")
