"""The evaluation stage: the trials every view config runs, the in-hand transform (synthesis, with a
hand-eye or depth error where asked), both protocols and ``results.json``.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

from synih.stages.common import run_dir, run_logger
from synih.stages.inputs import av_warp, learned_depth, nvs_env_settings, stage_depth
from synih.stages.policy import av_only_cameras, policy_id, policy_trained_on, stage_policy
from synih.stages.settings import EvalSettings, Trials
from synih.stages.synthesizer import model_record, nvs_offline_metrics, synthesizer_dir


def eval_env_config(t: Trials):
    """The evaluation's ``EnvConfig``: the task's env rendering the view config's cameras, with
    the evaluation's episode limit; its ``seed`` fixes the model (object sizes) of every trial."""
    from synih.envs import EnvConfig

    return EnvConfig(env_name=t.task.env_name, robot=t.task.robot, image_size=int(t.env.image_size),
                     render_cameras=t.render_cameras, horizon=t.max_steps, control_freq=int(t.env.control_freq),
                     cheap_render=t.env.cheap_render, seed=t.seed_start)


def eval_trials(t: Trials) -> dict:
    """The trials every view config runs (the same seeds for all) and how: ``evaluate_policy`` kwargs."""
    from synih.evaluate import eval_seeds

    return dict(seeds=eval_seeds(t.num_seeds, t.seed_start), repeats=t.repeats, max_steps=t.max_steps,
                workers=t.workers, retries=t.retries)


def in_hand_transform(e: EvalSettings):
    """The factory of the view config's in-hand source transform at evaluation: synthesis (where
    ``views.in_hand_source`` is nvs), behind calibration noise on T_AV->IH (``eval.pose_noise``)
    and a real camera's depth noise (``eval.depth_noise``); None where the env renders what the
    policy reads."""
    transform = None
    if e.views.in_hand_source == "nvs":
        from synih.transforms import SynthesisFactory

        s = e.synth
        transform = SynthesisFactory(str(synthesizer_dir(s)), s.sampler, s.artifacts.device, out_hw=s.demos.image_hw,
                                     depth_dir=str(stage_depth(s)) if learned_depth(s) else None)
    return with_depth_noise(e, with_pose_noise(e, transform))


def evaluate(e: EvalSettings, policy_id: str, policy, transform, label: str, videos: bool = False):
    """One evaluation of ``policy`` (a directory or a policy) on the evaluation's trials; without
    synthesis it is cached (:func:`synih.eval_cache.evaluate_cached`) under ``policy_id``."""
    from synih.eval_cache import evaluate_cached
    from synih.rollout import evaluate_policy
    from synih.stages.threads import sweep_position

    kw = {**eval_trials(e.trials), "progress": f"{sweep_position()}{label}"}
    if videos:
        kw.update(videos=e.videos, video_dir=run_dir() / "videos")
    if transform is None:
        return evaluate_cached(e.policy.artifacts.root, policy_id, policy, eval_env_config(e.trials), **kw)
    env_config = eval_env_config(e.trials)
    if e.views.in_hand_source == "nvs":  # the synthesizer's own inputs: a finer or reprojected agent view
        env_config = dataclasses.replace(env_config, **nvs_env_settings(e.synth))
    return evaluate_policy(policy, env_config, in_hand_transform_factory=transform, **kw)


@dataclasses.dataclass
class EvalRun:
    """What the evaluation of one view config ran: the view config's own trials (``direct``), the
    AV-only policy's (``av_only``, for the two-stage protocol of a synthesized view; ``av_only_from``:
    the committed results file they were read from, if not run here) and the synthesizer's
    held-out metrics with its measured ms/frame (``nvs``)."""

    direct: Any
    av_only: Any = None
    av_only_from: str | None = None
    nvs: dict | None = None
    trained_on: dict = dataclasses.field(default_factory=dict)  # policy role -> :func:`trained_on` (None: unrecorded)
    artifacts: dict = dataclasses.field(default_factory=dict)  # policy role -> its artifact hash


def run_evaluations(e: EvalSettings) -> EvalRun:
    """Train or reuse every model the view config needs, then run its evaluations."""
    views, task = e.views.name, e.trials.task.name
    run = EvalRun(direct=None)
    if e.views.in_hand_source == "nvs" and e.av_only == "results":  # read first: a wrong file fails before any work
        run.artifacts["av_only"] = policy_id(e.policy, av_only_cameras(e.policy))
        path, run.av_only, run.trained_on["av_only"] = committed_av_only(e, run.artifacts["av_only"])
        run.av_only_from = str(path)
        print(f"[eval] AV-only trials read from {path}")
    policy_dir = stage_policy(e.policy)
    run.trained_on["policy"], run.artifacts["policy"] = policy_trained_on(policy_dir), policy_dir.parent.name
    if e.views.in_hand_source == "nvs":
        nvs_dir = synthesizer_dir(e.synth)  # its metrics, and which synthesizer it is (a results file outlives its run)
        run.nvs = {**nvs_offline_metrics(e.synth, nvs_dir), "artifact": nvs_dir.parent.name,
                   "model": model_record(e.synth)}
    transform = in_hand_transform(e)
    t0 = time.time()
    run.direct = evaluate(e, policy_dir.parent.name, policy_dir, transform, f"eval {task} {views}", videos=True)
    errored = f", {len(run.direct.errors)} trials errored (crashed workers)" if run.direct.errors else ""
    print(f"[eval] {views}: {e.trials.num_seeds} seeds x {e.trials.repeats} repeats in {time.time() - t0:.0f} s{errored}")
    if run.nvs is not None:  # a synthesized view: its timing, then the two-stage protocol's AV-only trials
        run.nvs["ms_per_frame"] = transform.ms_per_frame()
        from synih.evaluate import closed_loop_synthesis

        closed = closed_loop_synthesis(eval_trials(e.trials)["seeds"], run.direct.success, run.direct.synthesis_psnr)
        if closed is not None:  # the recorded trials: the view along the states the policy reached
            run.nvs["closed_loop"] = closed
        if run.av_only is not None:  # read from the AV run's committed results
            return run
        # The two-stage protocol's first stage, after the direct trials: a sweep's `views=av` job
        # may be running this very evaluation, and waiting on its cache lock first would idle.
        av_dir = stage_policy(e.policy, av_only_cameras(e.policy))
        run.trained_on["av_only"] = policy_trained_on(av_dir)
        run.artifacts["av_only"] = av_dir.parent.name
        run.av_only = evaluate(e, av_dir.parent.name, av_dir, None, f"eval {task} AV-only")
    return run


def committed_av_only(e: EvalSettings, av_policy: str):
    """``eval.av_only=results``: the two-stage protocol's AV-only trials from the committed results of
    this setup's AV run (``results.dir``'s ``<profile>/<task>/av[.seed<K>].json``), so a machine without
    the AV policy skips training and evaluating it again. The file must be that run's: the same task,
    backbone, profile, training seed, evaluation seeds, repeats and episode limit, and the same AV
    policy (``av_policy``, its artifact hash) where it records one. Returns (path, ``Evaluation``,
    the file's ``trained_on.policy``)."""
    import json

    from synih.experiment import training_seed, trials
    from synih.report import published_path
    from synih.rollout import Evaluation, TrialError

    t = e.trials
    path = published_path(e.results_dir, e.profile, t.task.name, "av", int(e.policy.seed), e.results_arm)
    if not path.is_file():
        raise FileNotFoundError(f"eval.av_only=results: {path} not found; expected the AV run's results "
                                f"(run views=av seed={e.policy.seed} results.dir={e.results_dir} first, or eval.av_only=run)")
    try:
        r = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"eval.av_only=results: {path} is not a results.json ({err})") from None
    want = {"task": t.task.name, "views": "av", "backbone": e.policy.backbone["name"], "profile": e.profile,
            "training_seed": int(e.policy.seed), "seeds": eval_trials(t)["seeds"], "repeats": t.repeats,
            "max_steps": t.max_steps}
    have = {**r, "training_seed": training_seed(r)}
    for key, value in want.items():
        if have.get(key) != value:
            raise ValueError(f"eval.av_only=results: {path} has {key}={have.get(key)!r}, this run's is {value!r}")
    recorded = (r.get("artifacts") or {}).get("policy")
    if recorded is not None and recorded != av_policy:
        raise ValueError(f"eval.av_only=results: {path} was run by the AV policy {recorded}, this config's is {av_policy}")
    try:
        success = trials(r["success"])
        errors = [TrialError(int(x["seed"]), int(x["repeat"]), str(x["message"])) for x in r.get("errors") or ()]
    except (KeyError, TypeError, ValueError):
        success = errors = None
    if success is None or success.shape != (len(want["seeds"]), t.repeats):
        raise ValueError(f"eval.av_only=results: {path}: success is not per seed a list of {t.repeats} trials "
                         "(0, 1, or null where one errored)")
    return path, Evaluation(success, errors, []), (r.get("trained_on") or {}).get("policy")


def protocol_results(e: EvalSettings, run: EvalRun) -> dict:
    """The ``results.json`` object of the run: the direct protocol, and the two-stage one where
    the in-hand view is synthesized (:func:`synih.evaluate.build_results`)."""
    from synih.evaluate import build_results

    av_only = run.av_only
    views = e.views
    results = build_results(e.trials.task.name, views.name, e.policy.backbone["name"], eval_trials(e.trials)["seeds"],
                            run.direct.success, av_only=av_only.success if av_only else None, nvs=run.nvs,
                            errors=run.direct.errors, av_only_errors=av_only.errors if av_only else (),
                            max_steps=e.trials.max_steps, profile=e.profile, in_hand_source=views.in_hand_source,
                            label=views.label, policy_cameras=list(views.policy_cameras),
                            training_seed=int(e.policy.seed), trained_on=run.trained_on, artifacts=run.artifacts,
                            **pose_noise_fields(e), **depth_noise_fields(e))
    if run.av_only_from:
        results["protocols"]["two_stage"]["av_only"]["from"] = run.av_only_from
    return results


def report_results(e: EvalSettings, results: dict, videos=()) -> Path:
    """Write ``results.json`` (and its copy under ``results.dir``), the chart, the logger's
    summary and the console table; returns the results file."""
    from synih.evaluate import write_results
    from synih.report import bar_chart, format_results, log_results, publish

    path = write_results(run_dir(), results)
    if e.results_dir:
        print(f"[eval] results also -> {publish(results, e.results_dir, e.profile, e.results_arm)}")
    chart = run_dir() / "results.png"
    bar_chart([results], chart)
    logger = run_logger(e.policy.artifacts.log, run_dir(), f"eval-{e.trials.task.name}-{e.views.name}-{e.policy.backbone['name']}")
    try:
        log_results(logger, results, chart, videos)
    finally:
        logger.finish()
    print(format_results([results]))
    shown = f", {len(videos)} videos in {run_dir() / 'videos'}" if videos else ""
    print(f"[eval] results -> {path}, chart -> {chart}{shown}")
    return path


def stage_eval(e: EvalSettings) -> Path:
    """Evaluate ``views`` on the protocol's seeds: run, protocol, report; returns ``results.json``."""
    run = run_evaluations(e)
    return report_results(e, protocol_results(e, run), run.direct.videos)


def pose_noise(e: EvalSettings) -> dict:
    """``eval.pose_noise`` as plain numbers {rot_deg, trans_mm, seed} (zeros when absent)."""
    node = e.pose_noise
    return {"rot_deg": float(node.get("rot_deg", 0.0)), "trans_mm": float(node.get("trans_mm", 0.0)),
            "seed": int(node.get("seed", 0))}


def pose_noise_fields(e: EvalSettings) -> dict:
    """The ``pose_noise`` entry of ``results.json`` for synthesized views (nothing otherwise)."""
    return {"pose_noise": pose_noise(e)} if e.views.in_hand_source == "nvs" else {}


def with_pose_noise(e: EvalSettings, factory):
    """``factory`` unchanged for the exact pose, else a :class:`PoseNoiseFactory` around it."""
    noise = pose_noise(e)
    if noise["rot_deg"] == 0 and noise["trans_mm"] == 0:
        return factory
    if factory is None:
        raise ValueError(f"eval.pose_noise={noise}: views={e.views.name} synthesizes nothing, so a pose error "
                         "changes nothing (use a view config whose in_hand_source is nvs)")
    from synih.transforms import PoseNoiseFactory

    return PoseNoiseFactory(factory, **noise)


def depth_noise(e: EvalSettings) -> dict:
    """``eval.depth_noise`` as plain numbers {sigma_mm, holes, seed} (zeros when absent)."""
    node = e.depth_noise
    return {"sigma_mm": float(node.get("sigma_mm", 0.0)), "holes": float(node.get("holes", 0.0)),
            "seed": int(node.get("seed", 0))}


def depth_noise_fields(e: EvalSettings) -> dict:
    """The ``depth_noise`` entry of ``results.json`` where the synthesizer reads the agent view's
    depth (nothing otherwise)."""
    reads_depth = e.views.in_hand_source == "nvs" and av_warp(e.synth) and not learned_depth(e.synth)
    return {"depth_noise": depth_noise(e)} if reads_depth else {}


def with_depth_noise(e: EvalSettings, factory):
    """``factory`` unchanged for the simulator's exact depth, else a :class:`DepthNoiseFactory` around it."""
    noise = depth_noise(e)
    if noise["sigma_mm"] == 0 and noise["holes"] == 0:
        return factory
    if not depth_noise_fields(e):
        raise ValueError(f"eval.depth_noise={noise}: views={e.views.name} with nvs.model.av_warp="
                         f"{e.synth.model.get('av_warp')} reads no depth, so depth noise changes nothing (use"
                         " views=av_synih with the reprojecting synthesizer, nvs.model.av_warp=true)")
    from synih.transforms import DepthNoiseFactory

    return DepthNoiseFactory(factory, **noise)
