"""One experiment's results as the report reads them: per task, view config and policy training
seed, the success rate of each seed, their mean and spread, and the two controls of the paper's
two-stage protocol.

A result's training seed is its ``training_seed`` (0 where it records none: the files written
before seeds were kept). A cell's spread is the std over training seeds; a cell with a single
training seed falls back to the std over evaluation repeats (``one_seed``), which says how
repeatable the evaluation is, not how a retrain moves the number.

The two-stage protocol re-runs each failure of the AV-only policy with the dual-view policy on
synthesized views and counts any success; a second try alone can raise a rate. Its controls,
computed trial by trial from the same training seed's ``av`` and ``av_gtih`` results (same
evaluation seeds and repeats):

- *AV retry*: the AV-only policy's own second try on its failures, read from its next
  evaluation repeat of the same seed (repeat r retries with repeat r+1, the last with the first):
  the same initial state, fresh sampling noise.
- *two-stage GT-IH*: AV-only, then the dual-view policy on the real in-hand view for each failure.
"""

from __future__ import annotations

import numpy as np

AV_RETRY, TWO_STAGE_GTIH = "AV retry", "two-stage GT-IH"
CONTROL_ORDER = {AV_RETRY: (9, "", 0), TWO_STAGE_GTIH: (9, "", 1)}  # after every view config's columns


def training_seed(result: dict) -> int:
    """The policy training seed of a result (0 where it records none)."""
    return int(result.get("training_seed") or 0)


def trials(success: list[list]) -> np.ma.MaskedArray:
    """A result's per-trial ``success`` lists (None: errored) as a masked [seeds, repeats] array;
    a value other than 0, 1 or None is a ValueError, not a truncated success."""
    values = np.ma.masked_invalid(np.array(success, dtype=float))
    if not np.isin(values.compressed(), (0, 1)).all():
        raise ValueError(f"success holds {sorted(set(values.compressed()) - {0.0, 1.0})}, expected 0, 1 or null per trial")
    return np.ma.array(values.filled(0).astype(int), mask=np.ma.getmaskarray(values))


def by_seed(results: list[dict]) -> dict[tuple[str, int], dict[str, dict]]:
    """(task, training seed) -> in-hand source (``none``, ``render``, ``nvs``) -> its result;
    the last result of a source wins."""
    out: dict[tuple[str, int], dict[str, dict]] = {}
    for r in results:
        out.setdefault((r["task"], training_seed(r)), {})[r.get("in_hand_source", "render")] = r
    return out


def controls(av: dict, gtih: dict | None) -> dict[str, dict]:
    """The two-stage protocol's controls of one training seed, each a success summary
    (:func:`synih.evaluate.success_summary`): ``AV retry`` from the AV-only run alone and, with
    the real-view run ``gtih`` on the same trials, ``two-stage GT-IH``."""
    from synih.evaluate import success_summary, two_stage

    a = trials(av["success"])
    out = {}
    if a.shape[1] > 1:
        out[AV_RETRY] = success_summary(two_stage(a, np.ma.concatenate([a[:, 1:], a[:, :1]], axis=1))[0])
    if gtih is not None and av["seeds"] == gtih["seeds"] and np.shape(gtih["success"]) == a.shape:
        out[TWO_STAGE_GTIH] = success_summary(two_stage(a, trials(gtih["success"]))[0])
    return out


def aggregate(per_seed: dict[int, dict]) -> dict:
    """One table cell from its training seeds' entries (seed -> {rate, std, n, repeats, errors,
    nvs}): the mean and (population) std of the seeds' rates, or the one seed's rate and its std
    over repeats (``one_seed``); ``nvs`` is the lowest seed's synthesizer record, ``nvs_seeds``
    every seed's that has one (a synthesizer retrained for another seed differs)."""
    seeds = sorted(per_seed)
    rates = np.array([per_seed[s]["rate"] for s in seeds])
    first = per_seed[seeds[0]]
    one = len(seeds) == 1
    synthesizers = [per_seed[s]["nvs"] for s in seeds if per_seed[s]["nvs"]]
    return {"mean": float(rates.mean()), "std": float(first["std"] if one else rates.std()), "one_seed": one,
            "training_seeds": seeds, "rates": [float(x) for x in rates], "n": first["n"], "repeats": first["repeats"],
            "errors": sum(per_seed[s]["errors"] for s in seeds),
            "nvs": synthesizers[0] if synthesizers else None, "nvs_seeds": synthesizers}


def entry(summary: dict, n: int, repeats: int, nvs: dict | None = None) -> dict:
    """One training seed's entry of a cell, from a success summary of ``n`` seeds x ``repeats``."""
    return {"rate": summary["success_rate_mean"], "std": summary["success_rate_std"], "n": n, "repeats": repeats,
            "errors": n * repeats - summary.get("trials", n * repeats), "nvs": nvs}
