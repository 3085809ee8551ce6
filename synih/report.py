"""Results tables and the paper's grouped bar chart, from the ``results.json`` of runs.

    python -m synih.report multirun/2026-12-13/12-00-00     # -> results.md, results.csv, results.png

Rows are tasks, columns the view configs (AV, AV+GT-IH, AV+Syn-IH; for AV+Syn-IH also the
paper's two-stage protocol), cells ``mean ± std`` of the success rate over repeats.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
from pathlib import Path

COLUMNS = [("av", "direct", "AV"), ("av_gtih", "direct", "AV+GT-IH"), ("av_synih", "direct", "AV+Syn-IH"),
           ("av_synih", "two_stage", "AV+Syn-IH (two-stage)")]


def load_results(root: str | Path) -> list[dict]:
    """Every ``results.json`` below ``root`` (a run or a multirun directory)."""
    paths = sorted(Path(root).rglob("results.json"))
    if not paths:
        raise FileNotFoundError(f"{root}: no results.json below this directory")
    out = []
    for p in paths:
        try:
            r = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{p}: not valid JSON ({e})") from None
        r["_path"] = str(p)
        out.append(r)
    return out


def _cells(results: list[dict]) -> dict[tuple[str, str], dict]:
    """(task, column label) -> {mean, std, backbone, nvs}; the last run wins on duplicates."""
    cells = {}
    for r in results:
        for views, protocol, label in COLUMNS:
            if r["views"] != views:
                continue
            p = r.get("protocols", {}).get(protocol) if protocol != "direct" else r
            if p is None:
                continue
            cells[(r["task"], label)] = {"mean": p["success_rate_mean"], "std": p["success_rate_std"],
                                         "n": len(r["seeds"]), "repeats": r.get("repeats"), "nvs": r.get("nvs")}
    return cells


def format_results(results: list[dict]) -> str:
    """Markdown table: tasks x view configs, ``mean ± std`` success, plus NVS metrics if any."""
    cells = _cells(results)
    tasks = sorted({t for t, _ in cells})
    labels = [label for _, _, label in COLUMNS if any((t, label) in cells for t in tasks)]
    lines = ["| task | " + " | ".join(labels) + " | NVS PSNR / SSIM | NVS ms/frame |",
             "|---|" + "---|" * len(labels) + "---|---|"]
    for t in tasks:
        row = [f"{cells[(t, lab)]['mean']:.2f} ± {cells[(t, lab)]['std']:.2f}" if (t, lab) in cells else "–" for lab in labels]
        nvs = next((cells[(t, lab)]["nvs"] for lab in labels if (t, lab) in cells and cells[(t, lab)]["nvs"]), None)
        psnr = f"{nvs['psnr']:.2f} dB / {nvs['ssim']:.3f}" if nvs else "–"
        ms = f"{nvs['ms_per_frame']:.1f}" if nvs and "ms_per_frame" in nvs else "–"
        lines.append(f"| {t} | " + " | ".join(row) + f" | {psnr} | {ms} |")
    n = {(c["n"], c["repeats"]) for c in cells.values()}
    lines.append("")
    lines.append("success rate, mean ± std over repeats; " + ", ".join(f"{a} seeds x {b} repeats" for a, b in sorted(n)))
    return "\n".join(lines)


def write_csv(results: list[dict], path: Path) -> None:
    cells = _cells(results)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["task", "config", "success_rate_mean", "success_rate_std", "seeds", "repeats"])
        for (t, label), c in sorted(cells.items()):
            w.writerow([t, label, c["mean"], c["std"], c["n"], c["repeats"]])
    os.replace(tmp, path)


def bar_chart(results: list[dict], path: Path) -> None:
    """The paper's grouped bars: one group per task, one bar per view config, ±1 std error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    cells = _cells(results)
    tasks = sorted({t for t, _ in cells})
    labels = [label for _, _, label in COLUMNS if any((t, label) in cells for t in tasks)]
    width = 0.8 / max(len(labels), 1)
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(tasks), 3.6))
    x = np.arange(len(tasks))
    for i, label in enumerate(labels):
        means = [cells.get((t, label), {}).get("mean", np.nan) for t in tasks]
        stds = [cells.get((t, label), {}).get("std", 0.0) for t in tasks]
        ax.bar(x + (i - (len(labels) - 1) / 2) * width, means, width, yerr=stds, capsize=3, label=label)
    ax.set_xticks(x, tasks)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    os.replace(tmp, path)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root", help="a run or multirun directory holding results.json files")
    ap.add_argument("--out", default=None, help="output directory (default: root)")
    args = ap.parse_args(argv)
    results = load_results(args.root)
    out = Path(args.out or args.root)
    out.mkdir(parents=True, exist_ok=True)
    table = format_results(results)
    tmp = out / f".results.md.{os.getpid()}.tmp"
    tmp.write_text(table + "\n")
    os.replace(tmp, out / "results.md")
    write_csv(results, out / "results.csv")
    bar_chart(results, out / "results.png")
    print(table)
    print(f"wrote {out / 'results.md'}, {out / 'results.csv'}, {out / 'results.png'}")


if __name__ == "__main__":
    main()
