"""The policy as a TensorDictModule, and the env-side transforms that feed it and execute it.

Wiring in an env (the evaluation builds it; nothing here knows robosuite)::

    env = TransformedEnv(base_env, Compose(
        *in_hand_source,                        # av_synih: the NVS transform writes keys.IH_IMAGE
        obs_history_transforms(cfg),            # UnsqueezeTransform + CatFrames -> [obs_horizon, ...]
        chunk_executor(),                       # MultiAction: steps base_env through the chunk
    ))
    actor = PolicyActor(policy, seed=s)         # reads cfg image keys + proprio, writes ACTION_CHUNK
    env.rollout(max_steps, actor)               # one policy query per n_action_steps env steps

Transforms listed before MultiAction run at every inner env step, so CatFrames holds the last
``obs_horizon`` frames when the next chunk is queried; transforms listed after it run once per
query (the evaluation puts the synthesis transform there, on the stacked window). The actor reads
IH_IMAGE whoever wrote it (renderer or synthesis transform), so one trained policy serves av_gtih
and av_synih unchanged.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.transforms import CatFrames, Compose, MultiAction, UnsqueezeTransform

from synih import keys
from synih.modules.policy import PolicyConfig, VisuomotorPolicy

ACTION_CHUNK = keys.ACTION_CHUNK


class PolicyActor(TensorDictModuleBase):
    """Query the policy on the observation history and write the chunk to execute.

    in_keys: the config's image keys (uint8 [*B, obs_horizon, 3, H, W]) and keys.PROPRIO_KEYS
    ([*B, obs_horizon, d]); out_keys: ACTION_CHUNK [*B, n_action_steps, action_dim]. ``*B`` is
    empty (one env) or one batch dim. Noise comes from the actor's own generator: reseed with
    ``set_seed`` at each evaluation episode so repeats are reproducible.
    """

    def __init__(self, policy: VisuomotorPolicy, seed: int = 0):
        super().__init__()
        self.policy = policy
        self.in_keys = [*policy.config.image_keys, *keys.PROPRIO_KEYS]
        self.out_keys = [ACTION_CHUNK]
        self.generator = torch.Generator()
        self.set_seed(seed)

    def set_seed(self, seed: int) -> None:
        self.generator.manual_seed(int(seed))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims > 1:
            raise ValueError(f"PolicyActor: got batch_size {tuple(tensordict.batch_size)}, expected [] or [B]")
        device = next(self.policy.parameters()).device
        obs = tensordict.select(*self.in_keys, strict=False).to(device)
        if tensordict.batch_dims == 0:
            obs = obs.unsqueeze(0)
        chunk = self.policy.executed_actions(self.policy.predict_action(obs, generator=self.generator))
        if tensordict.batch_dims == 0:
            chunk = chunk.squeeze(0)
        tensordict.set(ACTION_CHUNK, chunk.to(tensordict.device) if tensordict.device is not None else chunk)
        return tensordict


def obs_history_transforms(config: PolicyConfig, image_keys=None, extra: dict | None = None) -> Compose:
    """Per-step observations -> the last ``obs_horizon`` frames stacked on a new time dim.

    Images [3, H, W] -> [obs_horizon, 3, H, W], proprio [d] -> [obs_horizon, d]; at reset the
    first frame is repeated (CatFrames' "same" padding, like diffusion_policy's window padding).
    ``image_keys``: the images to stack (default: the policy's). ``extra``: {key: event ndim} of
    other observations stacked the same way, e.g. T_AV->IH (2) and the fovy (1) that the
    synthesizer reads when it runs once per query on the whole window.
    """
    images = list(config.image_keys if image_keys is None else image_keys)
    proprio, n = list(keys.PROPRIO_KEYS), config.obs_horizon
    groups = {3: images, 1: proprio}
    for key, event_ndim in (extra or {}).items():
        groups.setdefault(int(event_ndim), []).append(key)
    groups = {ndim: ks for ndim, ks in groups.items() if ks}
    return Compose(
        *(UnsqueezeTransform(dim=-ndim - 1, in_keys=ks) for ndim, ks in groups.items()),
        *(CatFrames(N=n, dim=-ndim - 1, in_keys=ks) for ndim, ks in groups.items()),
    )


def chunk_executor(**multi_action_kwargs) -> MultiAction:
    """TorchRL's MultiAction reading ACTION_CHUNK and stepping the env with keys.ACTION.

    Stops inside a chunk when the env reports done; rewards are summed over the executed steps
    unless ``reward_aggregation`` is overridden.
    """
    multi_action_kwargs.setdefault("reward_aggregation", "sum")
    return MultiAction(action_key=keys.ACTION, chunk_key=ACTION_CHUNK, **multi_action_kwargs)
