"""The evaluation protocol and the ``results.json`` it writes.

Seeds: evaluation uses ``range(seed_start, seed_start + num_seeds)`` (small numbers), the same
for every view config, so AV, AV+GT-IH and AV+Syn-IH start from the same initial states;
demonstrations use seeds >= 10_000_000 (``synih.data.collect.demo_seed``). Each seed runs
``repeats`` trials that differ only in the policy's sampling noise.

Protocols for a view config whose in-hand image is synthesized (``in_hand_source: nvs``):
- ``direct``: the dual-view policy acting on synthesized in-hand views, every trial;
- ``two_stage`` (the paper's): the AV-only policy first; each failed trial is re-run with the
  dual-view policy on synthesized views, and a recovery counts as a success. A trial is fully
  determined by (seed, repeat), so the re-run of a failed trial *is* the direct trial with the
  same (seed, repeat): ``two_stage = av OR direct`` per trial, and only the trials the AV policy
  failed need a dual-view rollout.

Errors: a trial that could not be run (its eval worker kept dying) is masked in the per-trial
arrays, ``None`` in the ``success`` lists and listed under ``errors`` (seed, repeat, message); the
rates are over the completed trials, so an error never counts as a failure.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from synih.files import write_json


def eval_seeds(num_seeds: int, seed_start: int = 0) -> list[int]:
    """The evaluation seeds: ``seed_start .. seed_start + num_seeds - 1``."""
    if num_seeds < 1 or seed_start < 0:
        raise ValueError(f"eval seeds: num_seeds={num_seeds}, seed_start={seed_start}: expected >= 1 and >= 0")
    if seed_start + num_seeds > 10_000_000:
        raise ValueError("eval seeds must stay below 10_000_000, where demonstration seeds start")
    return list(range(seed_start, seed_start + num_seeds))


def success_summary(success: np.ndarray) -> dict[str, Any]:
    """Per-seed lists of per-repeat 0/1 and the mean / std over repeats of the success rate.

    success: int [num_seeds, repeats], a masked array where trials errored (those are ``None``
    in the lists and left out of the rates, never counted as failures). The rate of repeat r is
    the mean over its completed seeds; the mean and the (population) std are taken over the
    ``repeats`` rates, as the paper reports them.
    """
    success = np.ma.asarray(success)
    if success.ndim != 2 or not np.isin(success.compressed(), (0, 1)).all():
        raise ValueError(f"success: expected a [num_seeds, repeats] array of 0/1, got shape {success.shape}")
    rates = success.mean(axis=0)
    if np.ma.count(rates) == 0:
        raise ValueError("success: every trial errored, there is no success rate")
    return {
        "success": success.astype(int).tolist(),
        "success_rate_mean": float(rates.mean()),
        "success_rate_std": float(rates.std()),
        "trials": int(success.count()),
    }


def two_stage(av_success: np.ndarray, dual_success: np.ndarray) -> tuple[np.ma.MaskedArray, int]:
    """The paper's two-stage protocol from per-trial results [num_seeds, repeats]: success where
    the AV-only policy succeeded, else the dual-view re-run's outcome; also the recoveries.
    Masked (errored) where the AV trial errored, or it failed and the re-run errored."""
    av, dual = np.ma.asarray(av_success), np.ma.asarray(dual_success)
    if av.shape != dual.shape:
        raise ValueError(f"two_stage: AV results {av.shape} and dual-view results {dual.shape} differ in shape")
    av_ok, av_err = av.filled(0) == 1, np.ma.getmaskarray(av)
    combined = np.ma.array(np.where(av_ok, 1, dual.filled(0)).astype(int),
                           mask=av_err | (~av_ok & np.ma.getmaskarray(dual)))
    recovered = ~av_err & ~av_ok & ~np.ma.getmaskarray(dual) & (dual.filled(0) == 1)
    return combined, int(recovered.sum())


def error_records(errors, seeds: list[int], success: np.ndarray, what: str) -> list[dict[str, Any]]:
    """``errors`` [(seed, repeat, message)] as JSON records; each must name a masked trial of
    ``success`` and every masked trial must have one."""
    mask = np.ma.getmaskarray(np.ma.asarray(success))
    row = {s: i for i, s in enumerate(seeds)}
    records = [{"seed": int(s), "repeat": int(r), "message": str(m)} for s, r, m in errors]
    named = set()
    for e in records:
        if e["seed"] not in row or not 0 <= e["repeat"] < mask.shape[1] or not mask[row[e["seed"]], e["repeat"]]:
            raise ValueError(f"results: {what} error for seed {e['seed']} repeat {e['repeat']} names no errored trial")
        named.add((row[e["seed"]], e["repeat"]))
    if named != set(zip(*np.nonzero(mask))):
        raise ValueError(f"results: {what} has {int(mask.sum())} errored trials but {len(named)} error records")
    return records


def closed_loop_synthesis(seeds: list[int], success: np.ndarray, psnr: dict) -> dict[str, Any] | None:
    """How good the synthesized in-hand view was along the trials the policy drove (the recorded
    ones, which also render the real view): per trial its success and mean PSNR (dB) over its
    queries, and the mean over all their queries. A held-out score says how the synthesizer does
    on demonstration states; this says how it does where the policy takes the robot. None
    without scored trials. ``psnr``: ``Evaluation.synthesis_psnr``."""
    if not psnr:
        return None
    row = {int(s): i for i, s in enumerate(seeds)}
    trials = [{"seed": int(seed), "repeat": int(repeat), "success": int(success[row[int(seed)], int(repeat)]),
               "queries": len(values), "psnr": float(np.mean(values))} for (seed, repeat), values in sorted(psnr.items())]
    return {"psnr": float(np.mean([v for values in psnr.values() for v in values])), "trials": trials}


def build_results(task: str, views: str, backbone: str, seeds: list[int], direct: np.ndarray,
                  av_only: np.ndarray | None = None, nvs: dict | None = None, errors=(), av_only_errors=(),
                  in_hand_source: str = "render", **extra) -> dict[str, Any]:
    """The ``results.json`` object. ``direct`` holds the trials of the ``views`` config itself;
    where the in-hand image is synthesized (``in_hand_source="nvs"``) pass the AV-only policy's
    trials as ``av_only`` (same seeds and repeats) for the two-stage protocol, and the
    synthesizer's metrics as ``nvs``. Trials that errored are masked entries (``np.ma``) with one
    (seed, repeat, message) in ``errors`` / ``av_only_errors``; they are listed under ``errors``
    and left out of every rate."""
    direct = np.ma.asarray(direct)
    if direct.ndim != 2 or direct.shape[0] != len(seeds):
        raise ValueError(f"results: trials of shape {direct.shape}, expected [{len(seeds)} seeds, repeats]")
    results: dict[str, Any] = {"task": task, "views": views, "backbone": backbone, "protocol": "direct",
                               "seeds": [int(s) for s in seeds], "repeats": int(direct.shape[1]),
                               **success_summary(direct), "errors": error_records(errors, seeds, direct, views)}
    results["protocols"] = {"direct": success_summary(direct)}
    results["in_hand_source"] = in_hand_source
    if in_hand_source == "nvs" and av_only is None:
        raise ValueError(f"results for views={views} (synthesized in-hand view) need the AV-only trials for the "
                         "two_stage protocol")
    if av_only is not None:
        combined, recoveries = two_stage(av_only, direct)
        results["protocols"]["two_stage"] = {
            **success_summary(combined), "recoveries": recoveries,
            "av_only": {**success_summary(av_only), "errors": error_records(av_only_errors, seeds, av_only, "av_only")}}
    if in_hand_source == "nvs":
        if nvs is None or not {"psnr", "ssim", "ms_per_frame"} <= set(nvs):
            raise ValueError(f"results for views={views} (synthesized in-hand view) need nvs metrics psnr, ssim and "
                             "ms_per_frame")
    if nvs is not None:
        results["nvs"] = {k: float(v) if isinstance(v, (int, float, np.floating)) else v for k, v in nvs.items()}
    results.update(extra)
    return results


def write_results(run_dir: str | Path, results: dict[str, Any]) -> Path:
    """Write ``run_dir/results.json`` atomically (a reader never sees a partial file)."""
    path = Path(run_dir) / "results.json"
    write_json(path, results)
    return path
