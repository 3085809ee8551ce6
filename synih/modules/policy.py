"""The visuomotor policy: observation encoder + conditional 1-D UNet + a generative objective.

Two objectives share the encoder and the UNet (``PolicyConfig.objective``):
- ``fmp`` (Flow Matching Policy): straight path x_t = (1 - t) x0 + t x1 from Gaussian noise x0
  to the normalized action chunk x1, the network predicts the velocity x1 - x0; sampling
  integrates the ODE from t=0 to 1 with Euler or midpoint steps.
- ``dp`` (Diffusion Policy): DDPM training (diffusers ``DDPMScheduler``), DDIM sampling.

Batches are TensorDicts with observation keys [B, obs_horizon, ...] (synih.keys image and
proprio keys) and ``keys.ACTION`` [B, pred_horizon, action_dim]. The action window follows
diffusion_policy: ACTION[:, k] is the action taken at frame t - obs_horizon + 1 + k, where t is
the newest observation frame, so the action for "now" is at index obs_horizon - 1.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Callable

import torch
from tensordict import TensorDictBase
from torch import nn
from torch.nn import functional as F

from synih import keys
from synih.modules.checkpoint import load_checkpoint
from synih.modules.encoders import POOLS, ObsEncoder
from synih.modules.normalizer import LinearNormalizer
from synih.modules.unet1d import ConditionalUnet1D

OBJECTIVES = ("fmp", "dp")
INTEGRATORS = ("euler", "midpoint")
IMAGE_KEYS = {keys.AGENTVIEW: keys.AV_IMAGE, keys.EYE_IN_HAND: keys.IH_IMAGE}
PROPRIO_DIMS = {keys.EEF_POS: 3, keys.EEF_QUAT: 4, keys.GRIPPER_QPOS: 2}

# net(x [B, T, A], t [B], cond [B, C] or None) -> [B, T, A]
VelocityNet = Callable[[torch.Tensor, torch.Tensor, torch.Tensor | None], torch.Tensor]


def _noise(shape: tuple[int, ...], generator: torch.Generator | None, like: torch.Tensor) -> torch.Tensor:
    """Gaussian noise drawn on the generator's device (reproducible across devices), moved to ``like``."""
    device = generator.device if generator is not None else like.device
    return torch.randn(shape, generator=generator, device=device).to(like.device, like.dtype)


def _uniform(n: int, generator: torch.Generator | None, like: torch.Tensor) -> torch.Tensor:
    device = generator.device if generator is not None else like.device
    return torch.rand(n, generator=generator, device=device).to(like.device, like.dtype)


class FlowMatching:
    """Rectified-flow objective and ODE sampler over [B, T, A] chunks; ``time_scale`` maps t in
    [0, 1] to the network's time input (sinusoidal embeddings want a wide range)."""

    def __init__(self, num_inference_steps: int = 10, integrator: str = "euler", time_scale: float = 1000.0):
        if num_inference_steps < 1 or integrator not in INTEGRATORS:
            raise ValueError(f"FlowMatching: steps={num_inference_steps} integrator={integrator!r}: expected >= 1, one of {INTEGRATORS}")
        self.num_inference_steps, self.integrator, self.time_scale = num_inference_steps, integrator, time_scale

    def loss(self, net: VelocityNet, x1: torch.Tensor, cond: torch.Tensor | None, generator: torch.Generator | None = None) -> torch.Tensor:
        x0 = _noise(tuple(x1.shape), generator, x1)
        t = _uniform(x1.shape[0], generator, x1)
        tt = t.view(-1, *([1] * (x1.ndim - 1)))
        xt = (1 - tt) * x0 + tt * x1
        return F.mse_loss(net(xt, t * self.time_scale, cond).float(), (x1 - x0).float())

    def sample(self, net: VelocityNet, x0: torch.Tensor, cond: torch.Tensor | None) -> torch.Tensor:
        x, n = x0, self.num_inference_steps
        ones = torch.ones(x.shape[0], device=x.device, dtype=x.dtype)
        for i in range(n):
            t, dt = i / n, 1.0 / n
            v = net(x, ones * (t * self.time_scale), cond)
            if self.integrator == "midpoint":
                v = net(x + 0.5 * dt * v, ones * ((t + 0.5 * dt) * self.time_scale), cond)
            x = x + dt * v
        return x


class Diffusion:
    """DDPM training / DDIM sampling with diffusers schedulers (epsilon prediction by default)."""

    def __init__(
        self,
        num_train_timesteps: int = 100,
        num_inference_steps: int = 16,
        beta_schedule: str = "squaredcos_cap_v2",
        prediction_type: str = "epsilon",
    ):
        from diffusers import DDIMScheduler, DDPMScheduler

        if not 1 <= num_inference_steps <= num_train_timesteps:
            raise ValueError(f"Diffusion: num_inference_steps={num_inference_steps}: expected in [1, {num_train_timesteps}]")
        kw = dict(num_train_timesteps=num_train_timesteps, beta_schedule=beta_schedule, clip_sample=True, prediction_type=prediction_type)
        self.train_scheduler = DDPMScheduler(**kw)
        self.sample_scheduler = DDIMScheduler(**kw)
        self.num_train_timesteps, self.num_inference_steps = num_train_timesteps, num_inference_steps
        self.prediction_type = prediction_type

    def loss(self, net: VelocityNet, x1: torch.Tensor, cond: torch.Tensor | None, generator: torch.Generator | None = None) -> torch.Tensor:
        noise = _noise(tuple(x1.shape), generator, x1)
        device = generator.device if generator is not None else x1.device
        t = torch.randint(0, self.num_train_timesteps, (x1.shape[0],), generator=generator, device=device).to(x1.device)
        xt = self.train_scheduler.add_noise(x1, noise, t)
        target = {"epsilon": noise, "sample": x1}.get(self.prediction_type)
        if target is None:
            target = self.train_scheduler.get_velocity(x1, noise, t)
        return F.mse_loss(net(xt, t, cond).float(), target.float())

    def sample(self, net: VelocityNet, x0: torch.Tensor, cond: torch.Tensor | None) -> torch.Tensor:
        sched = self.sample_scheduler
        sched.set_timesteps(self.num_inference_steps, device=x0.device)
        x = x0
        for t in sched.timesteps:
            out = net(x, t.expand(x.shape[0]).to(x.device), cond)
            x = sched.step(out, t, x, eta=0.0).prev_sample
        return x


@dataclass
class PolicyConfig:
    """Everything that defines a policy's architecture; saved as config.json with its weights.

    ``width`` 64 and ``down_dims`` (256, 512, 1024) are the paper's ResNet-18 / UNet; CPU
    profiles shrink them with the same code.
    """

    objective: str = "fmp"
    cameras: tuple[str, ...] = keys.CAMERAS
    image_size: tuple[int, int] = (84, 84)
    action_dim: int = 7
    obs_horizon: int = 2
    pred_horizon: int = 16
    n_action_steps: int = 8
    crop_ratio: float = 0.9
    width: int = 64
    stem_pool: bool = True  # False: no stem max-pool, 2x larger feature map for small images
    pool: str = "spatial_softmax"
    num_keypoints: int = 32
    feature_dim: int = 256
    down_dims: tuple[int, ...] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    time_embed_dim: int = 128
    num_inference_steps: int = 10
    integrator: str = "euler"
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "epsilon"

    def __post_init__(self):
        self.cameras = tuple(self.cameras)
        self.image_size = tuple(int(s) for s in self.image_size)
        self.down_dims = tuple(int(d) for d in self.down_dims)
        if self.objective not in OBJECTIVES:
            raise ValueError(f"PolicyConfig.objective={self.objective!r}: expected one of {OBJECTIVES}")
        unknown = [c for c in self.cameras if c not in IMAGE_KEYS]
        if not self.cameras or unknown:
            raise ValueError(f"PolicyConfig.cameras={self.cameras}: expected a non-empty subset of {tuple(IMAGE_KEYS)}")
        if self.pool not in POOLS or self.integrator not in INTEGRATORS:
            raise ValueError(f"PolicyConfig pool={self.pool!r} integrator={self.integrator!r}: expected {POOLS} / {INTEGRATORS}")
        if self.pred_horizon % 2 ** (len(self.down_dims) - 1):
            raise ValueError(
                f"PolicyConfig.pred_horizon={self.pred_horizon}: expected divisible by 2**(len(down_dims)-1) = {2 ** (len(self.down_dims) - 1)}"
            )
        if not 1 <= self.n_action_steps <= self.pred_horizon - self.obs_horizon + 1:
            raise ValueError(
                f"PolicyConfig.n_action_steps={self.n_action_steps}: expected in [1, pred_horizon - obs_horizon + 1 = {self.pred_horizon - self.obs_horizon + 1}]"
            )

    @property
    def image_keys(self) -> tuple[tuple[str, str], ...]:
        return tuple(IMAGE_KEYS[c] for c in self.cameras)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PolicyConfig:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"PolicyConfig: unknown fields {unknown}")
        return cls(**d)


class VisuomotorPolicy(nn.Module):
    """Encoder + UNet + objective; normalizers for actions and proprio live in its buffers.

    ``compute_loss(batch)`` -> scalar; ``predict_action(obs)`` -> unnormalized chunk
    [B, pred_horizon, action_dim]. Call ``fit_normalizers`` once before training.
    """

    def __init__(self, config: PolicyConfig):
        super().__init__()
        self.config = c = config
        self.proprio_dim = sum(PROPRIO_DIMS.values())
        self.encoder = ObsEncoder(
            c.cameras, c.obs_horizon, self.proprio_dim,
            image_size=c.image_size, crop_ratio=c.crop_ratio, width=c.width, pool=c.pool,
            num_keypoints=c.num_keypoints, feature_dim=c.feature_dim, stem_pool=c.stem_pool,
        )  # fmt: skip
        self.unet = ConditionalUnet1D(c.action_dim, self.encoder.output_dim, c.down_dims, c.kernel_size, c.n_groups, c.time_embed_dim)
        self.action_normalizer = LinearNormalizer(c.action_dim)
        self.proprio_normalizer = LinearNormalizer(self.proprio_dim)
        if c.objective == "fmp":
            self.objective = FlowMatching(c.num_inference_steps, c.integrator)
        else:
            self.objective = Diffusion(c.num_train_timesteps, c.num_inference_steps, c.beta_schedule, c.prediction_type)

    def fit_normalizers(self, data: TensorDictBase) -> VisuomotorPolicy:
        """Fit action/proprio min-max from ``data`` holding ACTION and the proprio keys (any batch dims)."""
        self.action_normalizer.fit(self._get(data, keys.ACTION, "float [..., action_dim]"))
        self.proprio_normalizer.fit(self._proprio(data))
        return self

    @staticmethod
    def _get(td: TensorDictBase, key, expected: str) -> torch.Tensor:
        value = td.get(key, None)
        if value is None:
            raise KeyError(f"policy input: missing key {key!r}, expected {expected}")
        return value

    def _proprio(self, td: TensorDictBase) -> torch.Tensor:
        parts = []
        for key, dim in PROPRIO_DIMS.items():
            x = self._get(td, key, f"float [..., {dim}]")
            if x.shape[-1] != dim:
                raise ValueError(f"policy input {key!r}: got shape {tuple(x.shape)}, expected [..., {dim}]")
            parts.append(x.float())
        return torch.cat(parts, -1)

    def encode_obs(self, obs: TensorDictBase) -> torch.Tensor:
        """Observation history [B, obs_horizon, ...] -> global condition [B, encoder.output_dim]."""
        c = self.config
        images = {}
        for cam, key in zip(c.cameras, c.image_keys):
            img = self._get(obs, key, f"uint8 [B, {c.obs_horizon}, 3, {c.image_size[0]}, {c.image_size[1]}]")
            if img.ndim != 5 or img.shape[1] != c.obs_horizon:
                raise ValueError(f"policy input {key!r}: got shape {tuple(img.shape)}, expected [B, {c.obs_horizon}, 3, H, W]")
            images[cam] = img
        proprio = self._proprio(obs)
        if proprio.ndim != 3 or proprio.shape[1] != c.obs_horizon:
            raise ValueError(f"policy proprio input: got shape {tuple(proprio.shape)}, expected [B, {c.obs_horizon}, {self.proprio_dim}]")
        return self.encoder(images, self.proprio_normalizer(proprio))

    def compute_loss(self, batch: TensorDictBase, generator: torch.Generator | None = None) -> torch.Tensor:
        """Training loss on a batch (obs history + ACTION [B, pred_horizon, action_dim])."""
        c = self.config
        action = self._get(batch, keys.ACTION, f"float [B, {c.pred_horizon}, {c.action_dim}]")
        if action.ndim != 3 or tuple(action.shape[1:]) != (c.pred_horizon, c.action_dim):
            raise ValueError(f"policy input {keys.ACTION!r}: got shape {tuple(action.shape)}, expected [B, {c.pred_horizon}, {c.action_dim}]")
        cond = self.encode_obs(batch)
        return self.objective.loss(self.unet, self.action_normalizer(action.float()), cond, generator)

    def forward(self, batch: TensorDictBase, generator: torch.Generator | None = None) -> torch.Tensor:
        """= ``compute_loss``: the training entry, so DistributedDataParallel can wrap the policy."""
        return self.compute_loss(batch, generator)

    @torch.no_grad()
    def predict_action(self, obs: TensorDictBase, generator: torch.Generator | None = None) -> torch.Tensor:
        """Sample an unnormalized action chunk [B, pred_horizon, action_dim]; same generator seed ->
        same chunk. Call ``eval()`` first for the center crop."""
        c = self.config
        cond = self.encode_obs(obs)
        x0 = _noise((cond.shape[0], c.pred_horizon, c.action_dim), generator, cond)
        return self.action_normalizer.unnormalize(self.objective.sample(self.unet, x0, cond))

    def executed_actions(self, chunk: torch.Tensor) -> torch.Tensor:
        """The ``n_action_steps`` actions of a chunk to execute now: [B, n_action_steps, A]."""
        start = self.config.obs_horizon - 1
        return chunk[:, start : start + self.config.n_action_steps]


def load_policy(directory, device: str | torch.device = "cpu") -> VisuomotorPolicy:
    """Rebuild a policy saved with ``save_checkpoint(dir, policy, policy.config.to_dict())``, in eval mode."""
    state, config = load_checkpoint(directory)
    policy = VisuomotorPolicy(PolicyConfig.from_dict(config))
    policy.load_state_dict(state, strict=True)
    return policy.to(device).eval()
