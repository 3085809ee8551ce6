"""Export a demonstration file to a LeRobot v3.0 dataset (parquet + one mp4 per camera).

LeRobot's policies (ACT, Diffusion, pi0, ...) then train on synih's scripted-expert data, and the
per-frame camera poses that no public robomimic or MimicGen file has travel with it. Written with
pyarrow and PyAV (lerobot itself needs Python >= 3.12); the layout is the one
:mod:`synih.data.import_lerobot` reads:

- ``meta/info.json``: ``codebase_version`` "v3.0", ``fps`` (the env's control frequency), totals,
  path templates and ``features``;
- ``meta/tasks.parquet`` (task string as the pandas index, ``task_index``),
  ``meta/episodes/chunk-000/file-000.parquet`` (one row per episode: length, global ``index`` range,
  data and video file indices, ``from_timestamp`` / ``to_timestamp`` per camera, per-episode stats),
  ``meta/stats.json`` (min, max, mean, std, count, q01 .. q99 per feature; images per channel in
  [0, 1], shape [3, 1, 1]);
- ``data/chunk-000/file-000.parquet``: one row per frame;
- ``videos/observation.images.<camera>/chunk-000/file-000.mp4``: H.264 (yuv420p), every episode
  back to back, keyframe every 2 frames (LeRobot's default GOP, for random access).

Per-frame features:

================================  =======  ============================================================
``observation.images.agentview``  video    [H, W, 3]; intrinsics also in ``info.intrinsics``
``observation.images.robot0_eye_in_hand``  the in-hand camera, the same
``observation.state``             float32  [9]: eef x y z, eef quaternion qx qy qz qw, 2 gripper joints
``action``                        float32  [A]: the demonstration's actions (OSC deltas, gripper)
``next.reward`` / ``next.done``   float32 / bool
``camera.<camera>.extrinsics``    float32  [16]: camera-to-world 4x4, row-major, OpenCV axes
``camera.<camera>.intrinsics``    float32  [9]: K 3x3, row-major, at the video's resolution
``camera.T_av_ih``                float32  [16]: T_AV->IH, the synthesizer's pose condition
``camera.agentview.depth``        image    [H, W, 1], only where the file has ``obs/agentview_depth``:
                                           a 16-bit PNG in millimetres (``info.depth_unit_m``), 0 = no
                                           reading, stored in the parquet as ``{bytes, path}`` (the
                                           Hugging Face ``datasets.Image`` encoding LeRobot uses)
================================  =======  ============================================================

Camera poses live under ``camera.``, not ``observation.``, so LeRobot's policies (which take every
``observation.*`` feature as an input) train on images + state only, as synih's do.

CLI: ``python -m synih.data.export_lerobot DEMOS.hdf5 OUT_DIR [--task "lift the cube"] [--mask train]``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import uuid
from fractions import Fraction
from pathlib import Path

import numpy as np

from synih import keys
from synih.data import schema
from synih.data.hdf5 import open_dataset
from synih.geometry import relative_pose
from synih.images import no_reading_as_zero

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # LeRobot's defaults, recorded in info.json
DATA_FILE_MB, VIDEO_FILE_MB = 100, 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
CRF = 15  # H.264 quality: ~40 dB on 64 px renders, a few MB per 100 demos
GOP = 2

STATE_NAMES = ["eef_x", "eef_y", "eef_z", "eef_qx", "eef_qy", "eef_qz", "eef_qw", "gripper_qpos_0", "gripper_qpos_1"]
ACTION_NAMES = {7: ["dx", "dy", "dz", "dax", "day", "daz", "gripper"]}  # robosuite OSC_POSE + gripper
MATRIX_NAMES = [f"m{r}{c}" for r in range(4) for c in range(4)]
K_NAMES = [f"k{r}{c}" for r in range(3) for c in range(3)]


def image_key(camera: str) -> str:
    return f"observation.images.{camera}"


def camera_key(camera: str, what: str) -> str:
    """``camera.<camera>.extrinsics`` | ``.intrinsics``: the per-frame pose features."""
    return f"camera.{camera}.{what}"


T_AV_IH_KEY = "camera.T_av_ih"
STATE_KEY = "observation.state"
DEPTH_KEY = camera_key(keys.AGENTVIEW, "depth")
DEPTH_UNIT_M = 1e-3  # millimetres: a depth camera's own integer unit; 16 bits hold up to 65.535 m


# ----------------------------------------------------------------------------- statistics

def vector_stats(x: np.ndarray) -> dict:
    """LeRobot's per-feature statistics of ``x`` [N, D] (over frames)."""
    x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(x, q, axis=0)
    return out


class ImageStats:
    """Per-channel statistics of uint8 images in [0, 1], exact, from a 256-bin histogram per channel."""

    def __init__(self):
        self.hist = np.zeros((3, 256), dtype=np.int64)
        self.frames = 0

    def add(self, images: np.ndarray) -> None:
        """images: uint8 [T, H, W, 3]."""
        for c in range(3):
            self.hist[c] += np.bincount(images[..., c].ravel(), minlength=256)
        self.frames += len(images)

    def stats(self) -> dict:
        v = np.arange(256) / 255.0
        n = self.hist.sum(1)
        mean = (self.hist * v).sum(1) / n
        std = np.sqrt(np.maximum((self.hist * v**2).sum(1) / n - mean**2, 0.0))
        cdf = np.cumsum(self.hist, 1) / n[:, None]
        present = self.hist > 0
        out = {"min": v[present.argmax(1)], "max": v[255 - present[:, ::-1].argmax(1)], "mean": mean, "std": std,
               "count": np.array([self.frames])}
        for q in QUANTILES:
            out[f"q{round(q * 100):02d}"] = v[(cdf >= q).argmax(1)]
        return {k: (s if k == "count" else s.reshape(3, 1, 1)) for k, s in out.items()}


class DepthStats:
    """Statistics of depth in metres over every pixel with a reading, exact, from a histogram of
    the stored millimetres; shape [1, 1, 1] like an image feature's per-channel statistics."""

    def __init__(self):
        self.hist = np.zeros(2**16, dtype=np.int64)
        self.frames = 0

    def add(self, depth_mm: np.ndarray) -> None:
        """depth_mm: uint16 [T, H, W] (0: no reading, left out)."""
        self.hist += np.bincount(depth_mm.ravel(), minlength=2**16)
        self.frames += len(depth_mm)

    def stats(self) -> dict:
        hist = self.hist.copy()
        hist[0] = 0
        v = np.arange(2**16) * DEPTH_UNIT_M
        n = max(int(hist.sum()), 1)
        mean = float((hist * v).sum() / n)
        std = float(np.sqrt(max((hist * v**2).sum() / n - mean**2, 0.0)))
        present = np.flatnonzero(hist)
        lo, hi = (v[present[0]], v[present[-1]]) if len(present) else (0.0, 0.0)
        cdf = np.cumsum(hist) / n
        out = {"min": lo, "max": hi, "mean": mean, "std": std}
        out.update({f"q{round(q * 100):02d}": v[int((cdf >= q).argmax())] for q in QUANTILES})
        out = {k: np.full((1, 1, 1), x) for k, x in out.items()}
        out["count"] = np.array([self.frames])
        return out


def depth_to_mm(depth_m: np.ndarray, where: str) -> np.ndarray:
    """float metres [..., H, W] -> uint16 millimetres (rounded; 0 stays "no reading")."""
    d = no_reading_as_zero(depth_m)
    if d.max(initial=0.0) > 65.535:
        raise ValueError(f"{where}: depth up to {d.max():.1f} m, more than the 65.535 m a 16-bit millimetre PNG holds")
    return np.round(d / DEPTH_UNIT_M).astype(np.uint16)


def png_bytes(image: np.ndarray) -> bytes:
    """One uint8 or uint16 [H, W] image as PNG bytes (16-bit greyscale for uint16)."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="PNG")
    return buf.getvalue()


def _image_column(pngs: list[bytes]):
    """A ``struct<bytes: binary, path: string>`` column: what ``datasets.Image`` decodes."""
    import pyarrow as pa

    return pa.StructArray.from_arrays([pa.array(pngs, pa.binary()), pa.array([None] * len(pngs), pa.string())],
                                      names=["bytes", "path"])


def _jsonable(stats: dict) -> dict:
    return {k: v.tolist() for k, v in stats.items()}


# ----------------------------------------------------------------------------- writing

class _VideoWriter:
    """One mp4 per camera; episodes appended back to back at ``fps``."""

    def __init__(self, path: Path, hw, fps: int, crf: int):
        import av

        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(path), "w")
        self.stream = self.container.add_stream("libx264", rate=fps, options={"crf": str(crf), "g": str(GOP)})
        self.stream.height, self.stream.width = int(hw[0]), int(hw[1])
        self.stream.pix_fmt = "yuv420p"
        self.fps, self.frames, self.av = fps, 0, av

    def add(self, images: np.ndarray) -> tuple[float, float]:
        """Append uint8 [T, H, W, 3]; returns the episode's (from_timestamp, to_timestamp) in the file."""
        start = self.frames
        for img in images:
            frame = self.av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts, frame.time_base = self.frames, Fraction(1, self.fps)
            self.container.mux(self.stream.encode(frame))
            self.frames += 1
        return start / self.fps, self.frames / self.fps

    def close(self) -> None:
        self.container.mux(self.stream.encode())
        self.container.close()


def _write_parquet(path: Path, columns: dict, metadata: dict | None = None) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    path.parent.mkdir(parents=True, exist_ok=True)
    table = pa.table(columns)
    if metadata:
        table = table.replace_schema_metadata({k.encode(): json.dumps(v).encode() for k, v in metadata.items()})
    pq.write_table(table, path)


def _vector_column(x: np.ndarray, dtype):
    """[N, D] -> a fixed-size-list column (what ``datasets.Sequence(length=D)`` reads)."""
    import pyarrow as pa

    x = np.ascontiguousarray(np.asarray(x).reshape(len(x), -1), dtype=dtype)
    return pa.FixedSizeListArray.from_arrays(pa.array(x.ravel()), x.shape[1])


def _tasks_table(path: Path, tasks: list[str]) -> None:
    """``meta/tasks.parquet`` as pandas writes ``DataFrame({"task_index": ...}, index=tasks)``:
    the index as column ``__index_level_0__`` named in the schema's pandas metadata."""
    import pyarrow as pa

    meta = {"index_columns": ["__index_level_0__"], "column_indexes": [],
            "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                         "numpy_type": "int64", "metadata": None},
                        {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                         "numpy_type": "object", "metadata": None}],
            "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0"}
    _write_parquet(path, {"task_index": pa.array(np.arange(len(tasks)), pa.int64()),
                          "__index_level_0__": pa.array(tasks, pa.string())}, {"pandas": meta})


def _features(hw, action_dim: int, fps: int, K: dict, depth: bool = False) -> dict:
    video_info = {"video.height": int(hw[0]), "video.width": int(hw[1]), "video.codec": "h264",
                  "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps, "video.channels": 3,
                  "has_audio": False}
    feats = {}
    for cam in keys.CAMERAS:
        feats[image_key(cam)] = {"dtype": "video", "shape": [int(hw[0]), int(hw[1]), 3],
                                 "names": ["height", "width", "channels"],
                                 "info": {**video_info, "intrinsics": K[cam].tolist()}}
    feats[STATE_KEY] = {"dtype": "float32", "shape": [len(STATE_NAMES)], "names": STATE_NAMES}
    feats["action"] = {"dtype": "float32", "shape": [action_dim],
                       "names": ACTION_NAMES.get(action_dim, [f"a{i}" for i in range(action_dim)])}
    feats["next.reward"] = {"dtype": "float32", "shape": [1], "names": None}
    feats["next.done"] = {"dtype": "bool", "shape": [1], "names": None}
    for cam in keys.CAMERAS:
        feats[camera_key(cam, "extrinsics")] = {"dtype": "float32", "shape": [16], "names": MATRIX_NAMES}
        feats[camera_key(cam, "intrinsics")] = {"dtype": "float32", "shape": [9], "names": K_NAMES}
    feats[T_AV_IH_KEY] = {"dtype": "float32", "shape": [16], "names": MATRIX_NAMES}
    if depth:
        feats[DEPTH_KEY] = {"dtype": "image", "shape": [int(hw[0]), int(hw[1]), 1],
                            "names": ["height", "width", "channels"],
                            "info": {"depth_unit_m": DEPTH_UNIT_M, "registered_to": image_key(keys.AGENTVIEW)}}
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        feats[k] = {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1], "names": None}
    return feats


def _frame_values(ep) -> dict:
    """{feature: [T, ...]} of one demo (everything but the videos)."""
    obs = ep.obs
    state = np.concatenate([obs["obs/robot0_eef_pos"], obs["obs/robot0_eef_quat"], obs["obs/robot0_gripper_qpos"]], -1)
    out = {STATE_KEY: state.astype(np.float32), "action": ep.actions.astype(np.float32),
           "next.reward": ep.rewards.astype(np.float32), "next.done": ep.dones.astype(bool)}
    extr = {}
    for cam in keys.CAMERAS:
        extr[cam] = np.asarray(obs[f"obs/{cam}_extrinsic"], dtype=np.float32)
        out[camera_key(cam, "extrinsics")] = extr[cam].reshape(len(ep), 16)
        out[camera_key(cam, "intrinsics")] = np.asarray(obs[f"obs/{cam}_intrinsic"], dtype=np.float32).reshape(len(ep), 9)
    # The same float32 -> float64 computation as the schema's T_AV_IH (synih.data.schema).
    T = relative_pose(extr[keys.AGENTVIEW].astype(np.float64), extr[keys.EYE_IN_HAND].astype(np.float64))
    out[T_AV_IH_KEY] = np.asarray(T, dtype=np.float32).reshape(len(ep), 16)
    return out


def _fps(env_args: dict) -> int:
    ours = env_args.get("synih_env_config") or {}
    return int(ours.get("control_freq") or env_args.get("env_kwargs", {}).get("control_freq", 20))


def _robot_type(env_args: dict) -> str:
    robot = env_args.get("env_kwargs", {}).get("robots", "Panda")
    return str(robot[0] if isinstance(robot, (list, tuple)) else robot).lower()


def export_lerobot(demos, out_dir, *, task: str | None = None, mask: str | None = None, crf: int = CRF,
                   overwrite: bool = False) -> dict:
    """Write the demos of ``demos`` (all, or those of ``mask/<mask>``) as a LeRobot v3.0 dataset at
    ``out_dir``; returns its info.json. ``task``: the language instruction of every episode
    (default: the env name). Built in a temporary directory beside ``out_dir`` and renamed into
    place: an interrupted export leaves no half dataset, and ``overwrite`` replaces an old one only
    once the new one is complete."""
    demos, out_dir = Path(demos), Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise ValueError(f"{out_dir}: already exists; choose a new OUT_DIR or pass --overwrite")
    if not 0 <= crf <= 51:
        raise ValueError(f"crf={crf}: expected 0..51 (H.264 quality; lower is better)")
    tmp = out_dir.with_name(f".{out_dir.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        info = _export(demos, tmp, task, mask, crf)
        if out_dir.exists():
            old = out_dir.with_name(f".{out_dir.name}.old-{uuid.uuid4().hex[:8]}")
            out_dir.rename(old)
            tmp.rename(out_dir)
            shutil.rmtree(old)
        else:
            tmp.rename(out_dir)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return info


def _export(demos: Path, root: Path, task: str | None, mask: str | None, crf: int) -> dict:
    import pyarrow as pa

    with open_dataset(demos) as reader:
        names = reader.mask(mask) if mask else list(reader.demos)
        if not names:
            raise ValueError(f"{demos}: no demos{f' in mask/{mask}' if mask else ''} to export")
        env_args, hw, fps = reader.env_args, tuple(reader.image_hw), _fps(reader.env_args)
        task = task or env_args["env_name"]
        videos = {cam: _VideoWriter(root / VIDEO_PATH.format(video_key=image_key(cam), chunk_index=0, file_index=0),
                                    hw, fps, crf) for cam in keys.CAMERAS}
        frames, episodes, img_stats, K = {}, [], {cam: ImageStats() for cam in keys.CAMERAS}, {}
        depth_pngs, depth_stats = [], DepthStats()
        with_depth = schema.DEPTH_FIELD.name in reader.file["data"][names[0]]
        index = 0
        try:
            for e, name in enumerate(names):
                ep = reader.episode(name, fields=(*schema.ALL_FIELDS, schema.DEPTH_FIELD))
                n = len(ep)
                if with_depth != (schema.DEPTH_FIELD.name in ep.obs):
                    raise ValueError(f"{demos}: {name} {'lacks' if with_depth else 'has'} {schema.DEPTH_FIELD.name},"
                                     f" but {names[0]} {'has' if with_depth else 'lacks'} it; expected every exported"
                                     " demo to have the agent view's depth or none")
                values = _frame_values(ep)
                values.update({"timestamp": (np.arange(n) / fps).astype(np.float32),
                               "frame_index": np.arange(n), "episode_index": np.full(n, e),
                               "index": np.arange(index, index + n), "task_index": np.zeros(n, dtype=np.int64)})
                row = {"episode_index": e, "tasks": [task], "length": n, "data/chunk_index": 0, "data/file_index": 0,
                       "dataset_from_index": index, "dataset_to_index": index + n,
                       "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0, "synih_demo": name}
                ep_stats = {}
                for cam in keys.CAMERAS:
                    images = ep.obs[f"obs/{cam}_image"]
                    t0, t1 = videos[cam].add(images)
                    vk = image_key(cam)
                    row.update({f"videos/{vk}/chunk_index": 0, f"videos/{vk}/file_index": 0,
                                f"videos/{vk}/from_timestamp": t0, f"videos/{vk}/to_timestamp": t1})
                    one = ImageStats()
                    one.add(images)
                    img_stats[cam].add(images)
                    ep_stats[vk] = one.stats()
                    K.setdefault(cam, np.asarray(ep.obs[f"obs/{cam}_intrinsic"][0], dtype=np.float64))
                if with_depth:
                    mm = depth_to_mm(ep.obs[schema.DEPTH_FIELD.name][..., 0], f"{demos}: {name}")
                    depth_pngs += [png_bytes(d) for d in mm]
                    one = DepthStats()
                    one.add(mm)
                    depth_stats.add(mm)
                    ep_stats[DEPTH_KEY] = one.stats()
                for k, v in values.items():
                    ep_stats[k] = vector_stats(v)
                    frames.setdefault(k, []).append(v)
                for k, s in ep_stats.items():
                    row.update({f"stats/{k}/{stat}": v.tolist() for stat, v in s.items()})
                episodes.append(row)
                index += n
        finally:
            for v in videos.values():
                v.close()
    action_dim = frames["action"][0].shape[1]
    features = _features(hw, action_dim, fps, K, with_depth)
    columns = {DEPTH_KEY: _image_column(depth_pngs)} if with_depth else {}
    for k, parts in frames.items():
        x = np.concatenate(parts)
        dtype = features[k]["dtype"]
        if features[k]["shape"] == [1]:
            columns[k] = pa.array(x.reshape(-1).astype(dtype))
        else:
            columns[k] = _vector_column(x, dtype)
    _write_parquet(root / DATA_PATH.format(chunk_index=0, file_index=0), columns)
    _write_parquet(root / EPISODES_PATH, {k: [r[k] for r in episodes] for k in episodes[0]})
    _tasks_table(root / "meta" / "tasks.parquet", [task])
    stats = {k: _jsonable(vector_stats(np.concatenate(parts))) for k, parts in frames.items()}
    stats.update({image_key(cam): _jsonable(s.stats()) for cam, s in img_stats.items()})
    if with_depth:
        stats[DEPTH_KEY] = _jsonable(depth_stats.stats())
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": _robot_type(env_args), "total_episodes": len(episodes),
            "total_frames": index, "total_tasks": 1, "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILE_MB,
            "video_files_size_in_mb": VIDEO_FILE_MB, "fps": fps, "splits": {"train": f"0:{len(episodes)}"},
            "data_path": DATA_PATH, "video_path": VIDEO_PATH, "features": features,
            "synih": {"source": str(demos), "env_args": env_args, "demos": names}}
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=4))
    return info


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m synih.data.export_lerobot", description=__doc__.split("\n")[0])
    p.add_argument("demos", type=Path, help="demonstration file (synih / robomimic HDF5 with camera poses)")
    p.add_argument("out", type=Path, help="dataset root to write (meta/, data/, videos/)")
    p.add_argument("--task", help="language instruction of every episode (default: the env name)")
    p.add_argument("--mask", help="export only the demos of mask/<MASK> (e.g. train)")
    p.add_argument("--crf", type=int, default=CRF, help="H.264 quality, 0..51 (lower: larger, closer)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT (once the new one is complete)")
    a = p.parse_args(argv)
    try:
        info = export_lerobot(a.demos, a.out, task=a.task, mask=a.mask, crf=a.crf, overwrite=a.overwrite)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {a.out}: {info['total_episodes']} episodes, {info['total_frames']} frames at {info['fps']} fps")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
