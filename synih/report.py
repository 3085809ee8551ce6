"""Results tables and the paper's grouped bar chart, from the ``results.json`` of runs.

    python -m synih.report multirun/2026-12-13/12-00-00     # -> results.md, results.csv, results.png
    python -m synih.report results/cpu                      # the committed <task>/<views>.json files
    python -m synih.report results/curves                   # learning curves (stage=curve) -> curves.md, curves.png
    python -m synih.report multirun/<stage=nvs sweep>       # synthesizers' held-out metrics -> nvs_metrics.md, .png
    python -m synih.report results --arms cpu               # results/cpu and results/cpu-<arm>: arms_cpu.md, .png

Rows are tasks, columns the view configs (AV, AV+GT-IH, AV+Syn-IH; for AV+Syn-IH also the
paper's two-stage protocol and its two controls), cells ``mean ± std`` of the success rate over
policy training seeds (:mod:`synih.experiment`; over repeats where a cell has one seed); trials
that errored (a crashed eval worker) are left out of the rate and counted in the cell as
``(N err)``. The learning curves of ``stage=curve``, the synthesizer records of ``stage=nvs`` and
the arms tables are written here too; the ablation sweeps' tables and charts are
:mod:`synih.sweep_report`'s, drawn with this module's grouped bars.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

from synih.experiment import (
    AV_RETRY,
    CONTROL_ORDER,
    TWO_STAGE_GTIH,
    aggregate,
    by_seed,
    controls,
    entry,
    training_seed,
    trials,
)
from synih.files import atomic_path, write_text

SOURCE_ORDER = {"none": 0, "render": 1, "nvs": 2}  # columns: no in-hand view, the real one, the synthesized one


def columns(result: dict) -> list[tuple[tuple[str, str], tuple]]:
    """The table columns of one result: ((views, protocol), sort key). Columns are keyed by the
    view config's name and ordered by its in-hand source; a synthesized view adds the two-stage
    protocol's column after its direct one."""
    order = (SOURCE_ORDER.get(result.get("in_hand_source"), 1), result["views"])
    out = [((result["views"], "direct"), (*order, 0))]
    if "two_stage" in result.get("protocols", {}):
        out.append(((result["views"], "two_stage"), (*order, 1)))
    return out


def column_labels(results: list[dict]) -> dict[tuple[str, str], str]:
    """(views, protocol) -> header: the view config's ``label`` (its name where no result of it
    carries one), ``(two-stage)`` appended for that protocol."""
    names = {}
    for r in results:
        names[r["views"]] = r.get("label") or names.get(r["views"]) or r["views"]
    return {(v, p): name + (" (two-stage)" if p == "two_stage" else "") for v, name in names.items()
            for p in ("direct", "two_stage")}


RESULT_KEYS = ("task", "views", "seeds", "success")


def load_results(root: str | Path) -> list[dict]:
    """Every evaluation result below ``root``: the ``results.json`` of a run or multirun directory,
    or the committed ``<task>/<views>.json`` files of ``results/<profile>/``. Other JSON files
    (loggers' summaries, caches) are skipped: a result is an object with ``task``, ``views``,
    ``seeds`` and ``success``."""
    paths = sorted(p for p in Path(root).rglob("*.json") if not any(part.startswith(".") for part in p.parts))
    out = []
    for p in paths:
        try:
            r = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            if p.name == "results.json" or p.parent.parent == Path(root):
                raise ValueError(f"{p}: not valid JSON ({e})") from None
            continue
        if not isinstance(r, dict) or not all(k in r for k in RESULT_KEYS):
            continue
        r["_path"] = str(p)
        out.append(r)
    if not out:
        raise FileNotFoundError(f"{root}: no results.json (or <task>/<views>.json result) below this directory")
    return out


def publish(results: dict, root: str | Path, profile: str, arm: str | None = None) -> Path:
    """Copy one evaluation's results into the committed layout,
    ``root/<profile>[-<arm>]/<task>/<views>.json`` for policy training seed 0, ``<views>.seed<K>.json``
    for seed K (atomically, replacing an earlier copy)."""
    from synih.files import write_json

    path = published_path(root, profile, results["task"], results["views"], training_seed(results), arm)
    write_json(path, {k: v for k, v in results.items() if not k.startswith("_")})
    return path


def published_path(root: str | Path, profile: str, task: str, views: str, seed: int = 0, arm: str | None = None) -> Path:
    """Where :func:`publish` puts the results of ``views`` on ``task`` at policy training ``seed``."""
    folder = f"{profile}-{arm}" if arm else profile
    return Path(root) / folder / task / f"{views}{f'.seed{seed}' if seed else ''}.json"


def check_consistency(results: list[dict]) -> list[str]:
    """What makes a set of results not one experiment, one line each (empty: consistent). Per
    task: every view config and training seed on the same seeds and repeats; per training seed, for
    a synthesized view the two-stage trials equal to "AV-only or direct" trial by trial and its
    AV-only trials equal to that seed's AV run's (when that run is in the set)."""
    problems = []
    by_task: dict[str, dict[tuple[str, int], dict]] = {}
    for r in results:
        by_task.setdefault(r["task"], {})[(r["views"], training_seed(r))] = r
    for task, runs in sorted(by_task.items()):
        shapes = {k: (tuple(r["seeds"]), len(r["success"][0]) if r["success"] else 0) for k, r in runs.items()}
        if len(set(shapes.values())) > 1:
            problems.append(f"{task}: view configs differ in seeds or repeats: "
                            + ", ".join(f"{v}{f' (training seed {t})' if t else ''} {len(s)} seeds x {n}"
                                        for (v, t), (s, n) in sorted(shapes.items())))
            continue
        for (views, seed), r in sorted(runs.items()):
            two = r.get("protocols", {}).get("two_stage")
            if two is None:
                continue
            av_only = two["av_only"]["success"]
            expect = [[None if a is None or (a == 0 and d is None) else int(a == 1 or d == 1) for a, d in zip(ra, rd)]
                      for ra, rd in zip(av_only, r["success"])]
            where = f"{task}/{views}" + (f" (training seed {seed})" if seed else "")
            if two["success"] != expect:
                problems.append(f"{where}: two-stage trials are not 'AV-only or direct' trial by trial")
            for v in [v for (v, t), o in runs.items() if t == seed and o.get("in_hand_source") == "none"]:
                if runs[(v, seed)]["success"] != av_only:
                    problems.append(f"{where}: two-stage AV-only trials differ from the {v} run's")
    return problems


def _cells(results: list[dict]) -> tuple[dict[tuple[str, str], dict], list[str]]:
    """(task, column header) -> the cell over training seeds (:func:`synih.experiment.aggregate`:
    mean, std, one_seed, rates, n, repeats, errors, nvs), and the headers in table order. Beside
    the view configs' columns, the two-stage protocol's controls where a training seed has the
    AV-only run (and the real-view run). The last run of a (task, column, seed) wins."""
    per_seed: dict[tuple[str, str], dict[int, dict]] = {}
    order = {}
    label = column_labels(results)
    for r in results:
        for column, key in columns(r):
            p = r if column[1] == "direct" else r["protocols"][column[1]]
            n, repeats = len(r["seeds"]), r.get("repeats") or len(r["success"][0])
            per_seed.setdefault((r["task"], label[column]), {})[training_seed(r)] = entry(p, n, repeats, r.get("nvs"))
            order[label[column]] = key
    for (task, seed), runs in by_seed(results).items():
        if "none" in runs and any(v.get("protocols", {}).get("two_stage") for v in runs.values()):
            av = runs["none"]
            for name, summary in controls(av, runs.get("render")).items():
                per_seed.setdefault((task, name), {})[seed] = entry(summary, len(av["seeds"]), len(av["success"][0]))
                order[name] = CONTROL_ORDER[name]
    cells = {k: aggregate(v) for k, v in per_seed.items()}
    return cells, sorted(order, key=order.get)


GAIN_MIN = 0.10  # the in-hand view's smallest gain a recovery share is given for: below it, noise over noise


def _source_cells(results: list[dict]) -> dict[str, dict[str, dict]]:
    """task -> in-hand source (none, render, nvs) -> its direct protocol's cell."""
    cells, label = _cells(results)[0], column_labels(results)
    out: dict[str, dict[str, dict]] = {}
    for r in results:
        cell = cells.get((r["task"], label[(r["views"], "direct")]))
        if cell is not None and r.get("in_hand_source") is not None:
            out.setdefault(r["task"], {})[r["in_hand_source"]] = cell
    return out


def direct_recovery(results: list[dict]) -> dict[str, float | None]:
    """task -> the share of the in-hand view's gain that acting on the synthesized view from the
    first step keeps, ``(AV+Syn-IH direct - AV) / (AV+GT-IH - AV)`` of the means over the training
    seeds all three ran, so the arms compare the same seeds (1: all of it, negative: worse than
    the agent view alone); None where that gain is under ``GAIN_MIN`` or no seed ran all three.
    Only tasks with all three in-hand sources (none, render, nvs) appear."""
    out = {}
    for task, m in _source_cells(results).items():
        if {"none", "render", "nvs"} <= m.keys():
            rates = [dict(zip(m[s]["training_seeds"], m[s]["rates"])) for s in ("nvs", "none", "render")]
            common = sorted(set.intersection(*(set(r) for r in rates)))
            out[task] = recovery_share(*(float(np.mean([r[k] for k in common])) for r in rates)) if common else None
    return out


RECOVERY_LEVEL, RECOVERY_RESAMPLES = 0.90, 2000  # the direct recovery's interval: its level and bootstrap draws


def recovery_interval(results: list[dict], level: float = RECOVERY_LEVEL, resamples: int = RECOVERY_RESAMPLES,
                      seed: int = 0) -> dict[str, tuple[float, float]]:
    """task -> the ``level`` interval of its direct recovery over evaluation seeds, for the tasks
    :func:`direct_recovery` gives a share for: a paired bootstrap that redraws the evaluation seeds
    with replacement (one draw for every arm and training seed, which ran the same seeds) and takes
    each draw's recovery of the means, as :func:`direct_recovery` does. A draw whose in-hand gain
    is 0 or below has no share; it counts as -inf or inf by the sign of direct - AV, so an interval
    that reaches such draws is unbounded on that side. It says how far the evaluation's finite
    seeds move the share; the gain's std over training seeds says how far a retrain does. A task
    whose arms ran other evaluation seeds or repeats has no interval."""
    runs, rng, out = by_seed(results), np.random.default_rng(seed), {}
    for task, share in sorted(direct_recovery(results).items()):
        if share is None:
            continue
        seeds = sorted(s for (t, s), r in runs.items() if t == task and {"none", "render", "nvs"} <= r.keys())
        arrays = [[trials(runs[(task, s)][source]["success"]).astype(float).filled(np.nan) for s in seeds]
                  for source in ("nvs", "none", "render")]
        if len({a.shape for row in arrays for a in row}) > 1:
            continue  # not one set of evaluation seeds and repeats (check_consistency names it): no pairing
        per_trial = np.array(arrays)  # [source (nvs, none, render), training seed, evaluation seed, repeat]; NaN: errored
        draws = rng.integers(0, per_trial.shape[2], size=(resamples, per_trial.shape[2]))
        rates = np.nanmean(per_trial[:, :, draws], axis=(3, 4)).mean(axis=1)  # [source, draw]
        direct, av, gtih = rates
        gain = gtih - av
        with np.errstate(divide="ignore", invalid="ignore"):
            shares = np.where(gain > 1e-9, (direct - av) / gain, np.where(direct >= av, np.inf, -np.inf))
        lo, hi = np.quantile(shares, [(1 - level) / 2, (1 + level) / 2], method="inverted_cdf")
        out[task] = (float(lo), float(hi))
    return out


def _percent(x: float) -> str:
    return "∞" if x == np.inf else "-∞" if x == -np.inf else f"{x:.0%}"


def in_hand_gain(results: list[dict]) -> dict[str, tuple[float, float | None]]:
    """task -> the in-hand view's gain AV+GT-IH - AV: the mean over the training seeds both ran and
    its std over them (None with one seed)."""
    out = {}
    for task, m in _source_cells(results).items():
        if {"none", "render"} <= m.keys():
            av = dict(zip(m["none"]["training_seeds"], m["none"]["rates"]))
            gt = dict(zip(m["render"]["training_seeds"], m["render"]["rates"]))
            gains = [gt[s] - av[s] for s in sorted(av.keys() & gt.keys())]
            if gains:
                out[task] = (float(np.mean(gains)), float(np.std(gains)) if len(gains) > 1 else None)
    return out


def recovery_share(direct: float, av: float, gtih: float) -> float | None:
    """``(direct - av) / (gtih - av)``: the share of the in-hand view's gain kept; None where that
    gain is under ``GAIN_MIN`` (noise over noise)."""
    gain = gtih - av
    return (direct - av) / gain if round(gain, 6) >= GAIN_MIN else None


def synthesizer_label(nvs: dict | None) -> str:
    """What the synthesizer of a results record reads, from its model settings: ``reprojected``
    (the agent view drawn in the in-hand camera by its depth), ``crop`` (the agent view and its
    crop around the gripper) or ``agent view`` (the full agent view alone); – where unknown."""
    model = (nvs or {}).get("model")
    if not isinstance(model, dict):
        return "–"
    return "reprojected" if model.get("av_warp") else "crop" if model.get("av_crop") else "agent view"


def _superscript(n: int) -> str:
    return "".join("⁰¹²³⁴⁵⁶⁷⁸⁹"[int(d)] for d in str(n))


def _seed_mark(c: dict, full: int) -> str:
    """A cell with fewer training seeds than the table's fullest cell carries their count as a
    superscript (``¹``: one seed, its ± over evaluation repeats; ``²``: two seeds)."""
    n = len(c["training_seeds"])
    return _superscript(n) if n < full else ""


def _cell_text(c: dict | None, full: int) -> str:
    if c is None:
        return "–"
    err = f" ({c['errors']} err)" if c["errors"] else ""
    return f"{c['mean']:.2f} ± {c['std']:.2f}{_seed_mark(c, full)}{err}"


def _nvs_quality(records: list[dict]) -> str:
    """PSNR / SSIM of a cell's synthesizers: one value, or the range where the training seeds'
    synthesizers differ (one retrained on another machine gives other weights and scores)."""
    def span(name: str, fmt: str) -> str:
        lo, hi = min(r[name] for r in records), max(r[name] for r in records)
        return format(lo, fmt) if format(lo, fmt) == format(hi, fmt) else f"{lo:{fmt}}–{hi:{fmt}}"
    return f"{span('psnr', '.2f')} dB / {span('ssim', '.3f')}"


def table_rows(results: list[dict]) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the results table (tasks x view configs and the two-stage controls,
    ``mean ± std`` success over training seeds, the in-hand gain and the direct protocol's recovery
    of it where all three sources ran, NVS metrics), as strings; shared by the Markdown table and
    the W&B table. With several training seeds in the table, a cell with fewer than the fullest
    cell's carries their count (``¹``, ``²``)."""
    cells, labels = _cells(results)
    full = max((len(c["training_seeds"]) for c in cells.values()), default=0)
    marked = full > 1
    recovery, gain = direct_recovery(results), in_hand_gain(results) if marked else {}
    interval = recovery_interval(results) if recovery else {}
    tasks = sorted({t for t, _ in cells})
    rows = []
    for t in tasks:
        row = [t, *(_cell_text(cells.get((t, lab)), full) for lab in labels)]
        if gain:
            g = gain.get(t)
            row.append("–" if g is None else f"{g[0]:+.2f}" + ("" if g[1] is None else f" ± {g[1]:.2f}"))
        if recovery:
            share = recovery.get(t)
            row.append("–" if share is None else f"{share:.0%}"
                       + (f" [{_percent(interval[t][0])}, {_percent(interval[t][1])}]" if t in interval else ""))
        cell = next((cells[(t, lab)] for lab in labels if (t, lab) in cells and cells[(t, lab)]["nvs"]), None)
        nvs = cell["nvs"] if cell else None
        row.append(synthesizer_label(nvs) if nvs else "–")
        row.append(_nvs_quality(cell["nvs_seeds"]) if nvs else "–")
        row.append(f"{nvs['ms_per_frame']:.1f}" if nvs and "ms_per_frame" in nvs else "–")
        rows.append(row)
    head = ["task", *labels, *(["in-hand gain"] if gain else []), *(["direct recovery"] if recovery else []),
            "synthesizer", "NVS PSNR / SSIM", "NVS ms/frame"]
    return head, rows


def format_results(results: list[dict]) -> str:
    """Markdown table: tasks x view configs (and controls), ``mean ± std`` success, NVS metrics."""
    header, rows = table_rows(results)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    cells = _cells(results)[0]
    n = {(c["n"], c["repeats"]) for c in cells.values()}
    trials = ", ".join(f"{a} seeds x {b} repeats" for a, b in sorted(n))
    lines.append("")
    if any(not c["one_seed"] for c in cells.values()):
        counts = sorted({len(c["training_seeds"]) for c in cells.values()})
        lines.append(f"success rate, mean ± std over policy training seeds ({'/'.join(map(str, counts))} per cell); "
                     f"each seed evaluated on {trials}"
                     + "".join("; ¹ one training seed: ± over evaluation repeats" if n == 1
                               else f"; {_superscript(n)} {n} training seeds" for n in counts[:-1]))
    else:
        lines.append("success rate, mean ± std over repeats; " + trials)
    trained = trained_in(results)
    if any(trained.values()):
        lines.append("policy training: " + "; ".join(f"{what} (training seed {', '.join(map(str, seeds))})"
                                                       for what, seeds in trained.items()))
    if any(lab in (AV_RETRY, TWO_STAGE_GTIH) for _, lab in cells):
        lines.append(f"{AV_RETRY}: the AV-only policy's failures retried by itself (the outcome of the next evaluation "
                     f"repeat of the same seed); {TWO_STAGE_GTIH}: retried by the dual-view policy on the real in-hand "
                     "view; the two-stage column's controls")
    if "in-hand gain" in header:
        lines.append("in-hand gain: AV+GT-IH - AV, mean ± std over the training seeds both ran")
    if "direct recovery" in header:
        lines.append(f"direct recovery: (AV+Syn-IH direct - AV) / (AV+GT-IH - AV), the share of the in-hand view's "
                     f"gain kept when acting on synthesized views; – where that gain is under {GAIN_MIN:.2f}; "
                     f"[lo, hi]: its {RECOVERY_LEVEL:.0%} interval over evaluation seeds (a paired bootstrap of the "
                     f"seeds, {RECOVERY_RESAMPLES} draws; ∞ where a draw's gain reaches 0)")
    if any(c["errors"] for c in cells.values()):
        lines.append("(N err): trials whose eval worker kept crashing, left out of the rate (see results.json errors)")
    return "\n".join(lines)


def trained_in(results: list[dict]) -> dict[str, list[int]]:
    """What the results' policies trained in (``trained_on``: precision and processor, recorded at
    training; "unrecorded" for policies trained before it was kept) -> their training seeds. The
    precision matters on a CPU: one with AMX trains in bf16, one without in fp32, other policies."""
    out: dict[str, set[int]] = {}
    for r in results:
        for record in (r.get("trained_on") or {None: None}).values():
            what = f"{record['precision']} on {record['processor']}" if record else "unrecorded"
            out.setdefault(what, set()).add(training_seed(r))
    return {what: sorted(seeds) for what, seeds in sorted(out.items()) if what != "unrecorded" or len(out) > 1}


def write_csv(results: list[dict], path: Path) -> None:
    """One row per cell and training seed (its rate, ± over repeats), then one per cell over its
    seeds (``training_seed`` ``all``: the mean and std of the seeds' rates)."""
    cells = _cells(results)[0]
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["task", "config", "training_seed", "success_rate_mean", "success_rate_std", "seeds", "repeats",
                    "errors"])
        for (t, label), c in sorted(cells.items()):
            for seed, rate in zip(c["training_seeds"], c["rates"]):
                w.writerow([t, label, seed, rate, c["std"] if c["one_seed"] else "", c["n"], c["repeats"], ""])
            w.writerow([t, label, "all", c["mean"], c["std"], c["n"], c["repeats"], c["errors"]])


def bar_chart(results: list[dict], path: Path) -> None:
    """The paper's grouped bars: one group per task, one bar per view config and control, ±1 std
    error bars (over training seeds where a cell has several, else over repeats)."""
    cells, labels = _cells(results)
    tasks = sorted({t for t, _ in cells})
    grouped_bars(tasks, labels, {k: (c["mean"], c["std"]) for k, c in cells.items()}, path)


def series_colors(n: int) -> list:
    """``n`` bar colours, distinct up to 40: matplotlib's default cycle (``None``) up to its 10
    colours, beyond that tab20 then tab20b (an arms chart has a series per arm), then repeating."""
    import matplotlib.pyplot as plt

    if n <= 10:
        return [None] * n
    palette = [*plt.get_cmap("tab20").colors, *plt.get_cmap("tab20b").colors]
    return [palette[i % len(palette)] for i in range(n)]


def grouped_bars(groups: list[str], series: list[str], values: dict[tuple[str, str], tuple[float, float]],
                 path: Path, ylabel: str = "success rate", title: str | None = None,
                 ylim: tuple[float, float] | None = (0, 1.05)) -> None:
    """Grouped bar chart: one group per ``groups`` entry, one bar per ``series`` entry, height and
    ±1 std error bar from ``values[(group, series)] = (mean, std)`` (missing pairs: no bar);
    ``ylim`` None: matplotlib's automatic range."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    width = 0.8 / max(len(series), 1)
    # Tall enough for one legend line per series.
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(groups), max(3.6, 0.8 + 0.2 * len(series))))
    colors = series_colors(len(series))
    x = np.arange(len(groups))
    for i, label in enumerate(series):
        means = [values.get((g, label), (np.nan, 0.0))[0] for g in groups]
        stds = [values.get((g, label), (np.nan, 0.0))[1] for g in groups]
        ax.bar(x + (i - (len(series) - 1) / 2) * width, means, width, yerr=stds, capsize=3, label=label,
               color=colors[i])
    ax.set_xticks(x, groups)
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    save_figure(fig, path)


def save_figure(fig, path: Path) -> None:
    """Save a matplotlib figure as PNG atomically (tmp file + rename) and close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)


def log_results(logger, results: dict, chart: Path | None = None, videos=()) -> None:
    """Log one run's results to a :class:`synih.logger.RunLogger`: the results table, the bar
    chart PNG and the rollout videos (mp4 files), under ``eval/``."""
    header, rows = table_rows([results])
    logger.table("eval/results", header, rows)
    if chart is not None:
        logger.image("eval/success", chart)
    for path in videos:
        logger.video(f"eval/video/{Path(path).stem}", path)


# ---------------------------------------------------------------------------- sweeps (synih.ablate)
def pm(mean, std) -> str:
    return "–" if mean is None else f"{mean:.2f} ± {std:.2f}"


def main(argv=None) -> None:
    from synih.records_report import (
        curve_plot,
        curve_table,
        load_curves,
        load_nvs_metrics,
        nvs_demos_plot,
        nvs_metrics_table,
    )

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root", nargs="?", help="a run or multirun directory holding results.json files (with "
                    "--pages: the repository root, default .)")
    ap.add_argument("--out", default=None, help="output directory (default: root)")
    ap.add_argument("--arms", metavar="PROFILE", default=None,
                    help="root is a committed results/ folder: compare the arms of PROFILE (PROFILE/ and "
                         "PROFILE-<arm>/) -> arms_PROFILE.md, arms_PROFILE.png")
    ap.add_argument("--pages", action="store_true",
                    help="rewrite the generated tables of README.md and docs/*.md from results/ (synih.pages)")
    ap.add_argument("--check", action="store_true", help="with --pages: write nothing, name each table that differs")
    args = ap.parse_args(argv)
    if args.pages:
        from synih.pages import check_pages, write_pages

        root = args.root or "."
        if args.check:
            problems = check_pages(root)
            print("\n".join(problems) or "every generated table matches results/")
            raise SystemExit(1 if problems else 0)
        print("\n".join(f"rewrote {p}" for p in write_pages(root)) or "every generated table matches results/")
        return
    if args.root is None:
        ap.error("the following arguments are required: root")
    out = Path(args.out or args.root)
    if args.arms:
        from synih.arms_report import arm_rows, arms_chart, arms_table, load_arms

        rows = arm_rows(load_arms(args.root, args.arms))
        table = arms_table(rows)
        out.mkdir(parents=True, exist_ok=True)
        write_text(out / f"arms_{args.arms}.md", table + "\n")
        arms_chart(rows, out / f"arms_{args.arms}.png")
        print(table)
        print(f"wrote {out / f'arms_{args.arms}.md'}, {out / f'arms_{args.arms}.png'}")
        return
    synthesizers, curves = load_nvs_metrics(args.root), load_curves(args.root)
    for records, name, table_fn, plot_fn in ((synthesizers, "nvs_metrics", nvs_metrics_table, nvs_demos_plot),
                                             (curves, "curves", curve_table, curve_plot)):
        if records:
            out.mkdir(parents=True, exist_ok=True)
            write_text(out / f"{name}.md", table_fn(records) + "\n")
            plot_fn(records, out / f"{name}.png")
            print(table_fn(records))
            print(f"wrote {out / f'{name}.md'}, {out / f'{name}.png'}")
    try:
        results = load_results(args.root)
    except FileNotFoundError:
        if curves or synthesizers:  # a folder of learning curves or synthesizer records only
            return
        raise
    for problem in check_consistency(results):
        print(f"warning: {problem}")
    out.mkdir(parents=True, exist_ok=True)
    table = format_results(results)
    write_text(out / "results.md", table + "\n")
    write_csv(results, out / "results.csv")
    bar_chart(results, out / "results.png")
    print(table)
    print(f"wrote {out / 'results.md'}, {out / 'results.csv'}, {out / 'results.png'}")


if __name__ == "__main__":
    main()
