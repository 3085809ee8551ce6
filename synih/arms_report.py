"""The arms table and chart: each arm of an experiment (``results/<profile>-<arm>/``) against its
default (``results/<profile>/``), acting on synthesized in-hand views from the first step.

    python -m synih.report results --arms cpu    # -> arms_cpu.md, arms_cpu.png
"""

from __future__ import annotations

from pathlib import Path

from synih.experiment import training_seed
from synih.report import GAIN_MIN, grouped_bars, load_results, pm, recovery_share


def load_arms(root: str | Path, profile: str) -> dict[str, list[dict]]:
    """arm -> its results, from the committed layout: ``root/<profile>/`` is the default arm,
    each ``root/<profile>-<arm>/`` one beyond it (folders without a synthesized-view result, such
    as a longer-trained policy's, are skipped)."""
    arms = {}
    for folder in [Path(root) / profile, *sorted(Path(root).glob(f"{profile}-*/"))]:
        results = load_results(folder) if folder.is_dir() and any(folder.rglob("*.json")) else []
        if any(r.get("in_hand_source") == "nvs" for r in results):
            arms["default" if folder.name == profile else folder.name.removeprefix(f"{profile}-")] = results
    if "default" not in arms:
        raise FileNotFoundError(f"{Path(root) / profile}: no synthesized-view results of the default arm")
    return arms


def arm_rows(arms: dict[str, list[dict]]) -> list[dict]:
    """One row per (task, arm) with a synthesized-view result: the AV-only success (the arm's
    two-stage AV-only trials), AV+GT-IH of the default arm (the gap every arm is measured
    against) and of the arm's own policy where it has one, direct and two-stage success, the
    direct recovery ``(direct - AV) / (AV+GT-IH - AV)`` (None under ``GAIN_MIN``), the
    synthesizer's held-out PSNR (whole frame, varying pixels) and, where recorded, its PSNR along
    the policy's own trials (``nvs.closed_loop``)."""
    def by_source(results):  # training seed 0's: every arm and its reference on the same policies
        return {(r["task"], r.get("in_hand_source")): r for r in results if training_seed(r) == 0}

    default = by_source(arms["default"])
    rows = []
    for arm, results in arms.items():
        own = by_source(results)
        for (task, source), r in sorted(own.items()):
            if source != "nvs":
                continue
            av_only = r["protocols"]["two_stage"]["av_only"]
            av = av_only["success_rate_mean"]
            gt = default.get((task, "render"))
            gt_mean = gt["success_rate_mean"] if gt else None
            own_gt = own.get((task, "render")) if arm != "default" else None
            nvs = r.get("nvs") or {}
            rows.append({"task": task, "arm": arm, "av": av, "av_std": av_only["success_rate_std"], "gtih": gt_mean,
                         "gtih_std": gt["success_rate_std"] if gt else None,
                         "own_gtih": own_gt["success_rate_mean"] if own_gt else None,
                         "direct": (r["success_rate_mean"], r["success_rate_std"]),
                         "two_stage": r["protocols"]["two_stage"]["success_rate_mean"],
                         "recovery": None if gt is None else recovery_share(r["success_rate_mean"], av, gt_mean),
                         "psnr": nvs.get("psnr"), "psnr_mask": nvs.get("psnr_mask"),
                         "closed_loop": (nvs.get("closed_loop") or {}).get("psnr"),
                         "trials": (len(r["seeds"]), r.get("repeats") or len(r["success"][0]))})
    return sorted(rows, key=lambda row: (row["task"], row["arm"] != "default", row["arm"]))


def arms_table(rows: list[dict]) -> str:
    """Markdown: tasks x arms, direct and two-stage success, the direct recovery, NVS PSNR."""
    def f(x, fmt="{:.2f}"):
        return "–" if x is None else fmt.format(x)

    lines = ["| task | arm | AV | AV+GT-IH | own policy, real IH | direct | two-stage | direct recovery "
             "| NVS PSNR dB | varying pixels dB | closed-loop dB |", "|" + "---|" * 11]
    for r in rows:
        lines.append(f"| {r['task']} | {r['arm']} | {f(r['av'])} | {f(r['gtih'])} | {f(r['own_gtih'])} | "
                     f"{pm(*r['direct'])} | {f(r['two_stage'])} | {f(r['recovery'], '{:.0%}')} | "
                     f"{f(r['psnr'])} | {f(r['psnr_mask'])} | {f(r['closed_loop'])} |")
    trials = sorted({r["trials"] for r in rows})
    lines += ["", "success rate over " + ", ".join(f"{a} seeds x {b} repeats" for a, b in trials)
              + "; AV: the arm's two-stage AV-only trials; AV+GT-IH: the default arm's dual-view policy on the real "
              "in-hand view; own policy, real IH: the arm's own dual-view policy where it trained one",
              f"direct recovery: (direct - AV) / (AV+GT-IH - AV); – where that gain is under {GAIN_MIN:.2f}",
              "NVS PSNR: held-out demonstration frames; closed-loop: the synthesized view against the real one at "
              "each query of the recorded trials (nvs.closed_loop; – where none was recorded)"]
    return "\n".join(lines)


def arms_bars(rows: list[dict]) -> tuple[list[str], list[str], dict[tuple[str, str], tuple[float, float]]]:
    """(tasks, series, values) of the arms chart: per task the default arm's AV-only success (an
    arm with retrained policies has its own, in the table) and AV+GT-IH, then each arm's direct."""
    tasks = sorted({r["task"] for r in rows})
    arms = list(dict.fromkeys(r["arm"] for r in rows))
    values = {}
    for r in sorted(rows, key=lambda row: row["arm"] != "default"):  # the default arm's AV first
        values.setdefault((r["task"], "AV"), (r["av"], r["av_std"]))
        if r["gtih"] is not None:
            values[(r["task"], "AV+GT-IH")] = (r["gtih"], r["gtih_std"])
        values[(r["task"], f"direct: {r['arm']}")] = r["direct"]
    return tasks, ["AV", "AV+GT-IH", *(f"direct: {a}" for a in arms)], values


def arms_chart(rows: list[dict], path: Path) -> None:
    """Grouped bars per task: AV, AV+GT-IH, then each arm's direct success (±1 std)."""
    grouped_bars(*arms_bars(rows), path, title="acting on synthesized in-hand views from the first step, per arm")
