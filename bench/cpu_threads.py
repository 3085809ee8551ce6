"""CPU threads: policy training speed with 1 and all-core torch threads, alone and beside another job.

    .venv/bin/python bench/cpu_threads.py [--steps 15] [--repeats 3]

One training step of the dual-view policy with the settings ``python train.py`` composes (CPU
profile, Lift; random inputs: speed does not depend on content; see train_speed.py) is timed in spawned
processes: one job alone, then two identical jobs started together (a barrier lines them up),
for each thread count. Prints the median seconds per step over ``--steps`` steps x ``--repeats``
runs, each job's steps/s, the machine's total, and the slowdown against the same job alone;
the load average before and after says what else shared the cores.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def job(threads: int, steps: int, barrier, out) -> None:
    """Time ``steps`` training steps (after 2 warm-up steps) with ``threads`` torch threads."""
    import torch
    from train_speed import policy_trainer

    torch.set_num_threads(threads)
    with tempfile.TemporaryDirectory() as tmp:
        trainer, _, batch = policy_trainer("today", tmp)
        for _ in range(2):
            trainer.train_step(batch)
        barrier.wait()
        times = []
        for _ in range(steps):
            t0 = time.perf_counter()
            trainer.train_step(batch)
            times.append(time.perf_counter() - t0)
    out.put(times)


def run(threads: int, jobs: int, steps: int) -> list[list[float]]:
    """Per-job step times of ``jobs`` concurrent jobs with ``threads`` threads each."""
    ctx = mp.get_context("spawn")
    barrier, out = ctx.Barrier(jobs), ctx.Queue()
    procs = [ctx.Process(target=job, args=(threads, steps, barrier, out)) for _ in range(jobs)]
    for p in procs:
        p.start()
    results = [out.get() for _ in procs]
    for p in procs:
        p.join()
    return results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=15)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    cores = os.cpu_count() or 1
    counts = sorted({1, cores})
    load0 = os.getloadavg()[0]
    rows, alone = [], {}
    for jobs in (1, 2):
        for threads in counts:
            times = {i: [] for i in range(jobs)}
            for _ in range(a.repeats):
                for i, t in enumerate(run(threads, jobs, a.steps)):
                    times[i] += t
            med = [statistics.median(t) for t in times.values()]
            if jobs == 1:
                alone[threads] = med[0]
            rows.append((threads, jobs, max(med), 1 / max(med), sum(1 / m for m in med), max(med) / alone[threads]))
    print(f"{cores} cores; load average {load0:.2f} before, {os.getloadavg()[0]:.2f} after")
    print(f"{'threads':>7s} {'jobs':>4s} {'s/step':>7s} {'steps/s/job':>11s} {'total steps/s':>13s} {'vs alone':>8s}")
    for threads, jobs, s, per, total, slow in rows:
        print(f"{threads:7d} {jobs:4d} {s:7.3f} {per:11.2f} {total:13.2f} {slow:7.2f}x")


if __name__ == "__main__":
    main()
