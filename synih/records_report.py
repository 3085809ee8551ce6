"""Tables and charts of the records that are not evaluations: the learning curves of
``stage=curve`` (success per step checkpoint) and the synthesizers' held-out metrics that
``stage=nvs`` writes (``nvs_metrics.json``), from a run folder or the committed ``results/``.
"""

from __future__ import annotations

import json
from pathlib import Path

from synih.report import save_figure


def load_records(root: str | Path, kind: str, pattern: str = "*.json") -> list[dict]:
    """Every JSON object below ``root`` (files matching ``pattern``) whose ``kind`` is ``kind``."""
    out = []
    for p in sorted(Path(root).rglob(pattern)):
        try:
            r = json.loads(p.read_text())
        except json.JSONDecodeError:
            continue
        if isinstance(r, dict) and r.get("kind") == kind:
            out.append(r)
    return out


def load_curves(root: str | Path) -> list[dict]:
    """Every learning curve below ``root`` (``curve.json`` of ``stage=curve`` runs, or the
    committed ``curves/<profile>/<task>/<views>.json``)."""
    return load_records(root, "learning_curve")


def setting_cell(c: dict) -> str:
    """A curve's setting as a table cell: its demonstrations, image size, observation horizon,
    encoder width and batch size where it records them, and its arm (a curve without either ran
    the task's defaults)."""
    s = c.get("setting")
    text = f"{s['num_demos']} demos, {s['image_size'][0]} px, obs {s['obs_horizon']}" if s else "task defaults"
    if s and "width" in s:
        text += f", width {s['width']}, batch {s['batch_size']}"
    return f"{text} ({c['arm']})" if c.get("arm") else text


def _curve_order(c: dict) -> tuple:
    return c["task"], c["views"], c.get("arm") or ""


def curve_table(curves: list[dict]) -> str:
    """Markdown: one row per (task, view config, setting), one column per checkpoint step, cells
    mean ± std."""
    steps = sorted({p["step"] for c in curves for p in c["points"]})
    lines = ["| task | views | setting | " + " | ".join(f"step {s}" for s in steps) + " |",
             "|---|---|---|" + "---|" * len(steps)]
    for c in sorted(curves, key=_curve_order):
        at = {p["step"]: p for p in c["points"]}
        cells = [f"{at[s]['success_rate_mean']:.2f} ± {at[s]['success_rate_std']:.2f}" if s in at else "–" for s in steps]
        lines.append(f"| {c['task']} | {c.get('label') or c['views']} | {setting_cell(c)} | " + " | ".join(cells) + " |")
    n = {(len(c["seeds"]), c["repeats"]) for c in curves}
    lines += ["", "success rate at each step checkpoint (EMA weights), mean ± std over repeats; "
              + ", ".join(f"{s} seeds x {r} repeats" for s, r in sorted(n))]
    return "\n".join(lines)


def curve_plot(curves: list[dict], path: Path) -> None:
    """Success against policy training steps, one line per (task, view config), ±1 std band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for c in sorted(curves, key=_curve_order):
        pts = sorted(c["points"], key=lambda p: p["step"])
        x = np.array([p["step"] for p in pts])
        m, s = np.array([p["success_rate_mean"] for p in pts]), np.array([p["success_rate_std"] for p in pts])
        arm = f" ({setting_cell(c)})" if c.get("arm") else ""
        ax.plot(x, m, marker="o", label=f"{c['task']} {c.get('label') or c['views']}{arm}")
        ax.fill_between(x, m - s, m + s, alpha=0.2)
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("policy training steps")
    ax.set_ylabel("success rate")
    ax.legend(fontsize=8)
    save_figure(fig, path)


def load_nvs_metrics(root: str | Path) -> list[dict]:
    """Every ``nvs_metrics.json`` of a ``stage=nvs`` run below ``root``."""
    return load_records(root, "nvs_metrics", "nvs_metrics.json")


def _nvs_arm(r: dict) -> str:
    prior = f" ({'+'.join(r['prior_tasks'])})" if r.get("prior_tasks") else ""
    return f"{r['adaptation']}{prior}"


def nvs_metrics_table(rows: list[dict]) -> str:
    """Markdown: one row per synthesizer (task, adaptation, target demonstrations), held-out
    PSNR / SSIM on the whole frame and on the varying pixels, beside the mean-image baseline."""
    lines = ["| task | synthesizer | target demos | steps | PSNR dB | SSIM | PSNR varying dB | mean image dB |",
             "|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["task"], _nvs_arm(r), r["train_demos"])):
        base = r["baselines"]["mean_train_ih"]
        lines.append(f"| {r['task']} | {_nvs_arm(r)} | {r['train_demos']} | {r['train_steps']} | "
                     f"{r['psnr']:.2f} | {r['ssim']:.3f} | {r['psnr_mask']:.2f} | {base['psnr']:.2f} |")
    frames = sorted({r["frames"] for r in rows})
    lines += ["", f"held out: {', '.join(map(str, frames))} validation frames of the target task"]
    return "\n".join(lines)


def nvs_demos_plot(rows: list[dict], path: Path) -> None:
    """Held-out PSNR (whole frame, varying pixels) against the number of target demonstrations
    trained on, one line per (task, synthesizer); one that saw none (a base used as it is) is a
    dashed level."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullLocator, ScalarFormatter

    fig, axes = plt.subplots(1, 2, figsize=(8.5, 3.4), sharex=True)
    for task, arm in sorted({(r["task"], _nvs_arm(r)) for r in rows}):
        pts = sorted((r for r in rows if (r["task"], _nvs_arm(r)) == (task, arm)), key=lambda r: r["train_demos"])
        for ax, k in zip(axes, ("psnr", "psnr_mask")):
            if all(r["train_demos"] == 0 for r in pts):
                ax.axhline(pts[0][k], linestyle="--", color="grey", label=f"{task}: {arm}")
            else:
                ax.plot([r["train_demos"] for r in pts], [r[k] for r in pts], marker="o", label=f"{task}: {arm}")
    for ax, title in zip(axes, ("whole frame", "varying pixels")):
        ax.set_xscale("log")
        ax.set_xticks(sorted({r["train_demos"] for r in rows if r["train_demos"]}))
        ax.xaxis.set_major_formatter(ScalarFormatter())
        ax.xaxis.set_minor_locator(NullLocator())
        ax.set_xlabel("target demonstrations")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("held-out PSNR (dB)")
    axes[1].legend(fontsize=7)
    save_figure(fig, path)
