"""The learning-curve stage: each kept step checkpoint of a policy evaluated on the evaluation's seeds.
"""

from __future__ import annotations

from pathlib import Path

from synih.stages.common import run_dir
from synih.stages.evaluation import eval_trials, evaluate, in_hand_transform
from synih.stages.policy import stage_policy
from synih.stages.settings import EvalSettings


def stage_curve(e: EvalSettings) -> Path:
    """The learning curve of the view config's policy: the direct protocol's success at each of
    its kept step checkpoints (their EMA weights), on the evaluation's seeds. Space and keep the
    checkpoints with ``policy.train.checkpoint_every`` / ``keep_checkpoints`` (neither changes the
    model, so neither is in its artifact key). Writes ``curve.json`` and ``curve.png`` in the run
    directory and, with ``results.dir``, ``<dir>/curves/<profile>[-<arm>]/<task>/<views>.json``
    (``results.arm`` keeps a setting beyond the task's defaults apart, as results.json's layout does)."""
    from synih.evaluate import success_summary
    from synih.files import write_json
    from synih.modules.checkpoint import step_checkpoints
    from synih.records_report import curve_plot, curve_table
    from synih.training.policy_trainer import checkpoint_policy

    policy_dir = stage_policy(e.policy)
    entry = policy_dir.parent
    transform = in_hand_transform(e)
    task, views = e.trials.task.name, e.views
    points = []
    for path in step_checkpoints(entry / "checkpoints"):
        step = int(path.name.split("_")[1])
        ev = evaluate(e, f"{entry.name}/{path.name}", checkpoint_policy(path), transform,
                      f"curve {task} {views.name} step {step}")
        points.append({"step": step, **success_summary(ev.success)})
        print(f"[curve] step {step}: {points[-1]['success_rate_mean']:.2f} +- {points[-1]['success_rate_std']:.2f}")
    if not points:
        raise ValueError(f"{entry / 'checkpoints'}: no step checkpoints to evaluate")
    trials = eval_trials(e.trials)
    curve = {"kind": "learning_curve", "task": task, "views": views.name, "backbone": e.policy.backbone["name"],
             "label": views.label, "profile": e.profile, "policy": entry.name,
             "num_steps": int(e.policy.values["train"]["num_steps"]), "seeds": trials["seeds"], "repeats": trials["repeats"],
             "max_steps": trials["max_steps"], "arm": e.results_arm, "setting": curve_setting(e), "points": points}
    path = run_dir() / "curve.json"
    write_json(path, curve)
    if e.results_dir:
        folder = e.profile + (f"-{e.results_arm}" if e.results_arm else "")
        copy = Path(e.results_dir) / "curves" / folder / task / f"{views.name}.json"
        write_json(copy, curve)
        print(f"[curve] also -> {copy}")
    curve_plot([curve], run_dir() / "curve.png")
    print(curve_table([curve]))
    print(f"[curve] -> {path}, {run_dir() / 'curve.png'}")
    return path


def curve_setting(e: EvalSettings) -> dict:
    """What the policy learned from and how big it is, the knobs a curve is read against: its
    demonstrations, image size (px), observation horizon, encoder base width and batch size."""
    v = e.policy.values
    return {"num_demos": e.policy.demos.num_demos, "image_size": list(e.policy.demos.image_hw),
            "obs_horizon": int(v["obs_horizon"]), "width": int(v["width"]), "batch_size": int(v["batch_size"])}
