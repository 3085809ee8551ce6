"""Evaluations kept as artifacts: the trials of a policy on a set of seeds run once.

A trial is fixed by the policy's weights, the env config, its (seed, repeat) and the step limit
(see :mod:`synih.rollout`), not by ``workers``/``retries`` nor by whether it was recorded. So an
evaluation without synthesis is an artifact of kind ``eval`` (:class:`synih.artifacts.Artifact`)
keyed by exactly these and ``rollout.TRIAL_VERSION``: the two-stage protocol's AV-only trials
reuse the AV job's, a rerun sweep reuses every finished evaluation, and two jobs that need the
same one wait on its lock instead of running it twice. An evaluation with errored trials (a
worker kept dying) is not kept; delete the entry to run it again.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from synih.artifacts import Artifact
from synih.files import write_json
from synih.rollout import TRIAL_VERSION, Evaluation, evaluate_policy

TRIALS_FILE = "trials.json"


def eval_spec(policy_id: str, env_config, seeds, repeats: int, max_steps: int) -> dict:
    """What an evaluation artifact's hash covers (``policy_id``: the policy artifact's hash, plus
    ``/step_XXXXXXXX`` for one of its step checkpoints)."""
    return {"version": TRIAL_VERSION, "policy": str(policy_id), "env": env_config.record(),
            "seeds": [int(s) for s in seeds], "repeats": int(repeats), "max_steps": int(max_steps)}


def evaluate_cached(root, policy_id: str, policy, env_config, *, seeds, repeats: int, max_steps: int,
                    videos: int = 0, video_dir: Path | None = None, **kw) -> Evaluation:
    """``evaluate_policy(policy, env_config, seeds, repeats, max_steps, **kw)``, kept under
    ``root/eval/<hash>/trials.json`` and reused. ``policy``: a policy directory or a
    ``VisuomotorPolicy``; ``policy_id`` names its weights (see :func:`eval_spec`). ``videos`` are
    recorded when the evaluation runs (a reused one has none). No synthesis here: a trial on a
    synthesized view also depends on the synthesizer."""
    if "in_hand_transform_factory" in kw:
        raise ValueError("evaluate_cached: evaluations with a synthesized in-hand view are not cached")
    art = Artifact(root, "eval", eval_spec(policy_id, env_config, seeds, repeats, max_steps))
    with art.lock():
        if art.done:
            print(f"[eval] reusing {art.dir}")
            trials = json.loads((art.dir / TRIALS_FILE).read_text())["success"]
            return Evaluation(np.ma.masked_array(trials, dtype=np.int64), [], [])
        out = evaluate_policy(policy, env_config, seeds, repeats, max_steps, videos=videos, video_dir=video_dir, **kw)
        if not out.errors:
            write_json(art.open() / TRIALS_FILE, {"success": out.success.filled(-1).tolist()})
            art.commit()
    return out


__all__ = ["TRIALS_FILE", "eval_spec", "evaluate_cached"]
