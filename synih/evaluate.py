"""The evaluation protocol and the ``results.json`` it writes.

Seeds: evaluation uses ``range(seed_start, seed_start + num_seeds)`` (small numbers), the same
for every view config, so AV, AV+GT-IH and AV+Syn-IH start from the same initial states;
demonstrations use seeds >= 10_000_000 (``synih.data.collect.demo_seed``). Each seed runs
``repeats`` trials that differ only in the policy's sampling noise.

Protocols for ``views=av_synih``:
- ``direct``: the dual-view policy acting on synthesized in-hand views, every trial;
- ``two_stage`` (the paper's): the AV-only policy first; each failed trial is re-run with the
  dual-view policy on synthesized views, and a recovery counts as a success. A trial is fully
  determined by (seed, repeat), so the re-run of a failed trial *is* the direct trial with the
  same (seed, repeat): ``two_stage = av OR direct`` per trial, and only the trials the AV policy
  failed need a dual-view rollout.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from synih.artifacts import write_json_atomic


def eval_seeds(num_seeds: int, seed_start: int = 0) -> list[int]:
    """The evaluation seeds: ``seed_start .. seed_start + num_seeds - 1``."""
    if num_seeds < 1 or seed_start < 0:
        raise ValueError(f"eval seeds: num_seeds={num_seeds}, seed_start={seed_start}: expected >= 1 and >= 0")
    if seed_start + num_seeds > 10_000_000:
        raise ValueError("eval seeds must stay below 10_000_000, where demonstration seeds start")
    return list(range(seed_start, seed_start + num_seeds))


def success_summary(success: np.ndarray) -> dict[str, Any]:
    """Per-seed lists of per-repeat 0/1 and the mean / std over repeats of the success rate.

    success: int [num_seeds, repeats]. The rate of repeat r is the mean over seeds; the mean and
    the (population) std are taken over the ``repeats`` rates, as the paper reports them.
    """
    success = np.asarray(success)
    if success.ndim != 2 or not np.isin(success, (0, 1)).all():
        raise ValueError(f"success: expected a [num_seeds, repeats] array of 0/1, got shape {success.shape}")
    rates = success.mean(axis=0)
    return {
        "success": success.astype(int).tolist(),
        "success_rate_mean": float(rates.mean()),
        "success_rate_std": float(rates.std()),
    }


def two_stage(av_success: np.ndarray, dual_success: np.ndarray) -> tuple[np.ndarray, int]:
    """The paper's two-stage protocol from per-trial results [num_seeds, repeats]: success where
    the AV-only policy succeeded, else the dual-view re-run's outcome; also the recoveries."""
    av, dual = np.asarray(av_success), np.asarray(dual_success)
    if av.shape != dual.shape:
        raise ValueError(f"two_stage: AV results {av.shape} and dual-view results {dual.shape} differ in shape")
    recovered = (av == 0) & (dual == 1)
    return np.where(av == 1, 1, dual).astype(int), int(recovered.sum())


def build_results(task: str, views: str, backbone: str, seeds: list[int], direct: np.ndarray,
                  av_only: np.ndarray | None = None, nvs: dict | None = None, **extra) -> dict[str, Any]:
    """The ``results.json`` object (schema of CONTRACTS.md). ``direct`` holds the trials of the
    ``views`` config itself; for ``av_synih`` pass the AV-only policy's trials as ``av_only``
    (same seeds and repeats) to add the two-stage protocol."""
    direct = np.asarray(direct)
    if direct.shape[0] != len(seeds):
        raise ValueError(f"results: {direct.shape[0]} rows of trials for {len(seeds)} seeds")
    results: dict[str, Any] = {"task": task, "views": views, "backbone": backbone, "protocol": "direct",
                               "seeds": [int(s) for s in seeds], "repeats": int(direct.shape[1]),
                               **success_summary(direct)}
    results["protocols"] = {"direct": success_summary(direct)}
    if views == "av_synih":
        if av_only is None:
            raise ValueError("results for views=av_synih need the AV-only trials for the two_stage protocol")
        combined, recoveries = two_stage(av_only, direct)
        results["protocols"]["two_stage"] = {**success_summary(combined), "recoveries": recoveries,
                                             "av_only": success_summary(av_only)}
        if nvs is None or not {"psnr", "ssim", "ms_per_frame"} <= set(nvs):
            raise ValueError("results for views=av_synih need nvs metrics psnr, ssim and ms_per_frame")
    if nvs is not None:
        results["nvs"] = {k: float(v) if isinstance(v, (int, float, np.floating)) else v for k, v in nvs.items()}
    results.update(extra)
    return results


def write_results(run_dir: str | Path, results: dict[str, Any]) -> Path:
    """Write ``run_dir/results.json`` atomically (a reader never sees a partial file)."""
    path = Path(run_dir) / "results.json"
    write_json_atomic(path, results)
    return path
