"""Training data from a demonstration file: an on-disk TorchRL storage, window sampling for the
policy, frame sampling for NVS training, and normalization statistics.

:func:`load_buffer` converts ``<task>/demos.hdf5`` once into ``<task>/demos.buffer/`` (one
memory-mapped TensorDict per split, as TorchRL's own dataset classes store theirs) and reuses it
while the source file's fingerprint (a hash of its content) is unchanged. Frames
are stored flat, episode after episode, under the keys of :mod:`synih.keys` (images uint8 CHW)
plus ``schema.EPISODE`` (demo number) and ``schema.STEP`` (step in the demo). Nothing reads the
whole image array into RAM: sampling gathers rows from the memmap.

Consumers:
- :class:`PolicyWindows` (policy): ``obs_horizon`` observations and ``pred_horizon`` actions per
  sample, padded at episode edges like diffusion_policy's ``SequenceSampler``.
- :meth:`DemoBuffer.nvs_frames` (NVS training): a ``TensorDictReplayBuffer`` of single frames;
  :class:`MultiTaskFrames` pools several tasks' frames for a multi-task prior,
  :class:`WithExtraFrames` adds frames of other states (those a policy drove to).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import RandomSampler, TensorDictReplayBuffer, TensorStorage
from torchrl.data.replay_buffers.samplers import Sampler

from synih import keys
from synih.data import schema
from synih.data.hdf5 import DIGEST_ATTR, demo_digest, open_dataset
from synih.data.validate import dataset_error, open_h5

BUFFER_VERSION = 1
STAT_KEYS = (keys.ACTION,) + keys.PROPRIO_KEYS
STATS = ("min", "max", "mean", "std")
NVS_KEYS = (
    keys.AV_IMAGE, keys.IH_IMAGE, keys.T_AV_IH,
    keys.intrinsic_key(keys.AGENTVIEW), keys.intrinsic_key(keys.EYE_IN_HAND),
    keys.fovy_key(keys.AGENTVIEW), keys.fovy_key(keys.EYE_IN_HAND),
    schema.EPISODE, schema.STEP,
)
POLICY_OBS_KEYS = (keys.AV_IMAGE, keys.IH_IMAGE) + keys.PROPRIO_KEYS


def buffer_dir(dataset_path) -> Path:
    """Where the buffer of ``dataset_path`` lives: ``<dir>/<stem>.buffer`` (demos.hdf5 -> demos.buffer)."""
    p = Path(dataset_path)
    return p.with_name(p.stem + ".buffer")


def fingerprint(dataset_path) -> dict:
    """Identity of a source file's content: a hash of its attrs, each demo's content digest (the
    one :class:`~synih.data.hdf5.DemoWriter` recorded, else computed now) and its masks. File
    times and paths do not enter, so a copied data root keeps its models."""
    p = Path(dataset_path)
    h = hashlib.sha256()
    with open_h5(p) as f:
        data = f.get("data")
        if data is None:
            raise dataset_error(p, "data", "missing group")
        for k in sorted(data.attrs):
            h.update(f"{k}={data.attrs[k]}".encode())
        for name in schema.sorted_demo_names(data.keys()):
            digest = data[name].attrs.get(DIGEST_ATTR) or demo_digest(data[name])
            h.update(f"{name}:{digest}".encode())
        for m in sorted(f.get("mask", {}).keys()):
            h.update(f"mask/{m}=".encode() + b",".join(f["mask"][m][()]))
    return {"version": BUFFER_VERSION, "content_sha256": h.hexdigest()}


def _episode_td(reader, name: str) -> TensorDict:
    td = reader.tensordict(name)
    n = td.batch_size[0]
    td.set(schema.EPISODE, torch.full((n,), schema.demo_index(name), dtype=torch.int64))
    td.set(schema.STEP, torch.arange(n, dtype=torch.int64))
    return td


def _stats(frames: TensorDict) -> dict:
    """{"min"|"max"|"mean"|"std": nested {key parts: list}, "count": N} of ``STAT_KEYS``."""
    out = {s: {} for s in STATS}
    for k in STAT_KEYS:
        x = frames.get(k).as_subclass(torch.Tensor).double()
        vals = {"min": x.amin(0), "max": x.amax(0), "mean": x.mean(0), "std": x.std(0, correction=0)}
        *head, last = (k,) if isinstance(k, str) else k
        for s in STATS:
            d = out[s]
            for part in head:
                d = d.setdefault(part, {})
            d[last] = vals[s].float().tolist()
    out["count"] = int(frames.batch_size[0])
    return out


def build_buffer(dataset_path, out_dir=None) -> Path:
    """Convert ``dataset_path`` (validated) into a buffer directory; atomic (tmp dir + rename).

    Layout: ``train/`` and ``valid/`` memmap TensorDicts [frames], ``stats.json`` (min/max/mean/
    std of actions and proprio over the train split), ``fingerprint.json``.
    """
    src = Path(dataset_path)
    out = Path(out_dir) if out_dir is not None else buffer_dir(src)
    fp = fingerprint(src)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        with open_dataset(src) as reader:
            for split in schema.MASKS:
                names = reader.mask(split)
                if not names:
                    continue
                total = sum(reader.num_samples[n] for n in names)
                frames, pos = None, 0
                for name in names:
                    td = _episode_td(reader, name)
                    if frames is None:
                        frames = td[0].expand(total).memmap_like(tmp / split)
                    frames[pos : pos + td.batch_size[0]] = td
                    pos += td.batch_size[0]
                if split == "train":
                    stats = _stats(frames)
                del frames
            if not reader.mask("train"):
                raise dataset_error(src, "mask/train", "empty: no demos to train on")
        (tmp / "stats.json").write_text(json.dumps(stats))
        (tmp / "fingerprint.json").write_text(json.dumps(fp))
        if out.exists():
            trash = out.with_name(f".{out.name}.old-{uuid.uuid4().hex[:8]}")
            os.replace(out, trash)
            shutil.rmtree(trash, ignore_errors=True)
        try:
            os.replace(tmp, out)
        except OSError:  # another process built the same buffer meanwhile: keep theirs if current
            if not (out / "fingerprint.json").exists() or json.loads((out / "fingerprint.json").read_text()) != fp:
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def load_buffer(dataset_path, out_dir=None, rebuild: bool = False) -> "DemoBuffer":
    """The :class:`DemoBuffer` of ``dataset_path``, (re)built if missing, stale or ``rebuild``."""
    from synih.artifacts import file_lock

    out = Path(out_dir) if out_dir is not None else buffer_dir(dataset_path)
    with file_lock(out.with_name(out.name + ".lock"), f"the buffer build of {dataset_path}"):  # one builder per root
        fp_file = out / "fingerprint.json"
        stale = rebuild or not fp_file.exists()
        if not stale:
            try:
                stale = json.loads(fp_file.read_text()) != fingerprint(dataset_path)
            except ValueError:
                stale = True
        if stale:
            build_buffer(dataset_path, out)
        return DemoBuffer(out)


def episode_bounds(episode: torch.Tensor) -> torch.Tensor:
    """[E, 2] (start, end) rows of the runs of equal values in a flat episode-id column [N]."""
    ep = torch.as_tensor(episode)
    change = torch.nonzero(ep[1:] != ep[:-1]).flatten() + 1
    starts = torch.cat([torch.zeros(1, dtype=torch.long), change])
    ends = torch.cat([change, torch.tensor([ep.numel()])])
    return torch.stack([starts, ends], -1)


class DemoBuffer:
    """A built buffer directory: memmap frames per split, episode bounds and normalization stats."""

    def __init__(self, path):
        self.path = Path(path)
        if not (self.path / "fingerprint.json").exists():
            raise FileNotFoundError(f"{self.path}: not a demo buffer (no fingerprint.json); use load_buffer()")
        self.splits = tuple(s for s in schema.MASKS if (self.path / s / "meta.json").exists())
        self._frames = {s: TensorDict.load_memmap(self.path / s) for s in self.splits}
        self.stats_dict = json.loads((self.path / "stats.json").read_text())

    def frames(self, split: str = "train") -> TensorDict:
        """All frames of ``split`` as a memmap TensorDict [N] (no data is read until indexed)."""
        if split not in self._frames:
            raise KeyError(f"{self.path}: split {split!r} is empty or missing (have {self.splits})")
        return self._frames[split]

    def spaced_frames(self, split: str = "valid", count: int | None = None) -> TensorDict:
        """``count`` frames (all if None) evenly spaced over ``split``, read into memory as plain
        tensors: the fixed held-out set that validation, evaluation and image grids use."""
        frames = self.frames(split)
        n = frames.batch_size[0]
        k = n if count is None else min(int(count), n)
        return plain(frames[torch.linspace(0, n - 1, k).round().long()])

    def episodes(self, split: str = "train") -> torch.Tensor:
        """[E, 2] flat (start, end) of each episode in ``split``."""
        return episode_bounds(self.frames(split).get(schema.EPISODE).as_subclass(torch.Tensor))

    def demo_names(self, split: str = "train") -> list[str]:
        """The demonstrations of ``split`` in the order their frames are stored."""
        episode = self.frames(split).get(schema.EPISODE).as_subclass(torch.Tensor)
        return [schema.demo_name(int(episode[s])) for s, _ in self.episodes(split).tolist()]

    def stats(self) -> TensorDict:
        """TensorDict with sub-tensordicts "min", "max", "mean", "std" over the train split, each
        holding ``keys.ACTION`` and the proprio keys (float32, per dimension)."""
        return TensorDict(
            {s: TensorDict.from_dict(self.stats_dict[s]).apply(lambda x: x.float()) for s in STATS}, batch_size=[]
        )

    def nvs_source(self, split: str = "train", num_episodes: int | None = None) -> TensorDict:
        """``NVS_KEYS`` of every frame of ``split`` [N] (a memmap), or of its first ``num_episodes``
        demonstrations only (read into memory; for studies of how many demonstrations it takes)."""
        frames = self.frames(split).select(*NVS_KEYS)
        if num_episodes is None:
            return frames
        bounds = self.episodes(split)
        if not 1 <= int(num_episodes) <= len(bounds):
            raise ValueError(f"{self.path}: num_episodes={num_episodes}, expected 1..{len(bounds)} "
                             f"(the demonstrations of its {split!r} split)")
        index = torch.cat([torch.arange(s, e) for s, e in bounds[: int(num_episodes)].tolist()])
        return plain(frames[index])

    def nvs_frames(self, split: str = "train", batch_size: int = 64, generator=None,
                   num_episodes: int | None = None) -> TensorDictReplayBuffer:
        """Replay buffer of single frames for NVS training: ``NVS_KEYS`` of the same frame, [B]
        (of the first ``num_episodes`` demonstrations only, if given)."""
        return frame_replay(self.nvs_source(split, num_episodes), batch_size, generator)

    def policy_windows(self, split: str = "train", batch_size: int = 64, obs_horizon: int = 2,
                       pred_horizon: int = 16, action_horizon: int = 8, obs_keys=POLICY_OBS_KEYS,
                       generator=None, swap: "ImageSwap | None" = None) -> "PolicyWindows":
        """Window sampler for the policy (see :class:`PolicyWindows`)."""
        sampler = WindowSampler(self.episodes(split), obs_horizon, pred_horizon, action_horizon)
        return PolicyWindows(self.frames(split), sampler, batch_size, obs_keys, generator, swap)


class FinerAgentView(DemoBuffer):
    """``buffer`` with its agent-view images taken from ``finer``: the same demonstrations
    rendered at a larger size (:func:`synih.data.rerender.rerender`). The training set of a
    synthesizer that reads a finer agent view than the policy (``NVSConfig.av_source_size``)
    while its target stays the policy's in-hand image. Checked on construction: both hold the
    same frames per split with the same T_AV->IH."""

    def __init__(self, buffer: DemoBuffer, finer: DemoBuffer):
        self.path, self.splits, self.stats_dict = buffer.path, buffer.splits, buffer.stats_dict
        self._frames = {split: _with_agent_view(buffer, split, finer.frames(split) if split in finer.splits else None,
                                                keys.AV_IMAGE, finer.path, "not the same demonstrations re-rendered")
                        for split in self.splits}


def _with_agent_view(buffer: DemoBuffer, split: str, other: TensorDict | None, key, source, why: str) -> TensorDict:
    """``buffer``'s frames of ``split`` with their agent view taken from ``other``'s ``key``, once
    ``other`` is checked to hold the same frames (count and T_AV->IH); ``source`` and ``why`` name
    it in the one-line error otherwise."""
    base = buffer.frames(split)
    if other is None or other.batch_size != base.batch_size:
        got = "none" if other is None else other.batch_size[0]
        raise ValueError(f"{source}: split {split!r} has {got} frames, {buffer.path} has {base.batch_size[0]}: {why}")
    a, b = (t.get(keys.T_AV_IH).as_subclass(torch.Tensor) for t in (base, other))
    if not torch.allclose(a, b, atol=1e-4):
        raise ValueError(f"{source}: split {split!r}'s camera poses differ from {buffer.path}'s: {why}")
    frames = base.select(*base.keys(True, True)).unlock_()
    frames.set(keys.AV_IMAGE, other.get(key))
    return frames


class ReprojectedAgentView(DemoBuffer):
    """``buffer`` with its agent-view images replaced by their reprojection into the in-hand camera
    (``warps``: the directory :func:`synih.data.rerender.render_warps` wrote for this buffer's
    demonstrations). The training set of a synthesizer that reads the reprojected agent view
    (``NVSConfig.av_warp``); the target stays the in-hand image. Checked on construction: the
    same frames per split with the same T_AV->IH."""

    def __init__(self, buffer: DemoBuffer, warps):
        self.path, self.splits, self.stats_dict = buffer.path, buffer.splits, buffer.stats_dict
        warps = Path(warps)
        loaded = {split: TensorDict.load_memmap(warps / split) if (warps / split / "meta.json").exists() else None
                  for split in self.splits}
        self._frames = {split: _with_agent_view(buffer, split, loaded[split], keys.AV_WARP, warps,
                                                "not this buffer's demonstrations") for split in self.splits}


def plain(frames: TensorDict) -> TensorDict:
    """``frames`` with plain tensors (a memmap TensorDict's leaves are MemoryMappedTensors)."""
    return frames.apply(lambda x: x.as_subclass(torch.Tensor))


def frame_replay(frames: TensorDict, batch_size: int, generator=None) -> TensorDictReplayBuffer:
    """Uniform random single-frame batches [B] of ``frames`` [N] (TorchRL storage and sampler)."""
    return TensorDictReplayBuffer(storage=TensorStorage(frames), sampler=RandomSampler(), batch_size=batch_size,
                                  generator=generator)


class MultiTaskFrames:
    """Several tasks' buffers as one source of NVS training frames: the training set of a
    multi-task prior (ZeroNVS's recipe at small scale: one synthesizer trained on many scenes,
    then adapted to each task). Frames of all tasks are pooled and sampled uniformly; the held-out
    frames are spaced evenly over each task's split in turn. Offers what the NVS trainer reads
    of a :class:`DemoBuffer`: ``path``, ``splits``, ``spaced_frames``, ``nvs_frames``."""

    def __init__(self, buffers: dict[str, DemoBuffer]):
        if not buffers:
            raise ValueError("MultiTaskFrames: expected at least one task's buffer")
        self.buffers = dict(buffers)
        sizes = {task: tuple(b.frames(b.splits[0]).get(keys.AV_IMAGE).shape[-2:]) for task, b in self.buffers.items()}
        if len(set(sizes.values())) > 1:
            raise ValueError(f"MultiTaskFrames: the tasks' images differ in size {sizes}; collect them at one env.image_size")
        self.path = " + ".join(str(b.path) for b in self.buffers.values())  # names the source in messages
        self.splits = tuple(s for s in schema.MASKS if all(s in b.splits for b in self.buffers.values()))

    def spaced_frames(self, split: str = "valid", count: int | None = None) -> TensorDict:
        """``count`` held-out frames (all if None), an equal share evenly spaced over each task's ``split``."""
        share = None if count is None else -(-int(count) // len(self.buffers))
        parts = [b.spaced_frames(split, share).select(*NVS_KEYS) for b in self.buffers.values()]
        frames = torch.cat(parts)
        return frames if count is None else frames[: int(count)]

    def nvs_frames(self, split: str = "train", batch_size: int = 64, generator=None,
                   num_episodes: int | None = None) -> TensorDictReplayBuffer:
        """Replay buffer over the frames of every task's ``split`` (read into memory), each
        limited to its first ``num_episodes`` demonstrations if given."""
        parts = [b.nvs_source(split, num_episodes) for b in self.buffers.values()]
        return frame_replay(torch.cat([plain(p) for p in parts]), batch_size, generator)


class WithExtraFrames:
    """A task's buffer plus frames from elsewhere for synthesizer training, e.g. those of the
    states the policy itself drove to (:mod:`synih.onpolicy`): training samples the pooled frames
    uniformly, while held-out frames stay the buffer's, so validation scores remain those of the
    demonstrations. Offers what the NVS trainer reads of a :class:`DemoBuffer`. Each extra part is
    a TensorDict [N] holding ``NVS_KEYS`` at the buffer's image sizes (checked on construction).
    ``share``: instead, this fraction of every training batch comes from the extra frames (e.g. to
    keep the demonstrations' weight when the extra frames outnumber them)."""

    def __init__(self, buffer: DemoBuffer, extra: list[TensorDict], share: float | None = None):
        if not extra:
            raise ValueError(f"WithExtraFrames({buffer.path}): expected at least one set of extra frames")
        if share is not None and not 0.0 < float(share) < 1.0:
            raise ValueError(f"WithExtraFrames({buffer.path}): share={share}, expected a fraction in (0, 1) or None")
        self.share = None if share is None else float(share)
        self.buffer, self.path, self.splits = buffer, buffer.path, buffer.splits
        ref = buffer.frames(buffer.splits[0])
        for i, part in enumerate(extra):
            missing = [k for k in NVS_KEYS if k not in part.keys(True, True)]
            if missing or part.batch_dims != 1:
                raise ValueError(f"WithExtraFrames({buffer.path}): extra frames {i} have batch {tuple(part.batch_size)} "
                                 f"and lack {missing}; expected a TensorDict [N] with {list(NVS_KEYS)}")
            for k in (keys.AV_IMAGE, keys.IH_IMAGE):
                if part.get(k).shape[1:] != ref.get(k).shape[1:]:
                    raise ValueError(f"WithExtraFrames({buffer.path}): extra frames {i} hold {k} of shape "
                                     f"{tuple(part.get(k).shape[1:])}, the buffer {tuple(ref.get(k).shape[1:])}")
        self.extra = [part.select(*NVS_KEYS) for part in extra]

    def spaced_frames(self, split: str = "valid", count: int | None = None) -> TensorDict:
        return self.buffer.spaced_frames(split, count)

    def nvs_frames(self, split: str = "train", batch_size: int = 64, generator=None,
                   num_episodes: int | None = None) -> TensorDictReplayBuffer:
        """Replay buffer over the buffer's ``split`` (its first ``num_episodes`` demonstrations if
        given) and, for the train split, every extra frame (all read into memory); with ``share``
        the two are sampled apart, ``round(share * batch_size)`` (at least 1) frames of each batch extra."""
        own = self.buffer.nvs_source(split, num_episodes)
        if split != "train":
            return frame_replay(own, batch_size, generator)
        extra = torch.cat([plain(p) for p in self.extra])
        if self.share is None:
            return frame_replay(torch.cat([plain(own), extra]), batch_size, generator)
        k = min(max(1, round(self.share * batch_size)), batch_size - 1)
        return SharedBatches(frame_replay(own, batch_size - k, generator), frame_replay(extra, k, generator))


class SharedBatches:
    """Batches of two replay buffers side by side: ``sample()`` is ``a``'s batch then ``b``'s (a fixed
    share of each batch from each source)."""

    def __init__(self, a: TensorDictReplayBuffer, b: TensorDictReplayBuffer):
        self.a, self.b = a, b

    def sample(self) -> TensorDict:
        return torch.cat([self.a.sample(), self.b.sample()])


class WindowSampler(Sampler):
    """TorchRL sampler of windows inside one episode, padded at the edges like diffusion_policy.

    A window starts at episode-local step ``s`` and covers steps ``s .. s + pred_horizon - 1``;
    steps outside the episode are clamped to its first/last frame (repeat the first observation
    for t < 0, the last action past the end). Starts range over
    ``-(obs_horizon - 1) .. L - pred_horizon + action_horizon - 1`` (``pad_before = obs_horizon - 1``,
    ``pad_after = action_horizon - 1``), at least one start per episode.
    ``sample`` returns flat storage indices [B, pred_horizon]; with a ``TensorDictReplayBuffer``
    this yields [B, pred_horizon] windows of every key (use :class:`PolicyWindows` to read images
    of the ``obs_horizon`` observation frames only).
    """

    def __init__(self, episodes: torch.Tensor, obs_horizon: int = 2, pred_horizon: int = 16, action_horizon: int = 8):
        super().__init__()
        if not 1 <= obs_horizon <= pred_horizon:
            raise ValueError(f"obs_horizon={obs_horizon}, pred_horizon={pred_horizon}: expected 1 <= obs_horizon <= pred_horizon")
        if not 1 <= action_horizon <= pred_horizon - obs_horizon + 1:
            raise ValueError(f"action_horizon={action_horizon}: expected 1 <= action_horizon <= pred_horizon - obs_horizon + 1")
        episodes = torch.as_tensor(episodes, dtype=torch.long)
        if episodes.ndim != 2 or episodes.shape[-1] != 2 or len(episodes) == 0 or (episodes[:, 1] <= episodes[:, 0]).any():
            raise ValueError(f"episodes: expected [E >= 1, 2] non-empty (start, end) rows, got {tuple(episodes.shape)}")
        self.obs_horizon, self.pred_horizon, self.action_horizon = obs_horizon, pred_horizon, action_horizon
        rows = []
        for start, end in episodes.tolist():
            length = end - start
            lo = -(obs_horizon - 1)
            hi = max(lo, length - pred_horizon + action_horizon - 1)
            s = torch.arange(lo, hi + 1)
            rows.append(torch.stack([torch.full_like(s, start), torch.full_like(s, end), s], -1))
        self.windows = torch.cat(rows)  # [W, 3]: episode start, episode end, local window start

    def __len__(self) -> int:
        return len(self.windows)

    def window_index(self, w: torch.Tensor) -> torch.Tensor:
        """Flat storage indices [len(w), pred_horizon] of windows ``w`` (rows of ``self.windows``)."""
        start, end, s = self.windows[w].unbind(-1)
        t = s[:, None] + torch.arange(self.pred_horizon)
        return torch.minimum(torch.clamp(t, min=0) + start[:, None], end[:, None] - 1)

    def sample(self, storage, batch_size: int):
        w = torch.randint(len(self.windows), (batch_size,), generator=getattr(self, "_rng", None))
        return self.window_index(w), {}

    def _empty(self):
        pass

    def dumps(self, path):
        pass

    def loads(self, path):
        pass

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state_dict: dict) -> None:
        pass


@dataclass
class ImageSwap:
    """Replace a window's ``key`` images by ``frames`` (uint8 [N, 3, H, W], one per buffer frame of
    the split) with probability ``prob`` per window, drawn from ``generator``."""

    key: object
    frames: torch.Tensor
    prob: float
    generator: torch.Generator | None = None

    def __post_init__(self):
        if not 0.0 <= self.prob <= 1.0:
            raise ValueError(f"ImageSwap prob={self.prob}: expected 0 <= prob <= 1")


class PolicyWindows:
    """Policy batches from memmap frames: TensorDict [B] with each of ``obs_keys`` as
    [B, obs_horizon, ...] (images uint8 CHW), ``keys.ACTION`` [B, pred_horizon, A], and
    ``schema.EPISODE`` / ``schema.STEP`` [B] of the current (last observed) frame.

    ``ACTION[:, k]`` is the action at step ``t - obs_horizon + 1 + k`` where ``t`` is the current
    step: the first ``obs_horizon - 1`` actions are the past ones (diffusion_policy's layout).
    Only the observation frames' images are read from disk.
    """

    def __init__(self, frames: TensorDict, sampler: WindowSampler, batch_size: int = 64,
                 obs_keys=POLICY_OBS_KEYS, generator: torch.Generator | None = None, swap: ImageSwap | None = None):
        missing = [k for k in obs_keys if k not in frames.keys(include_nested=True)]
        if missing:
            raise KeyError(f"PolicyWindows: obs keys {missing} not in the buffer")
        if swap is not None:
            want = (frames.batch_size[0], *frames.get(swap.key).shape[1:])
            if swap.key not in obs_keys or tuple(swap.frames.shape) != want:
                raise ValueError(f"PolicyWindows: swap frames for {swap.key} are {tuple(swap.frames.shape)}, expected"
                                 f" {want} (one per frame of the split) and the key among the obs keys")
        self.swap = swap
        if batch_size < 1:
            raise ValueError(f"batch_size={batch_size}: expected >= 1")
        self.frames, self.sampler, self.batch_size = frames, sampler, batch_size
        self.obs_keys = tuple(obs_keys)
        self.in_keys = self.obs_keys + (keys.ACTION,)
        self.out_keys = self.in_keys + (schema.EPISODE, schema.STEP)
        self.sampler._rng = generator

    def __len__(self) -> int:
        return len(self.sampler)

    def gather(self, index: torch.Tensor) -> TensorDict:
        """Batch for flat window indices [B, pred_horizon] (from :meth:`WindowSampler.window_index`)."""
        b = index.shape[0]
        obs_idx = index[:, : self.sampler.obs_horizon]
        out = TensorDict({}, batch_size=[b])
        flat = obs_idx.reshape(-1)
        for k in self.obs_keys:
            x = self.frames.get(k)[flat]
            out.set(k, x.reshape(b, self.sampler.obs_horizon, *x.shape[1:]))
        if self.swap is not None and self.swap.prob > 0:
            pick = torch.rand(b, generator=self.swap.generator) < self.swap.prob
            if pick.any():
                x = out.get(self.swap.key).as_subclass(torch.Tensor).clone()
                x[pick] = self.swap.frames[obs_idx[pick].reshape(-1)].reshape(int(pick.sum()), *x.shape[1:])
                out.set(self.swap.key, x)
        out.set(keys.ACTION, self.frames.get(keys.ACTION)[index.reshape(-1)].reshape(b, index.shape[1], -1))
        cur = obs_idx[:, -1]
        out.set(schema.EPISODE, self.frames.get(schema.EPISODE)[cur].as_subclass(torch.Tensor))
        out.set(schema.STEP, self.frames.get(schema.STEP)[cur].as_subclass(torch.Tensor))
        return plain(out)

    def window(self, w) -> TensorDict:
        """The ``w``-th windows deterministically (int or LongTensor [B])."""
        w = torch.as_tensor(w, dtype=torch.long).reshape(-1)
        return self.gather(self.sampler.window_index(w))

    def sample(self, batch_size: int | None = None) -> TensorDict:
        index, _ = self.sampler.sample(None, batch_size or self.batch_size)
        return self.gather(index)

    def __iter__(self):
        while True:
            yield self.sample()
