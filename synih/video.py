"""Rollout videos: the camera panels of each env step side by side, written as mp4 with PyAV.

:class:`FrameRecorder` is an env transform placed before the chunk executor (``MultiAction``), so
it sees every env step, not only the policy queries (panels made once per query come from its
tap). Per env row it keeps one frame uint8 [H, W * len(panels), 3] per step of the row's
first episode (reset frame included) and stops at the row's first ``done``. :func:`write_mp4`
encodes such frames (H.264, yuv420p) atomically: a reader never sees a partial file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from synih.files import atomic_path


def side_by_side(panels: Sequence[torch.Tensor]) -> np.ndarray:
    """uint8 [3, H_i, W_i] images -> one uint8 [H, sum W_i', 3] frame; panels whose height differs
    from the first one's are resized (nearest) to it, keeping their aspect ratio."""
    if not panels:
        raise ValueError("side_by_side: expected at least one panel")
    height = panels[0].shape[-2]
    out = []
    for p in panels:
        if p.dtype != torch.uint8 or p.ndim != 3 or p.shape[0] != 3:
            raise ValueError(f"side_by_side: expected uint8 [3, H, W] panels, got {p.dtype} {tuple(p.shape)}")
        if p.shape[-2] != height:
            width = max(1, round(p.shape[-1] * height / p.shape[-2]))
            p = F.interpolate(p[None].float(), size=(height, width), mode="nearest")[0].to(torch.uint8)
        out.append(p)
    return torch.cat(out, dim=-1).permute(1, 2, 0).contiguous().cpu().numpy()


class FrameRecorder(Transform):
    """Record ``panels`` (uint8 [*B, 3, H, W] observation keys) side by side at every env step.

    ``frames[b]`` is row b's list of frames (see the module docstring); a full reset starts new
    recordings, a partial reset (``"_reset"`` mask, an auto-reset after done) is ignored. Reads
    only: no key or spec changes. Panels made once per policy query, after the chunk executor
    (the in-hand view synthesized on query), are ``hold``-ed: the recorder's ``tap()``, placed
    after their transform, hands it each query's value (the window's latest frame), which the
    frames show until the next query, i.e. the view the policy last read.

    ``keep``: further observation keys (any shape) kept at the same env steps; ``kept(b)`` gives
    row b's as a TensorDict [T], e.g. the cameras and poses of the states a policy drove to.
    """

    def __init__(self, panels: Sequence[NestedKey], keep: Sequence[NestedKey] = ()):
        panels = list(panels)
        if not panels:
            raise ValueError("FrameRecorder: expected at least one panel key")
        self.keep = list(dict.fromkeys(keep))
        super().__init__(in_keys=panels + [k for k in self.keep if k not in panels], out_keys=[])
        self.panels = panels
        self.held: list[NestedKey] = []
        self._steps: list[list[dict]] = []  # per row, per env step: {panel key: uint8 [3, H, W]}
        self._live: list[bool] = []

    def hold(self, keys: Sequence[NestedKey]) -> None:
        """Panels among ``keys`` come from ``tap()`` at each query instead of every env step."""
        keys = set(keys)
        self.held = [k for k in self.panels if k in keys]
        if set(self.held) & set(self.keep):
            raise ValueError(f"FrameRecorder: keep={self.keep} names panels made once per query {self.held}; "
                             "keep only keys of every env step")

    def tap(self) -> "HeldPanels":
        return HeldPanels(self)

    @property
    def frames(self) -> list[list[np.ndarray]]:
        out = []
        for steps in self._steps:
            held, frames = {}, []
            for step in steps:
                held.update({k: step[k] for k in self.held if k in step})
                missing = [k for k in self.panels if k not in step and k not in held]
                if missing:
                    raise KeyError(f"FrameRecorder: no {missing} was recorded (hold()-ed panels need the tap())")
                frames.append(side_by_side([step[k] if k in step else held[k] for k in self.panels]))
            out.append(frames)
        return out

    def kept(self, row: int) -> TensorDictBase | None:
        """Row ``row``'s ``keep`` keys at every recorded env step, a TensorDict [T] (None: nothing kept)."""
        if not self.keep or not self._steps[row]:
            return None
        from tensordict import TensorDict

        steps = self._steps[row]
        return TensorDict({k: torch.stack([s[k] for s in steps]) for k in self.keep}, batch_size=[len(steps)])

    def query_psnr(self, reference: NestedKey, held: NestedKey) -> list[list[float]]:
        """Per row, per policy query: PSNR (dB) of the held panel ``held`` (e.g. the synthesized
        in-hand view the policy read) against ``reference`` (the real one) at that query's env
        step: how good the view was along the trial the policy actually drove."""
        if reference not in self.panels or held not in self.held:
            raise KeyError(f"FrameRecorder.query_psnr: expected a recorded panel and a held one, got {reference!r}, "
                           f"{held!r} (panels {self.panels}, held {self.held})")
        from torchmetrics.functional.image import peak_signal_noise_ratio

        out = []
        for steps in self._steps:
            pairs = [(step[reference], step[held]) for step in steps if held in step]
            if pairs and pairs[0][0].shape != pairs[0][1].shape:
                raise ValueError(f"FrameRecorder.query_psnr: {reference!r} is {tuple(pairs[0][0].shape)}, {held!r} is "
                                 f"{tuple(pairs[0][1].shape)}; expected the same size")
            if not pairs:
                out.append([])
                continue
            real, shown = (torch.stack(x).double() / 255.0 for x in zip(*pairs))
            psnr = peak_signal_noise_ratio(shown, real, data_range=1.0, reduction="none", dim=(1, 2, 3))
            out.append(psnr.tolist())
        return out

    @staticmethod
    def _rows(td: TensorDictBase) -> list[TensorDictBase]:
        if td.batch_dims > 1:
            raise ValueError(f"FrameRecorder: expected batch_size [] or [B], got {tuple(td.batch_size)}")
        return [td] if td.batch_dims == 0 else list(td.unbind(0))

    def _record(self, td: TensorDictBase) -> None:
        per_step = [k for k in self.in_keys if k not in self.held]
        for b, row in enumerate(self._rows(td)):
            if not self._live[b]:
                continue
            missing = [k for k in per_step if k not in row.keys(True, True)]
            if missing:
                raise KeyError(f"FrameRecorder: the env step has no {missing} to record")
            self._steps[b].append({k: row.get(k) for k in per_step})
            done = row.get("done", None)
            if done is not None and bool(done.any()):
                self._live[b] = False

    def _attach(self, td: TensorDictBase) -> None:
        """Give the held panels of each live row's latest step this query's values."""
        for b, row in enumerate(self._rows(td)):
            if b < len(self._live) and self._live[b] and self._steps[b]:
                for k in self.held:
                    v = row.get(k)
                    self._steps[b][-1][k] = v[-1] if v.ndim == 4 else v  # a stacked window: its latest frame

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self._live:
            self._record(next_tensordict)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if not _partial(tensordict):
            rows = 1 if tensordict_reset.batch_dims == 0 else tensordict_reset.shape[0]
            # in place: the copy of this transform in MultiAction's parent env shares these lists
            self._steps[:] = [[] for _ in range(rows)]
            self._live[:] = [True] * rows
            self._record(tensordict_reset)
        return tensordict_reset


def _partial(tensordict: TensorDictBase | None) -> bool:
    """Whether a reset's input asks for a partial reset (some rows of a batched env)."""
    return tensordict is not None and "_reset" in tensordict.keys() and not bool(tensordict.get("_reset").all())


class HeldPanels(Transform):
    """The tap of a :class:`FrameRecorder`'s held panels: put it after the transform writing
    them (after the chunk executor); at each query and full reset it hands the recorder their
    values. Reads only."""

    def __init__(self, recorder: FrameRecorder):
        super().__init__(in_keys=list(recorder.held), out_keys=[])
        self._recorder = [recorder]  # in a list: not a submodule (the recorder sits in the same Compose)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._recorder[0]._attach(next_tensordict)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if not _partial(tensordict):
            self._recorder[0]._attach(tensordict_reset)
        return tensordict_reset


def write_mp4(path: str | Path, frames: Sequence[np.ndarray] | np.ndarray, fps: int = 20) -> Path:
    """Encode uint8 [T, H, W, 3] frames as H.264 mp4 at ``path`` (tmp file + rename).

    Odd heights/widths are padded by one black row/column (yuv420p needs even sizes).
    """
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise ValueError(f"write_mp4 {path}: expected uint8 [T, H, W, 3] frames with T >= 1, "
                         f"got {frames.dtype} {frames.shape}")
    if int(fps) < 1:
        raise ValueError(f"write_mp4 {path}: fps={fps}, expected >= 1")
    import av

    _, h, w, _ = frames.shape
    frames = np.pad(frames, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)))
    path = Path(path)
    with atomic_path(path) as tmp, av.open(str(tmp), mode="w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=int(fps))
        stream.width, stream.height = frames.shape[2], frames.shape[1]
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "18"}
        for frame in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        container.mux(stream.encode(None))  # flush the encoder
    return path


def read_mp4(path: str | Path) -> np.ndarray:
    """Decode an mp4 to uint8 [T, H, W, 3] (RGB), e.g. to check a written video."""
    import av

    with av.open(str(path)) as container:
        return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])
