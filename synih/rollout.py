"""Closed-loop evaluation of a trained policy: success per (seed, repeat) on a TorchRL env.

The env is ``TransformedEnv(base, Compose(per-step in-hand source?, frame recorder?,
obs_history_transforms, chunk_executor, synthesis?))`` (synthesis runs once per policy query)
with ``base`` one :class:`RobosuiteEnv` (``workers=1``, trials run one after the other) or one
``ParallelEnv`` kept for the whole evaluation, running a queue of trials (:func:`run_queue`): a
worker whose trial ends starts the next one at once (a partial reset of its row) while the
others go on, and the policy (and the synthesizer) answers all running rows in one batch.
A trial is defined the same way on both paths, so its result does not depend on ``workers``
or on which worker ran it after which trial:

- every env is built from the same ``env_config`` (its ``seed`` fixes the model, e.g. object
  sizes) with ``horizon = max_steps``; before the trial's reset the env is reseeded with the
  trial's ``seed`` (``set_seed``, per worker on the parallel path): the seed fixes the initial
  state, whatever the env ran before;
- the actor's noise generator is seeded with ``trial_seed(seed, repeat)``: repeats of a seed
  start from the same state and differ only in the policy's sampling noise.

A trial succeeds if the env reports ``terminated`` (= task success) before ``max_steps`` env
steps. A worker process that dies (crash, OOM kill) makes the batched step/reset raise: the
ParallelEnv is rebuilt and the trials that were running re-run, each up to ``retries`` times;
after that they are recorded as errors (masked in ``Evaluation.success``), never as failures.

Videos: the first ``videos`` trials run on an env of their own that also renders the real
in-hand camera (under ``keys.IH_IMAGE_GT`` where the policy does not read the rendered image:
never a policy input); every env step's agent view | real in-hand | synthesized in-hand is written
to ``video_dir/seed<S>_repeat<R>.mp4``. Only these trials pay for the extra camera.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from collections import deque
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase, ParallelEnv, TransformedEnv
from torchrl.envs.transforms import Compose, RenameTransform, Transform
from tqdm.auto import tqdm

from synih import keys
from synih.envs import EnvConfig, make_env
from synih.modules.policy import VisuomotorPolicy, load_policy
from synih.modules.policy_module import PolicyActor, chunk_executor, obs_history_transforms
from synih.transforms import ReprojectAgentView, SynthesizeInHand
from synih.video import FrameRecorder, write_mp4

log = logging.getLogger("synih")

# What a trial does (reset, seeding, stepping, success): bump when a change here changes it, so
# cached evaluations (synih.eval_cache) stop matching.
TRIAL_VERSION = 1

EnvFn = Callable[[EnvConfig], EnvBase]


def trial_seed(seed: int, repeat: int) -> int:
    """Seed of the actor's noise generator for trial (``seed``, ``repeat``): distinct per pair."""
    return int(np.random.SeedSequence([int(seed), int(repeat)]).generate_state(1)[0])


def real_in_hand_env(env_fn: EnvFn, config: EnvConfig) -> EnvBase:
    """``env_fn(config)`` rendering the in-hand camera too, its image renamed to
    ``keys.IH_IMAGE_GT`` so that nothing the policy reads changes (module level: pickles)."""
    cams = tuple(dict.fromkeys((*config.render_cameras, keys.EYE_IN_HAND)))
    base = env_fn(dataclasses.replace(config, render_cameras=cams))
    return TransformedEnv(base, RenameTransform(in_keys=[keys.IH_IMAGE], out_keys=[keys.IH_IMAGE_GT]))


class RowActors(TensorDictModuleBase):
    """One :class:`PolicyActor` generator per batch row, sharing one policy.

    On a batched env [B] each row samples its noise from its own generator, so a trial's actions
    are the same whether it runs alone or next to others. in/out keys as ``PolicyActor``.
    """

    def __init__(self, policy: VisuomotorPolicy, seeds: Sequence[int]):
        super().__init__()
        self.actors = [PolicyActor(policy, seed=s) for s in seeds]
        self.in_keys, self.out_keys = self.actors[0].in_keys, self.actors[0].out_keys

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_size != (len(self.actors),):
            raise ValueError(f"RowActors: got batch_size {tuple(tensordict.batch_size)}, expected ({len(self.actors)},)")
        rows = [actor(tensordict[i].select(*self.in_keys)) for i, actor in enumerate(self.actors)]
        tensordict.set(keys.ACTION_CHUNK, torch.stack([r.get(keys.ACTION_CHUNK) for r in rows]))
        return tensordict


def first_episode_success(rollout: TensorDictBase) -> torch.Tensor:
    """Bool [*B]: whether the first episode of each env in a rollout [*B, T] ended in success
    (``terminated`` at or before its first ``done``; later auto-reset episodes are ignored)."""
    done = rollout.get(("next", "done"))[..., 0]
    terminated = rollout.get(("next", "terminated"))[..., 0]
    before_first_done = (done.long().cumsum(-1) - done.long()) == 0  # steps up to the first done
    return (terminated & before_first_done).any(-1)


def run_trial(env: EnvBase, actor: PolicyActor, seed: int, repeat: int, queries: int) -> TensorDictBase:
    """One trial on a single (unbatched) eval env: reseed env and actor, roll out until done or
    ``queries`` policy queries; returns the rollout [T] (one entry per query)."""
    env.set_seed(seed)
    actor.set_seed(trial_seed(seed, repeat))
    return env.rollout(queries, actor, break_when_any_done=True)


def run_batch(env: TransformedEnv, policy: VisuomotorPolicy, trials: Sequence[tuple[int, int]],
              queries: int) -> TensorDictBase:
    """One trial (seed, repeat) per row of an eval env over a ``ParallelEnv`` [B]: reseed each
    worker, roll out until every row is done (done rows stop stepping) or ``queries`` queries;
    returns the rollout [B, T]. The env persists across calls: a worker's history does not matter."""
    base = env.base_env
    if not isinstance(base, ParallelEnv) or len(trials) != base.num_workers:
        got = f"{type(base).__name__}" + (f" of {base.num_workers} workers" if isinstance(base, ParallelEnv) else "")
        raise ValueError(f"run_batch: {len(trials)} trials need an eval env over a ParallelEnv of as many workers, "
                         f"got {got}")
    for j, (seed, _) in enumerate(trials):
        base[j].set_seed(int(seed), static_seed=True)
    actor = RowActors(policy, [trial_seed(s, r) for s, r in trials])
    return env.rollout(queries, actor, break_when_any_done=False, break_when_all_done=True)


def run_queue(env: TransformedEnv, policy: VisuomotorPolicy, todo: deque, queries: int, on_done,
              running: list) -> None:
    """Run the trials of ``todo`` [(seed, repeat)] on an eval env over a ``ParallelEnv``, each
    worker taking the next trial as soon as its own ends; ``on_done(trial, success)`` per trial.

    A trial starts with its worker reseeded and its row's noise generator seeded as in
    :func:`run_trial`, then a reset of that row only; it ends at its first ``done`` (success:
    ``terminated``) or after ``queries`` policy queries. Each step queries the policy once for
    every running row; a worker with no trial left stops stepping. ``running`` is kept equal to
    the trials in flight (so a caller can re-run them after a worker crash)."""
    base = env.base_env
    n = base.num_workers
    actors = RowActors(policy, [0] * n)
    slot: list[tuple[int, int] | None] = [None] * n
    asked = [0] * n

    def start(j: int) -> None:
        slot[j], asked[j] = (todo.popleft() if todo else None), 0
        if slot[j] is not None:
            seed, repeat = slot[j]
            base[j].set_seed(int(seed), static_seed=True)
            actors.actors[j].set_seed(trial_seed(seed, repeat))
        running[:] = [t for t in slot if t is not None]

    for j in range(n):
        start(j)
    td = env.reset()
    while any(t is not None for t in slot):
        active = torch.tensor([t is not None for t in slot])
        if not active.all():
            td.set("_step", active.unsqueeze(-1))  # idle workers do not step
        td = env.step(actors(td))
        done = td.get(("next", "done")).reshape(n)
        terminated = td.get(("next", "terminated")).reshape(n)
        ended = torch.zeros(n, dtype=torch.bool)
        for j in range(n):
            if slot[j] is None:
                continue
            asked[j] += 1
            if bool(done[j]) or asked[j] >= queries:
                on_done(slot[j], bool(terminated[j]))
                ended[j] = True
                start(j)
        td = env.step_mdp(td)
        td.pop("_step", None)
        if ended.any():
            td.set("_reset", ended.unsqueeze(-1))
            td = env.reset(td)
            td.pop("_reset", None)


class StepInputWithout(Transform):
    """Drop ``keys`` from the input of the base env's step (the inverse pass); nothing else.

    Put first, it keeps the history-stacked observations ([*B, obs_horizon, ...]) away from the
    base env: TorchRL 0.15's batched envs fill the rows a partial step skips (rows done inside an
    action chunk) from the step's input, and a stacked entry there breaks the history transforms.
    Skipped rows get zero observations instead; their done flags still come from the input.
    (``ExcludeTransform(inverse=True)`` would do this, but its reset returns the reset's input.)
    """

    def __init__(self, keys: Sequence):
        super().__init__()
        self.dropped = list(keys)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.exclude(*self.dropped)


QUERY_TIME = (ReprojectAgentView, SynthesizeInHand)  # what the policy's query needs, not every env step


def split_in_hand_source(source: Transform | None) -> tuple[list[Transform], list[Transform]]:
    """The in-hand source's transforms (one, or a Compose, possibly nested) as (per env step, once
    per query): the synthesis and the reprojection it reads run once per policy query, the rest
    (e.g. PerturbPose) at every step, in their order."""
    def flat(t):
        return [x for part in t.transforms for x in flat(part)] if isinstance(t, Compose) else [t]

    parts = [] if source is None else flat(source)
    for t in parts:
        t.reset_parent()
    return [t for t in parts if not isinstance(t, QUERY_TIME)], [t for t in parts if isinstance(t, QUERY_TIME)]


def _io(t: Transform) -> tuple[list, list]:
    """(in_keys, out_keys) of a query-time transform (a synthesis transform's are its module's)."""
    return (t.module.in_keys, t.module.out_keys) if isinstance(t, SynthesizeInHand) else (t.in_keys, t.out_keys)


def make_eval_env(
    policy: VisuomotorPolicy, base: EnvBase, in_hand_transform_factory: Callable[[], Transform] | None = None,
    recorder: FrameRecorder | None = None,
) -> TransformedEnv:
    """The policy's env: per-step in-hand source transforms, optional frame recorder, observation
    history, chunk execution, then the synthesis transforms: they run once per query, on the
    stacked window of their inputs (``obs_horizon`` frames each of the agent view, T_AV->IH and
    fovy), not at every env step. The recorder sits before the chunk executor, so it sees every
    env step; the synthesized panels it shows are those of the last query (what the policy read).

    Checks that the env provides every key the policy reads (e.g. the in-hand image: rendered,
    or written by the transform) and raises a one-line ValueError naming the missing ones.
    """
    per_step, on_query = split_in_hand_source(in_hand_transform_factory() if in_hand_transform_factory else None)
    written = {k for t in on_query for k in _io(t)[1]}
    read = [k for t in on_query for k in _io(t)[0] if k not in written]  # the env's: stacked per window
    images = [k for k in policy.config.image_keys if k not in written]  # the synthesized one is stacked already
    spec = base.observation_spec  # the synthesizer's other inputs are stacked too, each with its own event ndim
    extra = {k: len(spec[k].shape) - base.batch_dims for k in dict.fromkeys(read) if k not in images and k in spec.keys(True, True)}
    parts = [StepInputWithout([*PolicyActor(policy).in_keys, *extra]), *per_step]
    if recorder is not None:
        recorder.hold({k for t in on_query if isinstance(t, SynthesizeInHand) for k in t.module.out_keys})
    parts += [recorder] if recorder is not None else []
    parts += [obs_history_transforms(policy.config, images, extra), chunk_executor(), *on_query]
    parts += [recorder.tap()] if recorder is not None and recorder.held else []
    # a TransformedEnv base (e.g. real_in_hand_env) is unwrapped: its transforms run first
    env = TransformedEnv(base, Compose(*parts), auto_unwrap=True)
    have = set(env.observation_spec.keys(include_nested=True, leaves_only=True))
    missing = [k for k in PolicyActor(policy).in_keys if k not in have]
    if recorder is not None:
        missing += [k for k in recorder.in_keys if k not in have]
    if missing:
        raise ValueError(
            f"evaluation env: the policy or the video reads {missing}, which the env does not provide "
            "(render the in-hand camera or pass in_hand_transform_factory)"
        )
    return env


class Recording(NamedTuple):
    """What a recorded trial kept: its video frames (uint8 [H, W, 3] each), where the in-hand
    view is synthesized the PSNR (dB) of the view the policy read at each query against the real
    one, and the ``keep`` keys of its env steps (a TensorDict [T], or None)."""

    frames: list
    psnr: list
    steps: TensorDictBase | None = None


class TrialError(NamedTuple):
    """A trial that could not be run (its worker kept dying): never counted as a failure."""

    seed: int
    repeat: int
    message: str


@dataclasses.dataclass
class Evaluation:
    """What :func:`evaluate_policy` returns.

    success: int64 masked array [num_seeds, repeats], 1/0 per trial, masked where the trial
    errored (``success.mean()`` and friends skip those); errors: one ``TrialError`` per masked
    trial; videos: the mp4 files written; synthesis_psnr: {(seed, repeat): [dB per query]} of the
    recorded trials whose in-hand view was synthesized (the view against the real one); steps:
    {(seed, repeat): TensorDict [T]} of the recorded trials' ``keep`` keys at every env step.
    """

    success: np.ma.MaskedArray
    errors: list[TrialError]
    videos: list[Path]
    synthesis_psnr: dict = dataclasses.field(default_factory=dict)
    steps: dict = dataclasses.field(default_factory=dict)


class _Runner:
    """Runs trials on one eval env: in-process (``workers=1``, one trial at a time), or one
    ``ParallelEnv`` of ``workers``: a trial queue (:func:`run_queue`), or, for recorded trials,
    lock-step batches (a short batch is padded with copies of its first trial, whose results are
    dropped) so that each row's frames are one trial's. ``close`` after a worker crash; the next
    run rebuilds the env."""

    def __init__(self, policy, base_fn: Callable[[], EnvBase], in_hand_factory, workers: int, queries: int,
                 panels: Sequence | None = None, score: tuple | None = None, keep: Sequence = ()):
        self.policy, self.base_fn, self.in_hand_factory = policy, base_fn, in_hand_factory
        self.workers, self.queries, self.panels, self.score, self.keep = workers, queries, panels, score, keep
        self.env, self.recorder, self._procs = None, None, []
        self.running: list[tuple[int, int]] = []  # the queue's trials in flight

    def _build(self) -> None:
        parallel = self.workers > 1
        # TorchRL's ParallelEnv resets this process's torch threads at start and close (close: to
        # those at torchrl's import); the policy and the synthesizer keep the run's own count, or
        # their float sums round differently after the first parallel evaluation.
        self._threads = torch.get_num_threads()
        base = (ParallelEnv(self.workers, self.base_fn, mp_start_method="spawn", num_threads=self._threads)
                if parallel else self.base_fn())
        self.recorder = FrameRecorder(self.panels, self.keep) if self.panels else None
        self.env = make_eval_env(self.policy, base, self.in_hand_factory, self.recorder)
        if parallel:  # started after the transforms are attached, as a first reset would
            base.start()
            self._procs = list(base._workers)  # the worker processes, to tell a crash from a bug

    def run(self, batch: Sequence[tuple[int, int]]) -> tuple[list[bool], list["Recording"]]:
        """Success and recording of each (seed, repeat) of ``batch`` (<= workers trials)."""
        if self.env is None:
            self._build()
        if self.workers == 1:
            (seed, repeat), = batch
            ok = [bool(first_episode_success(run_trial(self.env, PolicyActor(self.policy), seed, repeat, self.queries)))]
        else:
            rows = [*batch, *[batch[0]] * (self.workers - len(batch))]
            ok = first_episode_success(run_batch(self.env, self.policy, rows, self.queries)).tolist()[: len(batch)]
        if self.recorder is None:
            return ok, [Recording([], []) for _ in batch]
        scores = self.recorder.query_psnr(*self.score) if self.score else [[] for _ in batch]
        return ok, [Recording(f, p, self.recorder.kept(b))
                    for b, (f, p) in enumerate(zip(self.recorder.frames[: len(batch)], scores))]

    def queue(self, todo: deque, on_done) -> None:
        """Run every trial of ``todo`` (popped as they start) on the ParallelEnv's trial queue."""
        if self.env is None:
            self._build()
        run_queue(self.env, self.policy, todo, self.queries, lambda trial, ok: on_done(trial, ok, Recording([], [])),
                  self.running)

    def crashed(self) -> bool:
        """Whether a worker process of the current env has died."""
        def dead(p) -> bool:
            try:
                return not p.is_alive()
            except ValueError:  # torchrl closed the process object after seeing it dead
                return True

        return any(dead(p) for p in self._procs)

    def close(self) -> None:
        if self.env is None:
            return
        try:
            self.env.close(raise_if_closed=False)
        except Exception:
            if not self.crashed():
                raise
            self.env.base_env.is_closed = True  # torchrl's shutdown refuses a dead worker: end them here
        finally:
            torch.set_num_threads(self._threads)
        for p in self._procs:
            try:
                if p.is_alive():
                    p.kill()
                p.join(timeout=5)
            except ValueError:
                pass  # already closed
        self.env, self.recorder, self._procs = None, None, []


def _run_queued(runner: _Runner, trials, retries: int, on_done) -> list[TrialError]:
    """Run ``trials`` on the runner's trial queue; when a worker dies, the trials in flight go
    back to the front of the queue on a rebuilt env, each up to ``retries`` times, then are
    reported as errors."""
    errors, failed = [], {}
    todo = deque(trials)
    try:
        while todo:
            try:
                runner.queue(todo, on_done)
            except Exception as err:
                if not runner.crashed():
                    raise
                lost, message = list(runner.running), f"eval worker died ({type(err).__name__}: {err})"
                log.warning("trials %s: %s", lost, message)
                runner.close()
                for trial in reversed(lost):
                    failed[trial] = failed.get(trial, 0) + 1
                    if failed[trial] > retries:
                        errors.append(TrialError(*trial, f"{message}, attempt {failed[trial]} of {retries + 1}"))
                    else:
                        todo.appendleft(trial)
    finally:
        runner.close()
    return sorted(errors)


def _run_trials(runner: _Runner, trials, retries: int, on_done) -> list[TrialError]:
    """Run ``trials`` [(seed, repeat)]: on the trial queue (several workers, nothing recorded), or
    in batches of ``runner.workers``; a batch whose worker dies is re-run on a rebuilt env up to
    ``retries`` times, then reported as errors."""
    if runner.workers > 1 and not runner.panels:
        return _run_queued(runner, trials, retries, on_done)
    errors = []
    try:
        for start in range(0, len(trials), runner.workers):
            batch = trials[start : start + runner.workers]
            for attempt in range(retries + 1):
                try:
                    ok, frames = runner.run(batch)
                except Exception as err:
                    if not runner.crashed():
                        raise
                    message = f"eval worker died ({type(err).__name__}: {err}), attempt {attempt + 1} of {retries + 1}"
                    log.warning("trials %s: %s", batch, message)
                    runner.close()
                    continue
                for trial, o, f in zip(batch, ok, frames):
                    on_done(trial, o, f)
                break
            else:
                errors += [TrialError(s, r, message) for s, r in batch]
    finally:
        runner.close()
    return errors


def _as_policy(policy_dir_or_policy) -> VisuomotorPolicy:
    if isinstance(policy_dir_or_policy, VisuomotorPolicy):
        return policy_dir_or_policy.eval()
    if isinstance(policy_dir_or_policy, (str, Path)):
        return load_policy(policy_dir_or_policy)
    raise TypeError(f"evaluate_policy: expected a VisuomotorPolicy or a policy directory, got {type(policy_dir_or_policy).__name__}")


def _check_args(policy: VisuomotorPolicy, env_config: EnvConfig, seeds, repeats, max_steps, workers, videos, retries,
                video_dir) -> None:
    if not isinstance(env_config, EnvConfig):
        raise TypeError(f"evaluate_policy: env_config must be an EnvConfig, got {type(env_config).__name__}")
    if tuple(policy.config.image_size) != (env_config.image_size, env_config.image_size):
        raise ValueError(
            f"evaluate_policy: env image_size={env_config.image_size}, policy expects {tuple(policy.config.image_size)}"
        )
    if not seeds or any(not isinstance(s, (int, np.integer)) or s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise ValueError(f"evaluate_policy: seeds={list(seeds)}: expected distinct non-negative ints")
    for name, value, low in (("repeats", repeats, 1), ("max_steps", max_steps, 1), ("workers", workers, 1),
                             ("videos", videos, 0), ("retries", retries, 0)):
        if value < low:
            raise ValueError(f"evaluate_policy: {name}={value}: expected >= {low}")
    if videos and video_dir is None:
        raise ValueError(f"evaluate_policy: videos={videos} needs a video_dir")


@torch.no_grad()
def evaluate_policy(
    policy_dir_or_policy,
    env_config: EnvConfig,
    seeds: Sequence[int],
    repeats: int = 1,
    max_steps: int = 400,
    in_hand_transform_factory: Callable[[], Transform] | None = None,
    workers: int = 1,
    *,
    videos: int = 0,
    video_dir: str | Path | None = None,
    retries: int = 2,
    env_fn: EnvFn = make_env,
    progress: str | None = "eval",
    keep: Sequence = (),
) -> Evaluation:
    """Run every (seed, repeat) trial; see the module docstring for what a trial is.

    ``policy_dir_or_policy``: a ``VisuomotorPolicy`` (put in eval mode) or a directory for
    ``load_policy``. ``in_hand_transform_factory``: builds the transform that writes
    ``keys.IH_IMAGE`` (av_synih); without it the env must render the in-hand camera if the
    policy reads it. ``workers`` > 1: trials run in batches on one ``ParallelEnv`` of that size.
    ``videos``: record the first that many trials (in seed, repeat order) into ``video_dir``.
    ``retries``: re-runs of a batch whose worker died. ``env_fn``: builds the base env from an
    ``EnvConfig`` (picklable for workers > 1). ``progress``: the label of a progress bar of
    trials done with the running success count and errored trials (None: no bar). ``keep``:
    observation keys the recorded trials also keep at every env step (``Evaluation.steps``); the
    real in-hand image is there under ``keys.IH_IMAGE_GT`` where the policy's in-hand view is synthesized.
    """
    policy = _as_policy(policy_dir_or_policy)
    seeds = [int(s) for s in seeds]
    _check_args(policy, env_config, seeds, repeats, max_steps, workers, videos, retries, video_dir)
    if keep and not videos:
        raise ValueError(f"evaluate_policy: keep={list(keep)} is kept by the recorded trials; videos=0 records none")
    config = dataclasses.replace(env_config, horizon=max_steps)
    queries = math.ceil(max_steps / policy.config.n_action_steps)
    trials = [(s, r) for s in seeds for r in range(repeats)]
    row = {s: i for i, s in enumerate(seeds)}
    success = np.ma.masked_all((len(seeds), repeats), dtype=np.int64)
    written: list[Path] = []
    synthesis_psnr: dict = {}
    steps: dict = {}

    bar = tqdm(total=len(trials), desc=progress, unit="trial", dynamic_ncols=True, disable=progress is None)
    tally = {"ok": 0, "done": 0, "errors": 0}

    def record(trial, ok, recording):
        success[row[trial[0]], trial[1]] = int(ok)
        tally["ok"], tally["done"] = tally["ok"] + int(ok), tally["done"] + 1
        show()
        if recording.frames:
            path = Path(video_dir) / f"seed{trial[0]}_repeat{trial[1]}.mp4"
            written.append(write_mp4(path, recording.frames, fps=config.control_freq))
        if recording.psnr:
            synthesis_psnr[tuple(trial)] = recording.psnr
        if recording.steps is not None:
            steps[tuple(trial)] = recording.steps

    def show(new_errors=()):
        tally["errors"] += len(new_errors)
        bar.update(1 if not new_errors else len(new_errors))
        postfix = {"success": f"{tally['ok']}/{tally['done']}"}
        if tally["errors"]:
            postfix["errored"] = tally["errors"]
        bar.set_postfix(postfix, refresh=False)

    def run(runner, batch):
        new = _run_trials(runner, batch, retries, record)
        if new:
            show(new)
        return new

    recorded, rest = trials[:videos], trials[videos:]
    errors = []
    if recorded:
        real_rendered = in_hand_transform_factory is None and keys.EYE_IN_HAND in config.render_cameras
        panels = [keys.AV_IMAGE, keys.IH_IMAGE if real_rendered else keys.IH_IMAGE_GT]
        panels += [keys.IH_IMAGE] if in_hand_transform_factory is not None else []
        if real_rendered:  # av_gtih: the policy's own in-hand image is the real one
            base_fn = functools.partial(env_fn, config)
        else:
            base_fn = functools.partial(real_in_hand_env, env_fn, config)
        score = (keys.IH_IMAGE_GT, keys.IH_IMAGE) if in_hand_transform_factory is not None and not real_rendered else None
        runner = _Runner(policy, base_fn, in_hand_transform_factory, min(workers, len(recorded)), queries, panels, score,
                         keep)
        errors += run(runner, recorded)
    if rest:
        runner = _Runner(policy, functools.partial(env_fn, config), in_hand_transform_factory, min(workers, len(rest)),
                         queries)
        errors += run(runner, rest)
    bar.close()
    return Evaluation(success=success, errors=errors, videos=written, synthesis_psnr=synthesis_psnr, steps=steps)
