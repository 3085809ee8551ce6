"""Closed-loop evaluation of a trained policy: success per (seed, repeat) on a TorchRL env.

The env is ``TransformedEnv(base, Compose(in-hand source?, obs_history_transforms, chunk_executor))``
with ``base`` one :class:`RobosuiteEnv` (``workers=1``, trials run one after the other) or a
``ParallelEnv`` running one trial per worker. A trial is defined the same way on both paths, so
its result does not depend on ``workers``:

- the env is built from ``env_config`` (its ``seed`` fixes the model, e.g. object sizes), with
  ``horizon = max_steps``, then ``set_seed(seed)`` and one reset: the seed fixes the initial state;
- the actor's noise generator is seeded with ``trial_seed(seed, repeat)``: repeats of a seed
  start from the same state and differ only in the policy's sampling noise.

A trial succeeds if the env reports ``terminated`` (= task success) before ``max_steps`` env steps.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase, ParallelEnv, TransformedEnv
from torchrl.envs.transforms import Compose, Transform

from synih import keys
from synih.envs import EnvConfig, make_env
from synih.modules.policy import VisuomotorPolicy, load_policy
from synih.modules.policy_module import PolicyActor, chunk_executor, obs_history_transforms


def trial_seed(seed: int, repeat: int) -> int:
    """Seed of the actor's noise generator for trial (``seed``, ``repeat``): distinct per pair."""
    return int(np.random.SeedSequence([int(seed), int(repeat)]).generate_state(1)[0])


def seeded_env(config: EnvConfig, seed: int) -> EnvBase:
    """``make_env(config)`` already seeded with ``seed`` (its next reset is trial ``seed``'s initial
    state); module level so ``functools.partial`` of it pickles into ParallelEnv workers."""
    env = make_env(config)
    env.set_seed(seed)
    return env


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


def make_eval_env(
    policy: VisuomotorPolicy, base: EnvBase, in_hand_transform_factory: Callable[[], Transform] | None = None
) -> TransformedEnv:
    """The policy's env: optional in-hand source, observation history, chunk execution.

    Checks that the env provides every key the policy reads (e.g. the in-hand image: rendered,
    or written by the transform) and raises a one-line ValueError naming the missing ones.
    """
    parts = [in_hand_transform_factory()] if in_hand_transform_factory is not None else []
    env = TransformedEnv(base, Compose(*parts, obs_history_transforms(policy.config), chunk_executor()))
    have = set(env.observation_spec.keys(include_nested=True, leaves_only=True))
    missing = [k for k in PolicyActor(policy).in_keys if k not in have]
    if missing:
        raise ValueError(
            f"evaluation env: the policy reads {missing}, which the env does not provide "
            "(render the in-hand camera or pass in_hand_transform_factory)"
        )
    return env


def _as_policy(policy_dir_or_policy) -> VisuomotorPolicy:
    if isinstance(policy_dir_or_policy, VisuomotorPolicy):
        return policy_dir_or_policy.eval()
    if isinstance(policy_dir_or_policy, (str, Path)):
        return load_policy(policy_dir_or_policy)
    raise TypeError(f"evaluate_policy: expected a VisuomotorPolicy or a policy directory, got {type(policy_dir_or_policy).__name__}")


def _check_args(policy: VisuomotorPolicy, env_config: EnvConfig, seeds, repeats: int, max_steps: int, workers: int) -> None:
    if not isinstance(env_config, EnvConfig):
        raise TypeError(f"evaluate_policy: env_config must be an EnvConfig, got {type(env_config).__name__}")
    if tuple(policy.config.image_size) != (env_config.image_size, env_config.image_size):
        raise ValueError(
            f"evaluate_policy: env image_size={env_config.image_size}, policy expects {tuple(policy.config.image_size)}"
        )
    if not seeds or any(not isinstance(s, (int, np.integer)) or s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise ValueError(f"evaluate_policy: seeds={list(seeds)}: expected distinct non-negative ints")
    for name, value in (("repeats", repeats), ("max_steps", max_steps), ("workers", workers)):
        if value < 1:
            raise ValueError(f"evaluate_policy: {name}={value}: expected >= 1")


@torch.no_grad()
def evaluate_policy(
    policy_dir_or_policy,
    env_config: EnvConfig,
    seeds: Sequence[int],
    repeats: int = 1,
    max_steps: int = 400,
    in_hand_transform_factory: Callable[[], Transform] | None = None,
    workers: int = 1,
) -> np.ndarray:
    """Success (0/1) of each trial, int64 [len(seeds), repeats] (see the module docstring).

    ``policy_dir_or_policy``: a ``VisuomotorPolicy`` (put in eval mode) or a directory for
    ``load_policy``. ``in_hand_transform_factory``: builds the transform that writes
    ``keys.IH_IMAGE`` (av_synih); without it the env must render the in-hand camera if the
    policy reads it. ``workers`` > 1: trials run in ``ParallelEnv`` batches of that size.
    """
    policy = _as_policy(policy_dir_or_policy)
    seeds = [int(s) for s in seeds]
    _check_args(policy, env_config, seeds, repeats, max_steps, workers)
    config = dataclasses.replace(env_config, horizon=max_steps)
    queries = math.ceil(max_steps / policy.config.n_action_steps)
    trials = [(i, s, r) for i, s in enumerate(seeds) for r in range(repeats)]
    success = np.zeros((len(seeds), repeats), dtype=np.int64)
    if workers == 1:
        env = make_eval_env(policy, make_env(config), in_hand_transform_factory)
        try:
            actor = PolicyActor(policy)
            for i, s, r in trials:
                success[i, r] = int(first_episode_success(run_trial(env, actor, s, r, queries)))
        finally:
            env.close(raise_if_closed=False)
        return success
    for start in range(0, len(trials), workers):
        batch = trials[start : start + workers]
        base = ParallelEnv(len(batch), [functools.partial(seeded_env, config, s) for _, s, _ in batch], mp_start_method="spawn")
        env = make_eval_env(policy, base, in_hand_transform_factory)
        try:
            actor = RowActors(policy, [trial_seed(s, r) for _, s, r in batch])
            rollout = env.rollout(queries, actor, break_when_any_done=False, break_when_all_done=True)
            for (i, _, r), ok in zip(batch, first_episode_success(rollout).tolist()):
                success[i, r] = int(ok)
        finally:
            env.close(raise_if_closed=False)
    return success
